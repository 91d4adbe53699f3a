"""Command line: ``python train.py`` and the ``urbannav`` subcommands. Thin by design.

Every command is a ``*_main(argv)`` that raises the project's errors; :func:`main` (and
``train.py``) run it through :func:`urbannav_jax.errors.run_command`, so a problem with the
user's input is one ``error: ...`` line and exit code 2 for every command alike, and
``--debug`` (or ``URBANNAV_DEBUG=1``) shows its traceback.
"""

from __future__ import annotations

import sys
from pathlib import Path

from urbannav_jax import config as config_lib
from urbannav_jax import config_args, errors, host_memory

DEFAULT_CONFIG = config_args.DEFAULT_CONFIG
RUN_CONFIG = "config.yaml"


class RunDirError(errors.UserError):
    """A path given as a run directory that is not one."""


def train_main(argv: list[str] | None = None) -> None:
    parser = config_args.parser("train.py", "Train the UrbanNav policy, evaluate it and print the benchmark table.")
    # Intermixed: overrides may stand on both sides of --config (train.py a=1 --config f.yaml b=2).
    args = parser.parse_intermixed_args(argv)
    cfg = config_args.load(args)
    if args.help:
        parser.print_help()
        print(f"\nconfig keys (defaults from {args.config or 'configs/small.yaml'}):")
        print(config_lib.help_text(cfg))
        return
    from urbannav_jax.training import experiment

    summary = experiment.run_main_job(cfg)
    if "runs" in summary:  # finished (not preempted or stopped early)
        from urbannav_jax import plot

        for path in plot.main_job_plots([Path(r) for r in summary["runs"]]):
            print(f"plot: {path}")


def run_dirs(paths: list[Path]) -> list[Path]:
    """The paths, each checked to be a run directory (a folder holding the resolved config.yaml)."""
    for path in paths:
        if not path.exists():
            raise RunDirError(f"{path}: no such run directory")
        if not path.is_dir():
            raise RunDirError(f"{path}: not a directory (expected a run directory <run_dir>/<name>)")
        if not (path / RUN_CONFIG).is_file():
            raise RunDirError(f"{path}: not a run directory ({RUN_CONFIG} missing; the run never started "
                              "or this is its parent folder)")
    return paths


def tables_main(argv: list[str] | None = None) -> None:
    p = errors.ArgumentParser(prog="urbannav tables",
                              description="Evaluate run directories on test-seen/test-unseen and write "
                                          "Table 1 and the ablation table (Markdown, CSV, LaTeX).")
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with config.yaml and params)")
    p.add_argument("--out", type=Path, required=True, help="output directory for the tables")
    p.add_argument("--baselines", default="constant_velocity", help="comma list; '' for none")
    p.add_argument("--published", action="store_true",
                   help="append the published numbers as reference rows; our rows then use the official mode")
    p.add_argument("--mode", choices=("exact", "official"), default=None,
                   help="metrics that fill the tables (default: official with --published, else eval.mode)")
    p.add_argument("--samples-per-goal", type=int, default=None,
                   help="evaluation tuples per goal for every run (default: each run's eval.samples_per_goal)")
    args = p.parse_args(argv)
    baselines = [b for b in args.baselines.split(",") if b]
    for b in baselines:
        if b not in config_lib.BASELINES:
            raise config_lib.ConfigError(f"--baselines: unknown baseline {b!r} (known: {list(config_lib.BASELINES)})")
    from urbannav_jax.evaluation import rescore

    runs = run_dirs(args.runs)
    check_comparable(runs, args.samples_per_goal)
    rescore.main(runs, args.out, baselines, args.published, args.samples_per_goal, args.mode)


# What fixes the numbers a table compares: the samples scored and what a prediction is. Runs that
# differ in one of these are not rows of one table (the model, the loss and training may differ).
COMPARED_KEYS = ("sampler", "data.root", "data.dataset", "data.eval_splits", "data.eval_seed", "eval.samples_per_goal")


def check_comparable(runs: list[Path], samples_per_goal: int | None = None) -> None:
    """Every run scored on the same evaluation samples with the same horizon and context, or a
    RunDirError naming the first two runs that differ and the key."""
    import dataclasses

    def value(cfg: config_lib.Config, key: str):
        node = cfg
        for part in key.split("."):
            node = getattr(node, part)
        return dataclasses.asdict(node) if dataclasses.is_dataclass(node) else node

    keys = [k for k in COMPARED_KEYS if not (k == "eval.samples_per_goal" and samples_per_goal is not None)]
    first, first_cfg = runs[0], config_lib.load_config(runs[0] / RUN_CONFIG)
    for run in runs[1:]:
        cfg = config_lib.load_config(run / RUN_CONFIG)
        for key in keys:
            a, b = value(first_cfg, key), value(cfg, key)
            if a != b:
                if isinstance(a, dict):  # name the field, e.g. sampler.pred
                    field = next(f for f in a if a[f] != b.get(f))
                    key, a, b = f"{key}.{field}", a[field], b[field]
                raise RunDirError(f"{run}: {key}={b!r} but {first} has {key}={a!r}; a table compares runs "
                                  "scored on the same samples with the same context and horizon (tabulate them apart)")


def extract_main(argv: list[str] | None = None) -> int:
    from urbannav_jax.extract import main as extract

    return extract(argv)


