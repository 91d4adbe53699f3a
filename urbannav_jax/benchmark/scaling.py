"""Data scaling: test metrics against the number of training walks, with 95% intervals over seeds.

``OUT/scaling.csv``: one row per (fraction, split, metric) with the mean, the interval's bounds
and every seed's value; ``OUT/scaling.png``: AOE and ADE panels against the training walks, a
line per test split with the interval shaded (matplotlib, Agg backend, imported only here; without
it the CSV is still written and a one-line note says why there is no figure).
"""

from __future__ import annotations

import csv
import io
import math
from pathlib import Path

from urbannav_jax import atomic
from urbannav_jax.benchmark import intervals
from urbannav_jax.benchmark.plan import Job, Plan
from urbannav_jax.benchmark.seeds import seed_metrics

METRICS = ("AOE", "ADE")
SPLITS = ("test_seen", "test_unseen")
CSV_FILE, FIGURE_FILE = "scaling.csv", "scaling.png"


def records(plan: Plan, jobs: list[Job], results: dict[str, dict], mode: str) -> list[dict]:
    """[{fraction, trajectories, split, metric, mean, ci_low, ci_high, values: {seed: v}}], by fraction."""
    scaling_jobs = [j for j in jobs if "scaling" in j.parts]
    per_variant = seed_metrics(scaling_jobs, results, mode)
    out = []
    for variant in sorted({j.variant for j in scaling_jobs}, key=lambda v: _first(scaling_jobs, v).fraction):
        j = _first(scaling_jobs, variant)
        by_seed = per_variant.get(variant, {})
        for split in SPLITS:
            for metric in METRICS:
                values = {s: rows[split][metric] for s, rows in sorted(by_seed.items()) if split in rows}
                if not values:
                    continue
                e = intervals.estimate(list(values.values()))
                low, high = intervals.bounds(e)
                out.append({"fraction": j.fraction, "trajectories": j.trajectories, "split": split, "metric": metric,
                            "mean": e.mean, "ci_low": low, "ci_high": high, "values": values})
    return out


def _first(jobs: list[Job], variant: str) -> Job:
    return next(j for j in jobs if j.variant == variant)


def _num(v: float) -> str:
    return "" if v is None or math.isnan(v) else f"{v:.4f}"


def to_csv(recs: list[dict], seeds: int) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["fraction", "trajectories", "split", "metric", "mean", "ci_low", "ci_high",
                *(f"seed_{s}" for s in range(seeds))])
    for r in recs:
        w.writerow([f"{r['fraction']:g}", r["trajectories"], r["split"], r["metric"], _num(r["mean"]),
                    _num(r["ci_low"]), _num(r["ci_high"]), *(_num(r["values"].get(s, math.nan)) for s in range(seeds))])
    return buf.getvalue()


def markdown(recs: list[dict]) -> str:
    lines = ["| walks | fraction | split | metric | mean | 95% interval |", "|---:|---:|:---|:---|---:|:---|"]
    for r in recs:
        ci = "–" if math.isnan(r["ci_low"]) else f"[{r['ci_low']:.3f}, {r['ci_high']:.3f}]"
        lines.append(f"| {r['trajectories']} | {r['fraction']:g} | {r['split']} | {r['metric']} | "
                     f"{r['mean']:.3f} | {ci} |")
    return "\n".join(lines) + "\n"


def figure(path: Path, recs: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(METRICS), figsize=(9, 3.6), constrained_layout=True)
    for ax, metric in zip(axes, METRICS):
        for split in SPLITS:
            rs = sorted((r for r in recs if r["metric"] == metric and r["split"] == split),
                        key=lambda r: r["trajectories"])
            if not rs:
                continue
            x = [r["trajectories"] for r in rs]
            line, = ax.plot(x, [r["mean"] for r in rs], marker="o", label=split.replace("_", " "))
            low = [r["ci_low"] if not math.isnan(r["ci_low"]) else r["mean"] for r in rs]
            high = [r["ci_high"] if not math.isnan(r["ci_high"]) else r["mean"] for r in rs]
            ax.fill_between(x, low, high, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_xlabel("training walks")
        ax.set_ylabel(f"{metric} ({'degrees' if metric == 'AOE' else 'step units'})")
        ax.set_title(f"{metric}: mean and 95% interval over seeds")
        ax.grid(alpha=0.3)
        ax.legend()
    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)


def write(out: Path, recs: list[dict], seeds: int) -> tuple[list[Path], str]:
    """(paths written, a note: empty, or why there is no figure)."""
    paths = [atomic.write_text(out / CSV_FILE, to_csv(recs, seeds))]
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        note = "no scaling.png: matplotlib is not installed (pip install -e '.[plots]')"
        print(f"warning: {note}", flush=True)
        return paths, note
    figure(out / FIGURE_FILE, recs)
    return paths + [out / FIGURE_FILE], ""
