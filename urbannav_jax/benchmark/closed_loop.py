"""Closed loop: seed 0 of every Table 1 method and the scripted oracle on one fixed episode set.

The episodes are ``sim.episodes.episode_set(synth, split, condition, K, seed=0)`` for every split
and condition, the drivers and scores the sim's own (``sim.cli.evaluate`` / ``load_policy``,
``sim.scoring``), each policy stopping after the drive-on steps calibrated on its own training walks
(``sim.arrival``). The baselines drive like UrbanNav: ``RunPolicy`` calls ``policy.forward``, which
dispatches on ``model.policy`` (NoMaD samples its diffusion chain from ``model.baseline.sample_seed``).
Each method's episode results are cached in ``OUT/closed_loop/<job id>.json`` (the oracle's in
``oracle.json``), keyed by what they depend on (the params' SHA-256, K, the sim and synth
settings), so a rerun redoes none of them.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax import atomic
from urbannav_jax import config as config_lib
from urbannav_jax.benchmark import plan as plan_lib
from urbannav_jax.benchmark.plan import Job, Plan

DIR = "closed_loop"
SEED = 0
ORACLE = "oracle"


def _key(plan: Plan, episodes: int, params_sha256: str | None) -> dict[str, Any]:
    from urbannav_jax.config import SimConfig

    # "scored": what a cached result holds; results cached before the route turns and the approach
    # decisions were scored are driven again
    return {"episodes_per_condition": episodes, "seed": SEED, "params_sha256": params_sha256,
            "sim": dataclasses.asdict(SimConfig()), "synth": config_lib.to_dict(plan.base)["synth"],
            "scored": "turns+approach"}


def _to_json(results) -> list[dict]:
    return [{"episode_id": r.episode_id, "method": r.method, "outcome": r.outcome, "path_m": r.path_m,
             "shortest_m": r.shortest_m, "final_distance_m": r.final_distance_m, "steps": r.steps,
             "reached": r.reached, "turns_reached": r.turns_reached, "turns_taken": r.turns_taken,
             "sighted_turns_reached": r.sighted_turns_reached, "sighted_turns_taken": r.sighted_turns_taken,
             "approach_steps": r.approach_steps, "approach_right": r.approach_right}
            for r in results]


def _from_json(rows: list[dict]):
    from urbannav_jax.sim.rollout import EpisodeResult

    return [EpisodeResult(path=np.zeros((0, 2)), **r) for r in rows]


def _cached(path: Path, key: dict) -> list | None:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return _from_json(data["results"]) if data.get("key") == key else None


def methods_to_drive(plan: Plan, jobs: list[Job]) -> list[Job]:
    """Seed 0 of each Table 1 method, in Table 1 order: those in ``jobs`` and those an earlier
    invocation finished (so a ``--variants`` subset still tables every method trained so far)."""
    selected = {j.job_id for j in jobs}

    def usable(j: Job) -> bool:
        return j.job_id in selected or (plan.runs_dir / j.job_id / "results.json").is_file()

    by_variant = {j.variant: j for j in plan.jobs if j.seed == SEED and "closed_loop" in j.parts and usable(j)}
    return [by_variant[v.key] for v in plan_lib.TABLE1 if v.key in by_variant]


def run(plan: Plan, jobs: list[Job], episodes: int) -> dict[str, Any]:
    """Drive (or read from the cache) every method; write the tables. Returns paths, tables, a note."""
    from urbannav_jax.config import SimConfig
    from urbannav_jax.sim import episodes as episodes_lib
    from urbannav_jax.sim.cli import Method, drive_on_steps, evaluate, load_policy
    from urbannav_jax.sim.scoring import breakdown, conditions_table, decisions_table
    from urbannav_jax.synth.build import Encoders
    from urbannav_jax.tables import to_csv, to_markdown

    out = plan.out / DIR
    synth, sim = plan.base.synth, SimConfig()
    t0 = time.perf_counter()
    eps = [e for split in episodes_lib.SPLITS for cond in episodes_lib.CONDITIONS
           for e in episodes_lib.episode_set(synth, split, cond, episodes, SEED)]
    enc = Encoders.of(synth)
    all_results, driven, cached, skipped = [], [], [], []
    todo: list[tuple[str, Path, Job | None]] = [(j.label, out / f"{j.job_id}.json", j)
                                                 for j in methods_to_drive(plan, jobs)]
    todo.append((ORACLE, out / f"{ORACLE}.json", None))
    for label, cache, job in todo:
        sha = None
        if job is not None:
            run_dir = plan.runs_dir / job.job_id
            sha = json.loads((run_dir / "results.json").read_text(encoding="utf-8")).get("params_sha256")
        key = _key(plan, episodes, sha)
        hit = _cached(cache, key)
        if hit is not None:
            all_results += hit
            cached.append(label)
            continue
        try:
            if job is None:
                method = Method(label, None)
            else:
                policy = load_policy(plan.runs_dir / job.job_id)[0]
                method = Method(label, policy, drive_on=drive_on_steps(policy, "auto", enc, sim)[0])
            res = evaluate([method], eps, enc, synth, sim, SEED)
        except Exception as e:  # one method that cannot drive must not cost the others' results
            skipped.append(f"{label} ({type(e).__name__}: {e})")
            print(f"closed loop: skipped {label}: {type(e).__name__}: {e}", flush=True)
            continue
        atomic.write_text(cache, json.dumps({"key": key, "results": _to_json(res)}, indent=1) + "\n")
        all_results += res
        driven.append(label)
        print(f"closed loop: {label}: {len(res)} episodes", flush=True)
    bd = breakdown(eps, all_results)
    paths, texts = [], []
    for split in episodes_lib.SPLITS:
        for kind, table in (("conditions", conditions_table(bd, split)), ("decisions", decisions_table(bd, split))):
            for ext, render in (("md", to_markdown), ("csv", to_csv)):
                paths.append(atomic.write_text(out / f"{kind}_{split}.{ext}", render(table)))
            texts.append(to_markdown(table))
    labels = list(dict.fromkeys(r.method for r in all_results))
    if labels:  # each method against UrbanNav (or the first that drove) on the same episodes
        from urbannav_jax.sim import significance

        reference = plan_lib.URBANNAV.label if plan_lib.URBANNAV.label in labels else labels[0]
        tests = significance.compare(eps, all_results, reference)
        for split in tests:
            table = significance.table(tests, split)
            for ext, render in (("md", to_markdown), ("csv", to_csv)):
                paths.append(atomic.write_text(out / f"significance_{split}.{ext}", render(table)))
            texts.append(to_markdown(table))
        paths.append(atomic.write_text(out / "significance.json", json.dumps(tests, indent=1) + "\n"))
        from urbannav_jax.benchmark import figures

        if figures.available():
            paths.append(figures.success_figure(out / figures.SUCCESS_FILE, tests))
    note = (f"{len(eps)} episodes per method ({episodes} per split and condition, seed {SEED}); "
            f"driven now: {', '.join(driven) or 'none'}; from the cache: {', '.join(cached) or 'none'}"
            + (f"; skipped: {'; '.join(skipped)}" if skipped else "") + f" ({time.perf_counter() - t0:.0f} s)")
    print("closed loop: " + note, flush=True)
    return {"paths": paths, "tables": texts, "note": note, "skipped": skipped}
