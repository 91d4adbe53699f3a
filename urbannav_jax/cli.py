"""Command line: ``python train.py`` and the ``urbannav`` subcommands. Thin by design."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from urbannav_jax import config as config_lib

DEFAULT_CONFIG = Path(__file__).resolve().parent.parent / "configs" / "small.yaml"


def _config_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description, add_help=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--config", type=Path, default=None,
                   help="YAML config (default: configs/small.yaml)")
    p.add_argument("-h", "--help", action="store_true", help="list every config key with its default and exit")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. train.steps=200")
    return p


def _load(args) -> config_lib.Config:
    path = args.config
    if path is None and DEFAULT_CONFIG.is_file():
        path = DEFAULT_CONFIG
    return config_lib.load_config(path, args.overrides)


def train_main(argv: list[str] | None = None) -> None:
    parser = _config_parser("train.py", "Train the UrbanNav policy, evaluate it and print the benchmark table.")
    args = parser.parse_args(argv)
    try:
        cfg = _load(args)
    except config_lib.ConfigError as e:
        parser.exit(2, f"train.py: config error: {e}\n")
    if args.help:
        parser.print_help()
        print(f"\nconfig keys (defaults from {args.config or 'configs/small.yaml'}):")
        print(config_lib.help_text(cfg))
        return
    from urbannav_jax.training import experiment

    experiment.run_main_job(cfg)


def tables_main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="urbannav tables",
                                description="Evaluate run directories on test-seen/test-unseen and write "
                                            "Table 1 and the ablation table (Markdown, CSV, LaTeX).")
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with config.yaml and params)")
    p.add_argument("--out", type=Path, required=True, help="output directory for the tables")
    p.add_argument("--baselines", default="constant_velocity", help="comma list; '' for none")
    p.add_argument("--published", action="store_true", help="append the published numbers (SPEC 9) as reference rows")
    p.add_argument("--samples-per-goal", type=int, default=None,
                   help="evaluation tuples per goal for every run (default: each run's eval.samples_per_goal)")
    args = p.parse_args(argv)
    from urbannav_jax.training import benchmark_tables

    benchmark_tables.main(args.runs, args.out, [b for b in args.baselines.split(",") if b], args.published,
                          args.samples_per_goal)


def extract_main(argv: list[str] | None = None) -> None:
    from urbannav_jax.extract import main as extract

    sys.exit(extract(argv))


COMMANDS = {"train": train_main, "tables": tables_main, "extract": extract_main}


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in COMMANDS:
        print("usage: urbannav {" + ",".join(COMMANDS) + "} ...", file=sys.stderr)
        sys.exit(2)
    COMMANDS[argv[0]](argv[1:])


if __name__ == "__main__":
    main()
