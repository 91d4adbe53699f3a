"""The config system on a command line: ``--config FILE`` and dotted ``key=value`` overrides.

The commands that take a whole config (``python train.py``, ``urbannav sweep``, ``urbannav
benchmark``) build their parsers here, so they read the same flags and fall back to the same
file, ``configs/small.yaml``. Standard library, ``config`` and ``errors`` only: the training and
benchmark modules use it without importing the command-line layer above them.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from urbannav_jax import config as config_lib
from urbannav_jax import errors

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "small.yaml"


def parser(prog: str, description: str) -> argparse.ArgumentParser:
    """``--config``, ``-h/--help`` (every key with its default), ``--debug`` and the overrides."""
    p = errors.ArgumentParser(prog=prog, description=description, add_help=False,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=None,
                   help="YAML config (default: configs/small.yaml)")
    p.add_argument("-h", "--help", action="store_true", help="list every config key with its default and exit")
    p.add_argument(errors.DEBUG_FLAG, action="store_true",
                   help=f"show the traceback of an input error (or set {errors.DEBUG_ENV}=1)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. train.steps=200")
    return p


def config_path(args: argparse.Namespace) -> Path | None:
    """``--config``, else the default file where the checkout has it (an installed wheel may not)."""
    if args.config is not None:
        return args.config
    return DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None


def load(args: argparse.Namespace, *, overrides: bool = True) -> config_lib.Config:
    """The config the parsed arguments name, with their overrides unless ``overrides=False``."""
    return config_lib.load_config(config_path(args), args.overrides if overrides else [])


# A positional ``key=value``: a dotted name, then ``=`` (a path or URL never starts that way).
OVERRIDE = re.compile(r"^[A-Za-z_][A-Za-z0-9_.]*=")


def add_overrides(p: argparse.ArgumentParser, example: str, what: str = "config") -> None:
    """Positional ``key=value`` overrides, as every config-taking command reads them (parse with
    ``parse_intermixed_args``, so that they may come before or after the options); ``--set
    key=value`` still works, for the scripts written before."""
    p.add_argument("overrides", nargs="*", metavar="key=value", help=f"{what} overrides, e.g. {example}")
    p.add_argument("--set", dest="set_overrides", action="append", default=[], help=argparse.SUPPRESS)


def overrides(args: argparse.Namespace) -> list[str]:
    """The parsed ``key=value`` overrides, positional and ``--set`` alike, in the order given."""
    return [*args.overrides, *args.set_overrides]


def split_overrides(tokens: list[str]) -> tuple[list[str], list[str]]:
    """(the other tokens, the ``key=value`` ones) of a variadic positional, for a command whose
    positionals are themselves a list (``urbannav import-poses FILE ... curate.key=value``)."""
    return [t for t in tokens if not OVERRIDE.match(t)], [t for t in tokens if OVERRIDE.match(t)]