def verify_main(argv: list[str] | None = None) -> None:
    p = errors.ArgumentParser(prog="urbannav verify",
                              description="Check feature stores: every array's SHA-256 against the manifest, "
                                          "the index tables, and NaN/inf in features and poses.")
    p.add_argument("stores", nargs="+", type=Path, help="feature store directories (each with manifest.json)")
    p.add_argument("--mode", choices=("always", "first_use"), default="always",
                   help="always (default): rehash every file; first_use: rehash only files changed "
                        "since the last recorded verification")
    args = p.parse_args(argv)
    from urbannav_jax.data.store import FeatureStore

    for path in args.stores:
        store = FeatureStore.open(path)
        report = store.check_integrity(args.mode)
        print(f"{path}: ok ({report})")


def summary_main(argv: list[str] | None = None) -> None:
    from urbannav_jax.models.summary import main as summary

    summary(argv)


def import_torch_main(argv: list[str] | None = None) -> None:
    from urbannav_jax.interop.torch_import import main as import_torch

    import_torch(argv)


def _delegate(module: str, function: str = "main"):
    """A subcommand whose parser lives in its own module, imported only when it runs."""

    def run(argv: list[str] | None = None):
        import importlib

        return getattr(importlib.import_module(module), function)(argv)

    run.__name__ = f"{module.rsplit('.', 1)[-1]}_{function}"
    return run


# (command, entry, one line for ``urbannav --help``), in the order a user meets them
_TABLE = (
    ("Train and evaluate", (
        ("train", train_main, "train the policy and evaluate it (the main job; python train.py is the same)"),
        ("sweep", _delegate("urbannav_jax.training.sweep"), "train a grid of configs, vmapped or one by one"),
        ("tables", tables_main, "the benchmark tables (AOE, MAOE, ADE, MADE) of finished runs"),
        ("plot", _delegate("urbannav_jax.plot"), "runs' curves and a grid of their test predictions (PNG)"),
        ("summary", summary_main, "a config's parameter count by module (no weights allocated)"),
    )),
    ("Deploy", (
        ("export", _delegate("urbannav_jax.export"), "a run -> a policy bundle for the robot runtime (and ONNX)"),
        ("replay", _delegate("urbannav_jax.replay"), "drive a bundle through recorded frames or a ROS bag"),
        ("import-torch", import_torch_main, "the authors' PyTorch checkpoint -> a run directory"),
    )),
    ("Build a dataset", (
        ("build-dataset", _delegate("urbannav_jax.curate.build"),
         "walking videos + VO poses -> clips, poses, filter, VLM annotation"),
        ("split-video", _delegate("urbannav_jax.official.video"), "videos -> 1 FPS clips in the official layout"),
        ("import-poses", _delegate("urbannav_jax.curate.trajectories"), "VO poses -> each clip's traj_data.txt"),
        ("filter-report", _delegate("urbannav_jax.curate.filter"), "which clips the quality filter keeps, and why"),
        ("annotate", _delegate("urbannav_jax.curate.annotate"), "landmarks and instructions from a VLM"),
        ("review", _delegate("urbannav_jax.curate.review"), "HTML pages to accept or reject instructions"),
        ("apply-review", _delegate("urbannav_jax.curate.review", "apply_main"), "apply the review's decisions"),
        ("validate", _delegate("urbannav_jax.official.validate"), "check an official-layout dataset"),
        ("extract", extract_main, "a dataset -> frozen CLIP/DINOv2 feature stores (sharded, resumable)"),
        ("merge-stores", _delegate("urbannav_jax.extract.merge"), "merge the shard jobs' stores"),
        ("verify", verify_main, "check feature stores: hashes, index tables, NaN/inf"),
    )),
    ("The embedded benchmark", (
        ("closed-loop", _delegate("urbannav_jax.sim"), "run policies in the simulated city"),
        ("benchmark", _delegate("urbannav_jax.benchmark"), "every method on the embedded benchmark"),
        ("dagger", _delegate("urbannav_jax.projects.grounding.dagger"),
         "a policy's closed-loop states as training samples"),
        ("decision-windows", _delegate("urbannav_jax.projects.grounding.decision_windows"),
         "open-loop turns at the test walks' intersections"),
    )),
)
COMMANDS = {name: entry for _, rows in _TABLE for name, entry, _ in rows}


def usage() -> str:
    """``urbannav --help``: every command with one line, grouped."""
    lines = ["usage: urbannav COMMAND [ARGS ...] [--debug]   (urbannav COMMAND --help for its options)"]
    for group, rows in _TABLE:
        lines += ["", f"{group}:"] + [f"  {name:<17}{text}" for name, _, text in rows]
    lines += ["", f"--debug (or {errors.DEBUG_ENV}=1) shows the traceback of an input error."]
    return "\n".join(lines)


TRAINING_COMMANDS = ("train", "sweep")  # the processes whose steps allocate large buffers (host_memory.py)


def main(argv: list[str] | None = None) -> None:
    """``urbannav COMMAND ...``. Called with no ``argv`` it is this process's entry, and a training
    command first re-executes itself with huge-page allocation (``host_memory``)."""
    if argv is None and sys.argv[1:2] and sys.argv[1] in TRAINING_COMMANDS:
        host_memory.reexec_with_huge_pages()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] in (["-h"], ["--help"], ["help"]):
        print(usage())
        sys.exit(0)
    if not argv:
        print(usage(), file=sys.stderr)
        sys.exit(errors.EXIT_USER_ERROR)
    if argv[0] not in COMMANDS:
        print(f"error: urbannav: unknown command {argv[0]!r} (see urbannav --help)", file=sys.stderr)
        sys.exit(errors.EXIT_USER_ERROR)
    errors.run_command(COMMANDS[argv[0]], argv[1:])


def train_entry() -> None:
    """``python train.py``: the train command under the same error layer as ``urbannav``."""
    host_memory.reexec_with_huge_pages()
    errors.run_command(train_main, sys.argv[1:])


if __name__ == "__main__":
    main()
