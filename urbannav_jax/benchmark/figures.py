"""The benchmark's tables as figures (matplotlib, the ``plots`` extra), beside their Markdown / CSV / LaTeX.

- ``table1.png``: test AOE and ADE of every method, test-seen and test-unseen bars side by side,
  each with its 95% Student-t interval over seeds (constant velocity: one deterministic score).
- ``table3.png``: the ablation's test-unseen AOE and ADE, the same way.
- ``closed_loop/success.png``: each method's closed-loop success rate per city split, with its
  exact (Clopper-Pearson) 95% interval, from the same numbers as ``significance_*.md``.

Without matplotlib the tables are still written and the report says why the figures are not.
"""

from __future__ import annotations

import importlib.util
import math
from pathlib import Path
from typing import Any

from urbannav_jax import atomic
from urbannav_jax.tables import Estimate

METRICS = (("AOE", "degrees"), ("ADE", "step units"))
SPLITS = ("test_seen", "test_unseen")
TABLE1_FILE, TABLE3_FILE, SUCCESS_FILE = "table1.png", "table3.png", "success.png"


def available() -> bool:
    return importlib.util.find_spec("matplotlib") is not None


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _value(cell: Any) -> tuple[float, float]:
    """(mean, half-width; 0 without an interval) of a table cell."""
    if isinstance(cell, Estimate):
        return cell.mean, 0.0 if math.isnan(cell.half_width) else cell.half_width
    return (math.nan, 0.0) if cell is None else (float(cell), 0.0)


def _bars(ax, names: list[str], groups: list[tuple[str, list[tuple[float, float]]]]) -> None:
    """Grouped bars: one group per name, one bar per (label, values) with its error bar."""
    width = 0.8 / len(groups)
    for g, (label, values) in enumerate(groups):
        x = [i + (g - (len(groups) - 1) / 2) * width for i in range(len(names))]
        ax.bar(x, [v for v, _ in values], width, yerr=[e for _, e in values], capsize=3, label=label)
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
    ax.grid(axis="y", alpha=0.3)


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    with atomic.replacing(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)
    return path


def table1_figure(path: Path, rows: dict[str, dict]) -> Path:
    """``rows``: {method: {split: {metric: Estimate | float}}}, as ``report.table1_rows`` makes them."""
    plt = _pyplot()
    names = list(rows)
    fig, axes = plt.subplots(1, len(METRICS), figsize=(10, 4), constrained_layout=True)
    for ax, (metric, unit) in zip(axes, METRICS, strict=True):
        _bars(ax, names, [(split.replace("_", " "), [_value(rows[n].get(split, {}).get(metric)) for n in names])
                          for split in SPLITS])
        ax.set_title(f"Table 1: {metric}, mean and 95% interval over seeds", fontsize=9)
        ax.set_ylabel(f"{metric} ({unit})")
        ax.legend(fontsize=8)
    return _save(fig, path)


def table3_figure(path: Path, rows: dict[str, dict]) -> Path:
    """``rows``: {variant: {"film", "hallucination", "metrics": {metric: Estimate}}} (test-unseen)."""
    plt = _pyplot()
    names = list(rows)
    fig, axes = plt.subplots(1, len(METRICS), figsize=(9, 3.8), constrained_layout=True)
    for ax, (metric, unit) in zip(axes, METRICS, strict=True):
        _bars(ax, names, [("test unseen", [_value(rows[n]["metrics"].get(metric)) for n in names])])
        ax.set_title(f"Table 3 (ablation): test-unseen {metric}", fontsize=9)
        ax.set_ylabel(f"{metric} ({unit})")
    return _save(fig, path)


def success_figure(path: Path, comparison: dict) -> Path:
    """``comparison``: ``sim.significance.compare``'s output; one bar per method and city split,
    with the exact interval as an asymmetric error bar."""
    plt = _pyplot()
    splits = [s for s in comparison if s != "all"]
    names = list(dict.fromkeys(m for s in splits for m in comparison[s]))
    fig, ax = plt.subplots(figsize=(max(5.0, 1.4 * len(names)), 4), constrained_layout=True)
    width = 0.8 / max(len(splits), 1)
    for g, split in enumerate(splits):
        rates, below, above = [], [], []
        for n in names:
            r = comparison[split].get(n)
            rate = math.nan if r is None else 100 * r["success"]
            low, high = (math.nan, math.nan) if r is None else (100 * v for v in r["interval_95"])
            rates.append(rate)
            below.append(0.0 if math.isnan(low) else rate - low)
            above.append(0.0 if math.isnan(high) else high - rate)
        x = [i + (g - (len(splits) - 1) / 2) * width for i in range(len(names))]
        ax.bar(x, rates, width, yerr=[below, above], capsize=3, label=f"{split} cities")
    ax.set_xticks(range(len(names)), names, rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(0, 100)
    ax.set_title("Closed loop: success rate, exact 95% interval", fontsize=9)
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)
