"""``urbannav benchmark``: train the plan's jobs (resumably), then write every table and figure.

    urbannav benchmark --out runs/benchmark [--config F] [key=value ...] [--steps 1000] [--seeds 3]
                       [--only table1,table3,scaling,closed_loop] [--closed-loop-episodes 4] [--dry-run]

Before any work and any write: the plan is built (every config validated), compared with
``OUT/plan.json`` (another plan is refused in one line naming the field), and every job's run
directory is checked against its recorded config. A rerun skips finished jobs (their saved
results are reported), resumes a half-trained one from its checkpoint and goes on; a preempted
job stops the plan (rerun to resume). ``OUT/benchmark.json`` records the wall time of every
invocation and job.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from urbannav_jax import atomic
from urbannav_jax.benchmark import plan as plan_lib
from urbannav_jax.benchmark.plan import BenchmarkError, Job, Plan

BENCHMARK_JSON = "benchmark.json"


# ----------------------------------------------------------------------------- progress


def _clock(seconds: float) -> str:
    s = int(round(max(seconds, 0.0)))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}" if s >= 3600 else f"{s // 60}:{s % 60:02d}"


class Progress:
    """One line per job boundary on stderr: jobs and steps done over the plan, elapsed, ETA.

    The ETA divides the steps left by the throughput this invocation measured (job wall time,
    compile and scoring included, over steps trained); before a first job ends it uses the
    plan's per-step estimate. Plain lines, TTY or not: one per job, never a carriage return."""

    WIDTH = 24

    def __init__(self, plan: Plan, jobs: list[Job], done_steps: dict[str, int], stream=None):
        self.plan, self.jobs, self.stream = plan, jobs, stream or sys.stderr
        self.total = plan.steps * len(jobs)
        self.done_steps = dict(done_steps)
        self.jobs_done = 0
        self.t0 = time.perf_counter()
        self.trained_steps, self.trained_s = 0, 0.0

    def job_done(self, job: Job, trained_steps: int, wall_s: float) -> None:
        self.jobs_done += 1
        self.done_steps[job.job_id] = self.plan.steps
        if trained_steps > 0:
            self.trained_steps += trained_steps
            self.trained_s += wall_s

    def eta(self) -> float:
        left_jobs = [j for j in self.jobs if self.done_steps.get(j.job_id, 0) < self.plan.steps]
        left = sum(self.plan.steps - self.done_steps.get(j.job_id, 0) for j in left_jobs)
        if self.trained_steps:
            return left * self.trained_s / self.trained_steps
        return plan_lib.estimate_seconds(self.plan, left_jobs) * (left / max(len(left_jobs) * self.plan.steps, 1))

    def line(self, next_job: str | None = None) -> str:
        done = sum(min(v, self.plan.steps) for k, v in self.done_steps.items() if k in {j.job_id for j in self.jobs})
        share = done / max(self.total, 1)
        fill = int(round(share * self.WIDTH))
        text = (f"benchmark [{'#' * fill}{'.' * (self.WIDTH - fill)}] {self.jobs_done}/{len(self.jobs)} jobs, "
                f"{done:,}/{self.total:,} steps ({100 * share:.0f}%), elapsed {_clock(time.perf_counter() - self.t0)}")
        if done < self.total:
            text += f", ETA {_clock(self.eta())}" + ("" if self.trained_steps else " (estimated)")
        return text + (f"; next: {next_job}" if next_job else "")

    def show(self, next_job: str | None = None) -> None:
        print(self.line(next_job), file=self.stream, flush=True)


# ----------------------------------------------------------------------------- job state (read only)


def checkpoint_step(run_path: Path) -> int:
    """The newest step checkpoint of a run directory (0: none)."""
    steps = [int(p.name) for p in (run_path / "checkpoints").glob("*") if p.is_dir() and p.name.isdigit()]
    return max(steps, default=0)


