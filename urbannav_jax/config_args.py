"""The config system on a command line: ``--config FILE`` and dotted ``key=value`` overrides.

The commands that take a whole config (``python train.py``, ``urbannav sweep``, ``urbannav
benchmark``) build their parsers here, so they read the same flags and fall back to the same
file, ``configs/small.yaml``. Standard library, ``config`` and ``errors`` only: the training and
benchmark modules use it without importing the command-line layer above them.
"""

from __future__ import annotations

import argparse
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
