"""``urbannav plot RUN_DIR [RUN_DIR ...]``: a run's curves and test predictions as PNGs.

- ``curves.png``: each run's ``metrics.jsonl`` in four panels, one line per run (several runs
  overlaid): the training loss and the learning rate at every logged step, and validation AOE
  and ADE at every validation. Into ``--out`` (default: the first run's ``plots/``).
- ``predictions.png``, for each finished run (its final params; an unfinished one gets a line
  saying so): a grid of test windows, one row
  per evaluation split (test_seen, test_unseen), drawn in the walker's frame: the past poses,
  the true and the predicted waypoints, and the arrival probability against the label. The
  windows are a seeded draw (``--seed``) from the split's fixed evaluation set, so every run of
  the same data shows the same windows. Into the run's own ``plots/`` (or ``--out/<run>/``).

matplotlib (the ``plots`` extra) is imported only here, with the Agg backend; the predictions
import JAX and the model only when they are drawn. The main job writes both when matplotlib is
installed (``training/experiment.py``).
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from pathlib import Path

from urbannav_jax import atomic
from urbannav_jax.errors import ArgumentParser, UserError

CURVES_FILE = "curves.png"
PREDICTIONS_FILE = "predictions.png"
WINDOWS_PER_SPLIT = 6
# (split, key, panel title, y label, log scale)
PANELS = (("train", "loss", "training loss", "loss (window mean)", True),
          ("train", "lr", "learning rate", "lr", False),
          ("val", "AOE", "validation AOE", "degrees", False),
          ("val", "ADE", "validation ADE", "step units", False))


class PlotError(UserError, ValueError):
    """A run directory without curves, or matplotlib missing."""


def read_records(run_dir: Path) -> list[dict]:
    """The run's metrics records; a line cut off by a kill is skipped."""
    path = Path(run_dir) / "metrics.jsonl"
    if not path.is_file():
        raise PlotError(f"{path}: no such file (expected a run directory that has trained)")
    records = []
    for line in path.read_text(encoding="utf-8").splitlines():
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(record, dict) and isinstance(record.get("step"), int):
            records.append(record)
    return records


def series(records: list[dict], split: str, key: str) -> tuple[list[int], list[float]]:
    points = sorted((r["step"], float(r[key])) for r in records if r.get("split") == split
                    and isinstance(r.get(key), (int, float)) and math.isfinite(r[key]))
    return [s for s, _ in points], [v for _, v in points]


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise PlotError("urbannav plot needs matplotlib (pip install 'urbannav-jax[plots]')") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, out_png: Path) -> Path:
    import matplotlib.pyplot as plt

    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic.replacing(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return out_png


def plot_curves(run_dirs: Sequence[Path], out_png: Path) -> Path:
    """Four panels (PANELS), one line per run, into ``out_png`` (atomically)."""
    plt = _pyplot()

    runs = [(Path(d).name, read_records(Path(d))) for d in run_dirs]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), constrained_layout=True)
    for ax, (split, key, title, ylabel, log) in zip(axes.flat, PANELS, strict=True):
        for name, records in runs:
            x, y = series(records, split, key)
            if x:
                ax.plot(x, y, marker="o" if split == "val" else None, markersize=3, label=name)
        if log and ax.has_data():
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel("step")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if ax.has_data():
            ax.legend(fontsize=8)
        else:
            ax.text(0.5, 0.5, f"no {split} {key} records", ha="center", va="center", transform=ax.transAxes)
    return _save(fig, out_png)


# ----------------------------------------------------------------------------- test predictions


def predictable(run_dir: Path) -> bool:
    """Whether the run has final params to predict with; a finished run whose evaluation stores are
    not where its config says is an error (checked before anything is drawn)."""
    from urbannav_jax.run_files import RunDir

    run = RunDir(run_dir)
    if not run.finished:
        return False
    cfg = run.config
    root = Path(cfg.data.root) / cfg.data.dataset
    for split in cfg.data.eval_splits:
        if not (root / split / "manifest.json").is_file():
            raise PlotError(f"{root / split}: the run's evaluation store is not there (data.root="
                            f"{cfg.data.root!r}); pass --no-predictions to draw its curves only")
    return True


def test_windows(run_dir: Path, per_split: int = WINDOWS_PER_SPLIT, seed: int = 0) -> dict[str, dict]:
    """``{split: {past, gt, pred, p_arrive, arrived}}``: the run's policy on ``per_split`` windows of each
    evaluation split's fixed evaluation set (a ``seed``-ed draw), in the walker's frame, step units."""
    import numpy as np

    from urbannav_jax import distributed
    from urbannav_jax.data import pipeline
    from urbannav_jax.evaluation import scoring
    from urbannav_jax.evaluation.predictions import policy_predictor
    from urbannav_jax.run_files import RunDir

    run = RunDir(run_dir)
    cfg = run.config
    predictor = policy_predictor(run.load_variables(), cfg, distributed.make_mesh())
    out = {}
    for split, (store, store_dir) in scoring.open_eval_stores(cfg).items():
        eval_set = pipeline.ensure_eval_set(store, store_dir, cfg.sampler, seed=cfg.data.eval_seed,
                                            samples_per_goal=cfg.eval.samples_per_goal)
        rows = np.sort(np.random.default_rng(seed).choice(len(eval_set), min(per_split, len(eval_set)),
                                                          replace=False))
        picked = dataclasses.replace(eval_set, specs=type(eval_set.specs)(*(a[rows] for a in eval_set.specs)),
                                     noise_seed=eval_set.noise_seed[rows])
        # one padded batch of the evaluation's own size: the shape validation already compiled
        batch = next(iter(pipeline.eval_batches(store, picked, cfg.sampler, cfg.eval.batch_size,
                                                **scoring.pixel_kwargs(cfg, store))))
        pred = predictor(batch)
        n = len(rows)
        logit = None if pred.arrival_logit is None else np.asarray(pred.arrival_logit)[:n]
        out[split] = {"past": np.asarray(batch.past)[:n], "gt": np.asarray(batch.waypoints)[:n],
                      "pred": np.asarray(pred.waypoints)[:n], "arrived": np.asarray(batch.arrived)[:n],
                      "p_arrive": None if logit is None else 1.0 / (1.0 + np.exp(-logit))}
    return out