def job_state(plan: Plan, job: Job) -> tuple[str, int]:
    """("finished" | "partial" | "new", steps already trained) of a job's run directory."""
    path = plan.runs_dir / job.job_id
    if (path / "params.safetensors").is_file() and (path / "results.json").is_file():
        return "finished", plan.steps
    step = checkpoint_step(path)
    return ("partial", step) if step else ("new", 0)


# ----------------------------------------------------------------------------- dry run


def describe(plan: Plan, jobs: list[Job], parts: tuple[str, ...], episodes: int) -> str:
    states = {j.job_id: job_state(plan, j) for j in jobs}
    sizes = ", ".join(str(k) for _, k in plan_lib.scaling_sizes(plan.train_trajectories))
    lines = [f"benchmark plan: out {plan.out}, config {plan.config_path or '(defaults)'}, {plan.steps:,} steps per "
             f"job, {plan.seeds} seed(s), baselines at {plan.baseline_size} sizes",
             f"overrides: {' '.join(plan.overrides) or '(none)'}",
             f"parts: {', '.join(parts)}" + (f" ({episodes} closed-loop episodes per split and condition)"
                                              if "closed_loop" in parts else ""),
             f"training trajectories after the validation split: n = {plan.train_trajectories}; scaling subsets "
             f"{sizes} (and n: the UrbanNav jobs)",
             f"jobs: {len(jobs)} ({len(jobs) * plan.steps:,} training steps), run directories {plan.runs_dir}/<id>"]
    width = max((len(j.job_id) for j in jobs), default=0)
    lw = max((len(j.label) for j in jobs), default=0)
    for j in jobs:
        state, step = states[j.job_id]
        own = " ".join(o for o in j.overrides if not o.startswith(("model.baseline_", "model.unet_", "model.lelan_")))
        sized = " (+ small baseline sizes)" if len(own.split()) < len(j.overrides) else ""
        where = {"finished": "  [finished]", "partial": f"  [checkpoint at step {step}]", "new": ""}[state]
        lines.append(f"  {j.job_id:<{width}}  {j.label:<{lw}}  {','.join(j.parts):<32} {own or '-'}{sized}{where}")
    left = [j for j in jobs if states[j.job_id][0] != "finished"]
    est = plan_lib.estimate_seconds(plan, left, episodes if "closed_loop" in parts else 0)
    lines.append(f"estimated time on a 2-core CPU: about {est / 60:.0f} min for {len(left)} job(s) left "
                 f"(~{plan_lib.JOB_OVERHEAD_S:.0f} s compile and scoring a job, "
                 f"{min(plan_lib.SECONDS_PER_STEP.values()) * 1000:.0f}-"
                 f"{max(plan_lib.SECONDS_PER_STEP.values()) * 1000:.0f} ms a step by policy"
                 + (", closed loop included" if "closed_loop" in parts else "") + ")")
    lines.append("dry run: nothing trained, nothing written")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- running


def machine() -> dict[str, Any]:
    return {"cpu_count": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
            "processor": platform.processor() or platform.machine()}


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _write_summary(plan: Plan, summary: dict) -> None:
    atomic.write_text(plan.out / BENCHMARK_JSON, json.dumps(summary, indent=2, allow_nan=True) + "\n")


def check_subsets(plan: Plan, jobs: list[Job]) -> None:
    """Every data-scaling subset holds at least one batch of usable goals: a too-small subset stops
    the command here, not after an hour of the other jobs."""
    from urbannav_jax.data import pipeline
    from urbannav_jax.data.store import FeatureStore

    sizes = sorted({j.cfg.data.max_train_trajectories for j in jobs if j.cfg.data.max_train_trajectories > 0})
    if not sizes:
        return
    d = plan.base.data
    store = FeatureStore.open(Path(d.root) / d.dataset / d.train_split)
    for k in sizes:
        train, _ = pipeline.split_trajectories(store, val_fraction=d.val_fraction, seed=d.val_seed,
                                               max_train_trajectories=k)
        goals = pipeline.num_usable_goals(store, plan.base.sampler, train)
        if goals < plan.base.train.batch_size:
            raise BenchmarkError(f"{store.path}: the data-scaling subset of {k} trajectories has {goals} usable "
                                 f"goals, fewer than one batch (train.batch_size={plan.base.train.batch_size}); "
                                 "use a larger store or a smaller train.batch_size")


