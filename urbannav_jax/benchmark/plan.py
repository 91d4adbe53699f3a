"""The benchmark's plan: every job, its resolved config and run directory. Pure (no jax, no writes).

Base config = ``--config`` + the user's ``key=value`` overrides + ``train.steps`` (validation
only at the end, no controls, no baselines: the benchmark trains and scores those itself). Each
job is the base plus its variant's keys and ``train.seed`` = one of ``range(seeds)``, trained in
``OUT/runs/<job id>``:

- Table 1: UrbanNav, ViNT + CLIP, NoMaD + CLIP, LeLaN (``model.policy``, at
  ``models.baselines.SMALL_OVERRIDES`` sizes with ``baseline_size="small"``), UrbanNav text-blind;
- Table 3: FiLM only (``model.hallucination=false``), Hallucination only (``model.film=false``),
  Neither; the full model is the Table 1 UrbanNav job, shared, not trained twice;
- data scaling: ``data.max_train_trajectories = round(f * n)`` for f in ``FRACTIONS``, n the
  training trajectories left after the validation split (a prefix of one shuffled list, so the
  subsets are nested); f = 1 is the UrbanNav job.

``plan_record`` is what ``OUT/plan.json`` holds; ``plan_difference`` says which field of a
recorded plan a new one changes (resumable keys, such as ``eval.*`` or ``train.log_every``, may
change: a finished run re-scores, an unfinished one resumes).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from urbannav_jax import config as config_lib
from urbannav_jax.errors import UserError

PARTS = ("table1", "table3", "scaling", "closed_loop")
FRACTIONS = (0.2, 0.4, 0.6, 0.8)
PLAN_FILE = "plan.json"
PLAN_FORMAT = 1
CHECKPOINTS_PER_JOB = 4  # intermediate checkpoints, so a killed job resumes near where it was
# Keys the plan sets per job: a user override of one would silently change what a row means.
# (train.controls and eval.baselines are always emptied: the benchmark trains and scores those itself.)
RESERVED = ("train.seed", "train.name", "train.run_dir", "train.steps", "train.eval_every", "train.text_blind",
            "model.policy", "model.film", "model.hallucination", "data.max_train_trajectories")
# Seconds per training step (data included) of each policy at the small config's sizes on a
# 2-core CPU, and the compile + scoring time of one job: only for the dry run's estimate. UrbanNav
# from the main job (4000 steps in 241 s); the baselines scaled by their step times against it
# (benchmarks/baselines_train_step.py: 114 / 52 / 168 / 11 ms for urbannav / vint / nomad / lelan).
SECONDS_PER_STEP = {"urbannav": 0.062, "vint_clip": 0.03, "nomad_clip": 0.092, "lelan": 0.02}
JOB_OVERHEAD_S = 40.0
CLOSED_LOOP_S_PER_EPISODE = 1.5


class BenchmarkError(UserError, ValueError):
    """A benchmark option, override or output directory that cannot be used."""


@dataclass(frozen=True)
class Variant:
    key: str  # the job id's stem and the --variants name
    label: str  # its row in the tables
    overrides: tuple[str, ...]
    parts: tuple[str, ...]
    film: bool = True
    hallucination: bool = True


URBANNAV = Variant("urbannav", "UrbanNav", (), ("table1", "table3", "scaling", "closed_loop"))
TABLE1 = (
    URBANNAV,
    Variant("vint_clip", "ViNT + CLIP", ("model.policy=vint_clip",), ("table1", "closed_loop")),
    Variant("nomad_clip", "NoMaD + CLIP", ("model.policy=nomad_clip",), ("table1", "closed_loop")),
    Variant("lelan", "LeLaN", ("model.policy=lelan",), ("table1", "closed_loop")),
    Variant("text_blind", "UrbanNav, text-blind", ("train.text_blind=true",), ("table1", "closed_loop")),
)
TABLE3 = (
    URBANNAV,
    Variant("ablate-no_hallucination", "FiLM only", ("model.hallucination=false",), ("table3",), hallucination=False),
    Variant("ablate-no_film", "Hallucination only", ("model.film=false",), ("table3",), film=False),
    Variant("ablate-neither", "Neither", ("model.film=false", "model.hallucination=false"), ("table3",),
            film=False, hallucination=False),
)
CONSTANT_VELOCITY = "Constant velocity"
ORDERING = ("UrbanNav", "LeLaN", "ViNT + CLIP", "NoMaD + CLIP")  # the paper's, best first (test-unseen AOE)


@dataclass(frozen=True)
class Job:
    job_id: str  # e.g. "urbannav-s0", "ablate-no_film-s2", "scale-0.4-s1"
    variant: str
    label: str
    seed: int
    parts: tuple[str, ...]
    overrides: tuple[str, ...]  # the job's own keys, over the base config
    fraction: float = 1.0
    trajectories: int = 0  # training trajectories (n for the full set)
    cfg: config_lib.Config | None = dataclasses.field(default=None, compare=False, repr=False)

    @property
    def policy(self) -> str:
        return self.cfg.model.policy if self.cfg is not None else "urbannav"


@dataclass(frozen=True)
class Plan:
    config_path: str | None
    overrides: tuple[str, ...]
    steps: int
    seeds: int
    baseline_size: str
    out: Path
    base: config_lib.Config
    train_trajectories: int
    jobs: tuple[Job, ...]

    @property
    def runs_dir(self) -> Path:
        return self.out / "runs"

    def job(self, job_id: str) -> Job:
        return next(j for j in self.jobs if j.job_id == job_id)


def _key(text: str) -> str:
    return config_lib.parse_override(text)[0]


def base_overrides(steps: int) -> list[str]:
    return [f"train.steps={steps}", f"train.eval_every={steps}", "train.controls=[]", "eval.baselines=[]"]


def checkpoint_default(steps: int) -> list[str]:
    every = steps // CHECKPOINTS_PER_JOB if steps >= 2 * CHECKPOINTS_PER_JOB else 0
    return [f"train.checkpoint_every={every}"]


def count_train_trajectories(cfg: config_lib.Config) -> int:
    """n: training trajectories after the validation split, as ``pipeline.split_trajectories`` cuts them.

    From the train store's manifest when it exists; for the embedded benchmark before it is built,
    from its config (``train_cities * walks_per_city`` walks)."""
    manifest = Path(cfg.data.root) / cfg.data.dataset / cfg.data.train_split / "manifest.json"
    if manifest.is_file():
        total = int(json.loads(manifest.read_text(encoding="utf-8"))["counts"]["trajectories"])
    elif cfg.data.dataset == "urbannav_synth":
        total = cfg.synth.train_cities * cfg.synth.walks_per_city
    else:
        raise BenchmarkError(f"{manifest}: no feature store, so the data-scaling subsets cannot be sized; build "
                             "it first (`urbannav extract`; docs/real-data.md)")
    return int(total * (1.0 - cfg.data.val_fraction))


def scaling_sizes(n: int, fractions: tuple[float, ...] = FRACTIONS) -> list[tuple[float, int]]:
    return [(f, max(1, round(f * n))) for f in fractions]


def build_plan(config_path: str | Path | None, overrides: list[str] | tuple[str, ...], *, steps: int, seeds: int,
               out: str | Path, baseline_size: str = "small", train_trajectories: int | None = None) -> Plan:
    """Every job of the benchmark, each config loaded and validated (raises before any work)."""
    from urbannav_jax.models.baselines import SMALL_OVERRIDES

    if steps < 1:
        raise BenchmarkError(f"--steps {steps}: expected an integer >= 1")
    if seeds < 1:
        raise BenchmarkError(f"--seeds {seeds}: expected an integer >= 1")
    if baseline_size not in ("small", "published"):
        raise BenchmarkError(f"--baseline-size {baseline_size!r}: expected small or published")
    overrides = tuple(overrides)
    for text in overrides:
        if _key(text) in RESERVED:
            raise BenchmarkError(f"override {text!r}: the benchmark sets {_key(text)} per job (use --steps / "
                                 "--seeds, or leave it out)")
    path = None if config_path is None else str(config_path)
    out = Path(out)
    head = checkpoint_default(steps)
    base = config_lib.load_config(path, head + list(overrides) + base_overrides(steps))
    n = count_train_trajectories(base) if train_trajectories is None else int(train_trajectories)

    def make(variant: str, label: str, seed: int, parts: tuple[str, ...], own: tuple[str, ...],
             fraction: float = 1.0, trajectories: int = 0) -> Job:
        job_id = f"{variant}-s{seed}"
        size = list(SMALL_OVERRIDES) if baseline_size == "small" and any(
            _key(o) == "model.policy" for o in own) else []
        fixed = [f"train.seed={seed}", f"train.run_dir={out / 'runs'}", f"train.name={job_id}"]
        cfg = config_lib.load_config(path, head + size + list(overrides) + list(own) + base_overrides(steps) + fixed)
        return Job(job_id, variant, label, seed, parts, tuple(size) + own, fraction, trajectories or n, cfg)

    # By part, then seed: an interrupted benchmark has one seed of every method first.
    jobs = [make(v.key, v.label, seed, v.parts, v.overrides) for seed in range(seeds) for v in TABLE1]
    jobs += [make(v.key, v.label, seed, v.parts, v.overrides)  # UrbanNav is Table 1's job, not trained twice
             for seed in range(seeds) for v in TABLE3 if v is not URBANNAV]
    jobs += [make(f"scale-{f:g}", f"{k} walks", seed, ("scaling",), (f"data.max_train_trajectories={k}",), f, k)
             for seed in range(seeds) for f, k in scaling_sizes(n)]
    return Plan(path, overrides, steps, seeds, baseline_size, out, base, n, tuple(jobs))


def variant_keys() -> list[str]:
    return [v.key for v in dict.fromkeys(TABLE1 + TABLE3)] + [f"scale-{f:g}" for f in FRACTIONS]


def select(plan: Plan, parts: tuple[str, ...] = PARTS, variants: tuple[str, ...] = ()) -> list[Job]:
    """The jobs ``parts`` need (closed_loop: seed 0 of each Table 1 method), optionally only ``variants``."""
    for p in parts:
        if p not in PARTS:
            raise BenchmarkError(f"--only {p!r}: expected a comma list of {', '.join(PARTS)}")
    known = variant_keys()
    for v in variants:
        if v not in known:
            raise BenchmarkError(f"--variants {v!r}: expected a comma list of {', '.join(known)}")

    def needed(j: Job) -> bool:
        if variants and j.variant not in variants:
            return False
        return any(p in parts for p in j.parts if p != "closed_loop") or ("closed_loop" in parts and j.seed == 0
                                                                          and "closed_loop" in j.parts)

    jobs = [j for j in plan.jobs if needed(j)]
    if not jobs:  # empty tables with exit 0 would read as a finished benchmark
        raise BenchmarkError(f"--only {','.join(parts)} --variants {','.join(variants)}: selects no job (none of "
                             f"these variants is in these parts' tables); drop --variants or pick its part")
    return jobs


def plan_record(plan: Plan) -> dict[str, Any]:
    return {
        "format": PLAN_FORMAT,
        "config": plan.config_path,
        "overrides": list(plan.overrides),
        "steps": plan.steps,
        "seeds": plan.seeds,
        "baseline_size": plan.baseline_size,
        "train_trajectories": plan.train_trajectories,
        "base_config": config_lib.to_dict(plan.base),
        "jobs": [{"id": j.job_id, "label": j.label, "seed": j.seed, "parts": list(j.parts),
                  "overrides": list(j.overrides), "fraction": j.fraction, "trajectories": j.trajectories}
                 for j in plan.jobs],
    }


def plan_difference(recorded: dict[str, Any], plan: Plan) -> tuple[str, Any, Any] | None:
    """(field, recorded value, new value) of the first difference that changes what is trained, else None."""
    now = plan_record(plan)
    for field in ("format", "steps", "seeds", "baseline_size", "train_trajectories"):
        if recorded.get(field) != now[field]:
            return field, recorded.get(field), now[field]
    try:
        before_cfg = config_lib.from_dict(recorded.get("base_config") or {}, "plan.json")
    except config_lib.ConfigError as e:
        return "base_config", str(e), "this version's config schema"
    resumable = config_lib.resumable_keys()
    before = {k: v for k, v, _ in config_lib.flat_items(before_cfg)}
    for key, value, _ in config_lib.flat_items(plan.base):
        if key not in resumable and before.get(key) != value:
            return f"base_config.{key}", before.get(key), value
    old_jobs = {j["id"]: j for j in recorded.get("jobs", [])}
    for j in now["jobs"]:
        if j["id"] not in old_jobs:
            return f"jobs[{j['id']}]", None, j
        if old_jobs[j["id"]] != j:
            return f"jobs[{j['id']}]", old_jobs[j["id"]], j
    extra = sorted(set(old_jobs) - {j["id"] for j in now["jobs"]})
    if extra:
        return f"jobs[{extra[0]}]", old_jobs[extra[0]], None
    return None


def check_against_recorded(plan: Plan) -> bool:
    """True when OUT/plan.json already records this plan; False when there is none. Raises a
    one-line BenchmarkError naming the file and the field when it records another plan."""
    path = plan.out / PLAN_FILE
    if not path.is_file():
        return False
    try:
        recorded = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise BenchmarkError(f"{path}: not a readable plan ({e}); remove it or give another --out") from None
    diff = plan_difference(recorded, plan)
    if diff is not None:
        field, was, now = diff
        raise BenchmarkError(f"{path}: this output directory holds a benchmark planned with another {field} "
                             f"(recorded {_short(was)}, now {_short(now)}); rerun with the recorded settings "
                             "(--steps, --seeds, --config, overrides) or give another --out")
    return True


def _short(v: Any) -> str:
    text = json.dumps(v, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def estimate_seconds(plan: Plan, jobs: list[Job], closed_loop_episodes: int = 0) -> float:
    """A rough wall-time estimate on a 2-core CPU (``SECONDS_PER_STEP``), for the dry run."""
    train = sum(plan.steps * SECONDS_PER_STEP.get(j.policy, 0.07) + JOB_OVERHEAD_S for j in jobs)
    methods = len({j.variant for j in jobs if "closed_loop" in j.parts and j.seed == 0}) + 1
    return train + methods * closed_loop_episodes * 8 * CLOSED_LOOP_S_PER_EPISODE