def plot_predictions(run_dir: Path, out_png: Path, *, per_split: int = WINDOWS_PER_SPLIT, seed: int = 0) -> Path:
    """A row of test windows per evaluation split (see the module docstring), into ``out_png``."""
    plt = _pyplot()
    windows = test_windows(Path(run_dir), per_split, seed)
    cols = max(len(w["gt"]) for w in windows.values())
    fig, axes = plt.subplots(len(windows), cols, figsize=(2.6 * cols, 2.9 * len(windows)), squeeze=False,
                             constrained_layout=True)
    for r, (split, w) in enumerate(windows.items()):
        for c in range(cols):
            ax = axes[r, c]
            if c >= len(w["gt"]):
                ax.axis("off")
                continue
            past, gt, pred = w["past"][c], w["gt"][c], w["pred"][c]
            # [x, z]: x to the walker's right, z ahead; the current pose is the origin
            ax.plot(past[:, 0], past[:, 1], "o-", color="0.55", markersize=3, label="past")
            ax.plot([0, *gt[:, 0]], [0, *gt[:, 1]], "o-", color="tab:green", markersize=3, label="true")
            ax.plot([0, *pred[:, 0]], [0, *pred[:, 1]], "s--", color="tab:red", markersize=3, label="predicted")
            ax.plot(0, 0, "k^", markersize=6)
            ax.set_aspect("equal", adjustable="datalim")
            ax.grid(alpha=0.3)
            ax.tick_params(labelsize=7)
            arrival = "" if w["p_arrive"] is None else f"p(arrive) {w['p_arrive'][c]:.2f} / {int(w['arrived'][c])}"
            ax.set_title(f"{split} #{c}\n{arrival}", fontsize=8)
            if c == 0:
                ax.set_ylabel("ahead (steps)", fontsize=8)
            if r == len(windows) - 1:
                ax.set_xlabel("right (steps)", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{Path(run_dir).name}: test windows in the walker's frame (label 1 = arrived)", fontsize=10)
    return _save(fig, out_png)


def main_job_plots(run_dirs: Sequence[Path]) -> list[Path]:
    """The main job's pictures: the policy's and its controls' curves, and the policy's test windows,
    in the policy's ``plots/``; nothing without matplotlib (a line says how to get them), and only
    process 0 of a multi-process job draws."""
    import importlib.util

    import jax

    if jax.process_index() != 0:
        return []
    if importlib.util.find_spec("matplotlib") is None:
        print("plots skipped: matplotlib is not installed (pip install 'urbannav-jax[plots]', then urbannav plot "
              + " ".join(str(d) for d in run_dirs) + ")")
        return []
    folder = Path(run_dirs[0]) / "plots"
    return [plot_curves(run_dirs, folder / CURVES_FILE), plot_predictions(run_dirs[0], folder / PREDICTIONS_FILE)]


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog="urbannav plot", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with metrics.jsonl)")
    p.add_argument("--out", type=Path, default=None,
                   help="folder for the PNGs (default: curves.png in the first run's plots/, each run's "
                        "predictions.png in its own plots/)")
    p.add_argument("--no-predictions", action="store_true", help="draw the curves only (no model, no data)")
    p.add_argument("--seed", type=int, default=0, help="which test windows predictions.png shows (default 0)")
    args = p.parse_args(argv)
    finished = []
    for run in args.runs:  # every input checked before anything is written
        read_records(run)
        if not args.no_predictions and predictable(run):
            finished.append(run)
    if args.out is not None and args.out.exists() and not args.out.is_dir():
        raise PlotError(f"{args.out}: --out exists and is not a folder")
    curves = (args.out or args.runs[0] / "plots") / CURVES_FILE
    if curves.parent.exists() and not curves.parent.is_dir():
        raise PlotError(f"{curves.parent}: exists and is not a folder")
    print(plot_curves(args.runs, curves))
    for run in args.runs if not args.no_predictions else ():
        if run not in finished:
            print(f"{run}: no final params yet (the run has not finished): curves only")
            continue
        folder = args.out / run.name if args.out is not None and len(args.runs) > 1 else args.out or run / "plots"
        print(plot_predictions(run, folder / PREDICTIONS_FILE, seed=args.seed))
    return 0
