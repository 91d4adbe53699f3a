"""The main job: data, the policy, its controls, the baselines, Table 1.

``run_main_job(cfg)``: check every run directory the job will use (the policy's and each
control's) against its recorded config, make sure the data exists (building the embedded
benchmark on first use), train the policy, train each control (the text-blind model), score
the constant-velocity baseline on the same fixed evaluation sets, and write the paper's Table 1
layout, filled with ``eval.mode`` metrics. A job stopped by ``train.stop_after`` skips the
controls and the tables and says how to resume.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

from urbannav_jax import atomic, distributed, run_files, tables
from urbannav_jax.config import CONTROLS, Config
from urbannav_jax.errors import UserError
from urbannav_jax.evaluation import baselines as baselines_lib
from urbannav_jax.evaluation import rescore, scoring
from urbannav_jax.training import loop

SYNTH_DATASET = "urbannav_synth"
METRIC_KEYS = ("AOE", "MAOE", "ADE", "MADE")
OURS = "UrbanNav (ours)"


class MissingStoreError(UserError, FileNotFoundError):
    pass


class UnknownControlError(UserError, ValueError):
    pass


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
            raise MissingStoreError(
                f"{root / split}: no feature store (manifest.json missing). Build it with "
                "`urbannav extract` (see docs/real-data.md)."
            )
    return root


def control_config(cfg: Config, control: str) -> Config:
    if control == "text_blind":
        train = dataclasses.replace(cfg.train, text_blind=True, name=f"{cfg.train.name}_text_blind", controls=())
        return dataclasses.replace(cfg, train=train)
    raise UnknownControlError(f"train.controls: unknown control {control!r} (known: {', '.join(CONTROLS)})")


def control_label(control: str) -> str:
    return f"UrbanNav, {control.replace('_', '-')}"


def run_main_job(cfg: Config) -> dict[str, Any]:
    t0 = time.perf_counter()
    distributed.initialize(cfg.dist)  # first: a multi-process job must join before JAX starts
    jobs = {OURS: cfg, **{control_label(c): control_config(cfg, c) for c in cfg.train.controls}}
    for job_cfg in jobs.values():  # reject a mismatched command before any data work or any write
        loop.check_run_dir(job_cfg)
    if distributed.is_primary():  # one process builds the embedded benchmark, the others wait for it
        ensure_data(cfg)
    distributed.barrier("urbannav data ready")
    if not distributed.is_primary():
        ensure_data(cfg)  # built by now: checks the stores exist
    first = loop.train_and_evaluate(cfg)
    if "preempted_at" in first:
        print("main job preempted; the controls, the baselines and the tables did not run. Run the same command "
              "to resume from the checkpoint.", flush=True)
        return {"preempted_at": first["preempted_at"], "steps": first["steps"], "checkpoint": first["checkpoint"]}
    if "stopped_at" in first:
        skipped = [f"the {c.replace('_', '-')} control" for c in cfg.train.controls] + ["the baselines"]
        print(f"main job stopped early; skipped: {', '.join(skipped)} and the tables. Run the same command "
              "without train.stop_after to finish the policy; the rest runs after it.", flush=True)
        return {"stopped_at": first["stopped_at"], "steps": first["steps"]}
    runs = {OURS: first}
    for label, job_cfg in list(jobs.items())[1:]:
        runs[label] = loop.train_and_evaluate(job_cfg)
        if "preempted_at" in runs[label]:
            print(f"main job preempted while training {label}; run the same command to resume it and finish "
                  "the job.", flush=True)
            return {"preempted_at": runs[label]["preempted_at"], "steps": runs[label]["steps"],
                    "checkpoint": runs[label]["checkpoint"]}
    split_results = {m: r["splits"] for m, r in runs.items()}
    stores = scoring.open_eval_stores(cfg)
    for b in cfg.eval.baselines:
        split_results[baselines_lib.display_name(b)] = baselines_lib.baseline_results(cfg, b, stores)

    run_dir = loop.run_path(cfg)
    mode = cfg.eval.mode
    rows = rescore.table_rows(split_results, mode)
    caption = rescore.caption(mode, cfg.eval.official_batch_size, published=False)
    # Process 0 writes (run_files.primary_only); the others computed the same rows and write nothing.
    written = run_files.primary_only(tables.write_tables)(run_dir / "tables", rows, captions={"table1": caption}) or []
    summary = {
        "wall_time_s": time.perf_counter() - t0,
        "mode": mode,
        "methods": {m: {s: {k: v[k] for k in METRIC_KEYS} for s, v in r.items()} for m, r in rows.items()},
        "tables": [str(p) for p in written],
        "runs": [str(loop.run_path(c)) for c in jobs.values()],  # the policy's first, then its controls'
    }
    run_files.primary_only(atomic.write_text)(run_dir / "main_job.json", json.dumps(summary, indent=2, allow_nan=True))
    print()
    print(tables.to_markdown(tables.table1(rows, caption=caption)))
    print()
    for line in beat_checks(rows):
        print(line)
    print(f"\nmain job done in {summary['wall_time_s']:.0f} s; run directory: {run_dir}")
    return summary


def beat_checks(rows: dict[str, dict[str, dict]]) -> list[str]:
    """One line per reference method: does the policy beat it on test-unseen AOE and ADE?"""
    split = "test_unseen"
    if split not in rows.get(OURS, {}):
        return []
    lines = []
    for method, by_split in rows.items():
        if method == OURS or split not in by_split:
            continue
        wins = [k for k in ("AOE", "ADE") if rows[OURS][split][k] < by_split[split][k]]
        verdict = "beats" if len(wins) == 2 else "does NOT beat"
        lines.append(
            f"{OURS} {verdict} {method} on {split}: AOE {rows[OURS][split]['AOE']:.2f} vs "
            f"{by_split[split]['AOE']:.2f}, ADE {rows[OURS][split]['ADE']:.3f} vs {by_split[split]['ADE']:.3f}"
        )
    return lines