def run(plan: Plan, jobs: list[Job], parts: tuple[str, ...], episodes: int, *, recorded: bool,
        progress_stream=None) -> dict[str, Any]:
    """Check, train, report. Returns the benchmark summary (what benchmark.json holds)."""
    from urbannav_jax.training import experiment, loop

    started = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
    t0 = time.perf_counter()
    for j in jobs:  # a run directory of another config stops everything before any write
        loop.check_run_dir(j.cfg)
    experiment.ensure_data(plan.base)
    n = plan_lib.count_train_trajectories(plan.base)
    if n != plan.train_trajectories:
        raise BenchmarkError(f"{plan.base.data.root}/{plan.base.data.dataset}/{plan.base.data.train_split}: holds "
                             f"{n} training trajectories after the validation split, the plan sized the scaling "
                             f"subsets for {plan.train_trajectories}; rerun to plan with the built store")
    check_subsets(plan, jobs)
    if not recorded:
        atomic.write_text(plan.out / plan_lib.PLAN_FILE, json.dumps(plan_lib.plan_record(plan), indent=2) + "\n")

    previous = _read_json(plan.out / BENCHMARK_JSON)
    summary: dict[str, Any] = {"plan": str(plan.out / plan_lib.PLAN_FILE), "machine": machine(),
                               "invocations": previous.get("invocations", []), "jobs": previous.get("jobs", {})}
    invocation = {"started_utc": started, "parts": list(parts), "jobs": [j.job_id for j in jobs]}
    states = {j.job_id: job_state(plan, j) for j in jobs}
    progress = Progress(plan, jobs, {k: s for k, (_, s) in states.items()}, progress_stream)
    bars = sys.stderr.isatty()  # the loop's per-job bar on a terminal only: a log gets our lines alone
    results: dict[str, dict] = {}
    progress.show(jobs[0].job_id if jobs else None)
    for i, j in enumerate(jobs):
        state, _ = states[j.job_id]
        tj = time.perf_counter()
        res = loop.train_and_evaluate(j.cfg, progress=None if bars else False)
        wall = time.perf_counter() - tj
        record = summary["jobs"].setdefault(j.job_id, {"train_wall_s": 0.0})
        if "preempted_at" in res:
            record.update(status="preempted", steps_done=res["preempted_at"])
            record["train_wall_s"] += wall
            invocation.update(wall_s=round(time.perf_counter() - t0, 1), stopped="preempted", at=j.job_id)
            summary["invocations"].append(invocation)
            _write_summary(plan, summary)
            print(f"benchmark preempted while training {j.job_id} (checkpoint at step {res['preempted_at']}); "
                  "run the same command to resume it and the rest of the plan", flush=True)
            return {**summary, "preempted_at": j.job_id}
        trained = 0 if state == "finished" else res["steps"] - int(res.get("resumed_from", 0))
        if trained:
            record["train_wall_s"] = round(record["train_wall_s"] + wall, 1)
        record.update(status="finished", steps=res.get("steps", plan.steps), last_wall_s=round(wall, 1),
                      how={"finished": "finished before", "partial": "resumed", "new": "trained"}[state])
        results[j.job_id] = res
        progress.job_done(j, trained, wall)
        progress.show(jobs[i + 1].job_id if i + 1 < len(jobs) else None)
        _write_summary(plan, {**summary, "invocations": summary["invocations"] + [
            {**invocation, "wall_s": round(time.perf_counter() - t0, 1), "stopped": "running"}]})

    from urbannav_jax.benchmark import report

    written = report.write_report(plan, jobs, parts, results, episodes)
    invocation.update(wall_s=round(time.perf_counter() - t0, 1), stopped="done",
                      trained=[k for k, (s, _) in states.items() if s != "finished"])
    summary["invocations"].append(invocation)
    summary["wall_s"] = invocation["wall_s"]
    summary["outputs"] = [str(p) for p in written]
    _write_summary(plan, summary)
    report.write_markdown(plan, parts, summary)
    print(f"benchmark done in {_clock(invocation['wall_s'])} ({len(invocation['trained'])} job(s) trained); "
          f"see {plan.out / report.BENCHMARK_MD}", flush=True)
    return summary


