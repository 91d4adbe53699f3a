"""The main job and the benchmark tables built from run directories.

``run_main_job(cfg)``: make sure the data exists (building the embedded benchmark on first
use), train the policy, train each control (the text-blind model), score the constant-velocity
baseline on the same fixed evaluation sets, and write the paper's Table 1 layout.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax import tables
from urbannav_jax.config import Config
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.training import baselines, loop, run_files

SYNTH_DATASET = "urbannav_synth"
METRIC_KEYS = ("AOE", "MAOE", "ADE", "MADE")


def ensure_data(cfg: Config) -> Path:
    root = Path(cfg.data.root) / cfg.data.dataset
    if cfg.data.dataset == SYNTH_DATASET:
        from urbannav_jax import synth

        t0 = time.perf_counter()
        built = not (root / cfg.data.train_split / "manifest.json").is_file()
        synth.ensure_benchmark(root, cfg.synth)
        if built:
            print(f"built the embedded benchmark in {root} ({time.perf_counter() - t0:.1f} s)", flush=True)
        return root
    for split in (cfg.data.train_split, *cfg.data.eval_splits):
        if not (root / split / "manifest.json").is_file():
            raise FileNotFoundError(
                f"{root / split}: no feature store (manifest.json missing). Build it with "
                "`python -m urbannav_jax.extract` (see README, 'Training on the real UrbanNav data')."
            )
    return root


def control_config(cfg: Config, control: str) -> Config:
    if control == "text_blind":
        train = dataclasses.replace(cfg.train, text_blind=True, name=f"{cfg.train.name}_text_blind", controls=())
        return dataclasses.replace(cfg, train=train)
    raise ValueError(f"train.controls: unknown control {control!r} (known: 'text_blind')")


def baseline_results(cfg: Config, name: str) -> dict:
    if name != "constant_velocity":
        raise ValueError(f"eval.baselines: unknown baseline {name!r} (known: 'constant_velocity')")
    root = Path(cfg.data.root) / cfg.data.dataset
    pred = cfg.sampler.pred

    def predictor(batch):
        return {"waypoints": baselines.constant_velocity(np.asarray(batch.past, np.float32), pred)}

    out = {}
    for split in cfg.data.eval_splits:
        store = FeatureStore.open(root / split)
        out[split] = loop.evaluate_predictor(predictor, store, root / split, cfg)
    return out


def table_rows(named_results: dict[str, dict]) -> dict[str, dict[str, dict]]:
    """{method: results["splits"]} -> {method: {split: exact metrics}} for tables.py."""
    return {m: {s: r[s]["exact"] for s in r} for m, r in named_results.items()}


def run_main_job(cfg: Config) -> dict[str, Any]:
    t0 = time.perf_counter()
    ensure_data(cfg)
    runs = {"UrbanNav (ours)": loop.train_and_evaluate(cfg)}
    for control in cfg.train.controls:
        ccfg = control_config(cfg, control)
        runs[f"UrbanNav, {control.replace('_', '-')}"] = loop.train_and_evaluate(ccfg)
    split_results = {m: r["splits"] for m, r in runs.items()}
    for b in cfg.eval.baselines:
        split_results[b.replace("_", " ")] = baseline_results(cfg, b)

    run = run_files.RunDir(Path(cfg.train.run_dir) / cfg.train.name)
    rows = table_rows(split_results)
    written = tables.write_tables(run.path / "tables", rows)
    summary = {
        "wall_time_s": time.perf_counter() - t0,
        "methods": {m: {s: {k: v["exact"][k] for k in METRIC_KEYS} for s, v in r.items()} for m, r in split_results.items()},
        "tables": [str(p) for p in written],
    }
    run_files.atomic.write_text(run.path / "main_job.json", json.dumps(summary, indent=2, allow_nan=True))
    print()
    print(tables.to_markdown(tables.table1(rows)))
    print()
    for line in beat_checks(rows, cfg):
        print(line)
    print(f"\nmain job done in {summary['wall_time_s']:.0f} s; run directory: {run.path}")
    return summary


def beat_checks(rows: dict[str, dict[str, dict]], cfg: Config) -> list[str]:
    """One line per reference method: does the policy beat it on test-unseen AOE and ADE?"""
    ours, split = "UrbanNav (ours)", "test_unseen"
    if split not in rows.get(ours, {}):
        return []
    lines = []
    for method, by_split in rows.items():
        if method == ours or split not in by_split:
            continue
        wins = [k for k in ("AOE", "ADE") if rows[ours][split][k] < by_split[split][k]]
        verdict = "beats" if len(wins) == 2 else "does NOT beat"
        lines.append(
            f"{ours} {verdict} {method} on {split}: AOE {rows[ours][split]['AOE']:.2f} vs "
            f"{by_split[split]['AOE']:.2f}, ADE {rows[ours][split]['ADE']:.3f} vs {by_split[split]['ADE']:.3f}"
        )
    return lines
