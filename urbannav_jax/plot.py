"""``urbannav plot RUN_DIR [RUN_DIR ...]``: a run's curves as a PNG, several runs overlaid.

Reads each run's ``metrics.jsonl`` and draws four panels, one line per run: the training loss
and the learning rate at every logged step, and validation AOE and ADE at every validation.
Writes ``curves.png`` into ``--out`` (default: the first run's ``plots/``). matplotlib (the
``plots`` extra) is imported only here, with the Agg backend.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

from urbannav_jax import atomic
from urbannav_jax.errors import ArgumentParser, UserError

CURVES_FILE = "curves.png"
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


def plot_curves(run_dirs: Sequence[Path], out_png: Path) -> Path:
    """Four panels (PANELS), one line per run, into ``out_png`` (atomically)."""
    try:
        import matplotlib
    except ImportError:
        raise PlotError("urbannav plot needs matplotlib (pip install 'urbannav-jax[plots]')") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    out_png.parent.mkdir(parents=True, exist_ok=True)
    with atomic.replacing(out_png) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return out_png


def main(argv: Sequence[str] | None = None) -> int:
    p = ArgumentParser(prog="urbannav plot", description=__doc__.splitlines()[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (each with metrics.jsonl)")
    p.add_argument("--out", type=Path, default=None, help="folder for curves.png (default: RUN_DIR/plots)")
    args = p.parse_args(argv)
    for run in args.runs:  # every input checked before anything is written
        read_records(run)
    out = (args.out or args.runs[0] / "plots") / CURVES_FILE
    if out.parent.exists() and not out.parent.is_dir():
        raise PlotError(f"{out.parent}: --out exists and is not a folder")
    print(plot_curves(args.runs, out))
    return 0