# ----------------------------------------------------------------------------- the command


def _parser() -> argparse.ArgumentParser:
    from urbannav_jax import config_args

    p = config_args.parser("urbannav benchmark", __doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, default=Path("runs/benchmark"), help="output directory (default runs/benchmark)")
    p.add_argument("--steps", type=int, default=1000,
                   help="training steps per job (default 1000: the whole plan in about an hour on 2 CPU cores)")
    p.add_argument("--seeds", type=int, default=3, help="seeds per method (train.seed = 0..N-1; default 3)")
    p.add_argument("--only", default=",".join(plan_lib.PARTS),
                   help=f"comma list of parts to run (default all: {','.join(plan_lib.PARTS)})")
    p.add_argument("--variants", default="", help="comma list of variants to train (default all): "
                   + ", ".join(plan_lib.variant_keys()))
    p.add_argument("--baseline-size", choices=("small", "published"), default="small",
                   help="the baselines at models.baselines.SMALL_OVERRIDES sizes (default) or their published ones")
    p.add_argument("--closed-loop-episodes", type=int, default=4,
                   help="closed-loop episodes per split and condition (default 4; 0 skips the closed loop)")
    p.add_argument("--dry-run", action="store_true", help="print the plan and the time estimate; write nothing")
    return p


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax import config as config_lib
    from urbannav_jax import config_args

    parser = _parser()
    args = parser.parse_intermixed_args(argv)
    if args.help:
        parser.print_help()
        print(f"\nconfig keys (set per job, refused as overrides: {', '.join(plan_lib.RESERVED)}):")
        print(config_lib.help_text(config_args.load(args, overrides=False)))
        return 0
    if args.closed_loop_episodes < 0:
        raise BenchmarkError(f"--closed-loop-episodes {args.closed_loop_episodes}: expected an integer >= 0")
    if args.out.exists() and not args.out.is_dir():
        raise BenchmarkError(f"--out {args.out}: is a file; expected the benchmark's output folder")
    path = config_args.config_path(args)
    parts = tuple(p.strip() for p in args.only.split(",") if p.strip())
    if args.closed_loop_episodes == 0:
        parts = tuple(p for p in parts if p != "closed_loop")
    variants = tuple(v.strip() for v in args.variants.split(",") if v.strip())
    plan = plan_lib.build_plan(path, args.overrides, steps=args.steps, seeds=args.seeds, out=args.out,
                               baseline_size=args.baseline_size)
    jobs = plan_lib.select(plan, parts, variants)
    recorded = plan_lib.check_against_recorded(plan)
    if "closed_loop" in parts and plan.base.data.dataset != "urbannav_synth":
        print(f"closed loop skipped: data.dataset={plan.base.data.dataset!r}; it runs in the embedded benchmark's "
              "cities only", flush=True)
        parts = tuple(p for p in parts if p != "closed_loop")
    if args.dry_run:
        print(describe(plan, jobs, parts, args.closed_loop_episodes))
        return 0
    run(plan, jobs, parts, args.closed_loop_episodes, recorded=recorded)
    return 0
