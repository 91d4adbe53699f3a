"""``urbannav closed-loop RUN_DIR``: drive a run's policy through the procedural cities.

    urbannav closed-loop runs/urbannav_small --compare runs/urbannav_small_text_blind \
        --episodes 12 --split seen unseen --out runs/urbannav_small/closed_loop
    urbannav closed-loop runs/urbannav_small sim.max_v=1.2 sim.pedestrian_collisions=none

Writes into ``--out`` (default ``RUN_DIR/closed_loop``): ``closed_loop.json`` (every score and
the settings), ``conditions_<split>.{md,csv}``, ``decisions_<split>.{md,csv}``,
``episodes.csv`` (one row per episode and method) and ``episodes.mp4`` (a top view of a few).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import io
import json
import time
from pathlib import Path

import numpy as np

from urbannav_jax import atomic, config_args
from urbannav_jax import config as config_lib
from urbannav_jax.config import PEDESTRIAN_RULES, SimConfig
from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.sim import episodes as episodes_lib
from urbannav_jax.sim import significance
from urbannav_jax.sim.agents import OracleDriver, PolicyDriver, RunPolicy
from urbannav_jax.sim.rollout import EpisodeResult, run_episode
from urbannav_jax.sim.scoring import breakdown, conditions_table, decisions_table, to_json
from urbannav_jax.synth import language
from urbannav_jax.synth.build import Encoders
from urbannav_jax.tables import to_csv, to_markdown


class ClosedLoopError(UserError, ValueError):
    """A run directory or option the closed loop cannot use."""


@dataclasses.dataclass
class Method:
    name: str
    policy: RunPolicy | None  # None: the oracle
    random_instruction: bool = False
    drive_on: int | None = None  # steps driven once the arrival rule fires; None: the label's count


def drive_on_steps(policy: RunPolicy, how: str, enc: Encoders, sim: SimConfig) -> tuple[int | None, dict]:
    """``--drive-on``: "auto" calibrates on the run's training walks (``sim.arrival``), "label" is
    the label's own count, an integer is taken as given. (steps or None, what to report)."""
    if how == "label":
        return None, {"drive_on": "label"}
    if how == "auto":
        from urbannav_jax.sim.arrival import calibrate

        cal = calibrate(policy, enc, sim)
        return cal.drive_on, cal.to_json()
    return int(how), {"drive_on": int(how)}


def load_policy(run_dir: Path) -> tuple[RunPolicy, object]:
    """The run's policy and its config; the run must be trained on the embedded benchmark."""
    from urbannav_jax.run_files import RunDir

    if not (run_dir / "config.yaml").is_file() or not (run_dir / "params.safetensors").is_file():
        raise ClosedLoopError(f"{run_dir}: expected a run directory with config.yaml and params.safetensors")
    run = RunDir(run_dir)
    cfg = run.config
    if cfg.data.dataset != "urbannav_synth":
        raise ClosedLoopError(f"{run_dir}/config.yaml: data.dataset={cfg.data.dataset!r}; the closed loop "
                              "runs in the embedded benchmark's cities, expected 'urbannav_synth'")
    pol = RunPolicy(cfg, run.load_variables(), cfg.synth.d_v, cfg.synth.d_t, text_blind=cfg.train.text_blind)
    return pol, cfg


def _driver(method: Method, ep, sim: SimConfig, enc: Encoders, synth_cfg, seed: int):
    c = episodes_lib.city(synth_cfg, ep.split, ep.city_index)
    if method.policy is None:
        return OracleDriver(ep, sim, c)
    text = ep.instruction
    if method.random_instruction:  # another landmark of the same city, named by the same generator
        rng = np.random.default_rng(np.random.SeedSequence([seed, 7, *map(ord, ep.episode_id)]))
        other = int(rng.integers(0, len(c.landmarks) - 1))
        other += other >= ep.goal
        text = language.instruction(c, other, rng, noisy=False)
    feature = enc.text([text])[0]
    size = method.policy.cfg.data.frame_size if method.policy.reads_pixels else None
    return PolicyDriver(method.policy, sim, feature, size, method.drive_on)


def evaluate(methods: list[Method], eps: list, enc: Encoders, synth_cfg, sim: SimConfig, seed: int,
             progress: bool = False) -> list[EpisodeResult]:
    results = []
    for m in methods:
        for k, ep in enumerate(eps):
            driver = _driver(m, ep, sim, enc, synth_cfg, seed)
            results.append(run_episode(ep, m.name, driver, enc, synth_cfg, sim, seed))
            if progress and (k + 1) % 10 == 0:
                print(f"  {m.name}: {k + 1}/{len(eps)} episodes", flush=True)
    return results


def episodes_csv(eps: list, results: list[EpisodeResult]) -> str:
    by_id = {e.episode_id: e for e in eps}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["episode", "method", "split", "condition", "decisions", "outcome", "spl", "path_m",
                "shortest_m", "final_distance_m", "reached", "turns_reached", "turns_taken", "sighted_turns_reached",
                "sighted_turns_taken", "approach_steps", "approach_right", "steps", "instruction"])
    for r in results:
        e = by_id[r.episode_id]
        w.writerow([r.episode_id, r.method, e.split, e.condition, e.decisions, r.outcome, f"{r.spl:.4f}",
                    f"{r.path_m:.2f}", f"{r.shortest_m:.2f}", f"{r.final_distance_m:.2f}", int(r.reached),
                    r.turns_reached, r.turns_taken, r.sighted_turns_reached, r.sighted_turns_taken,
                    r.approach_steps, r.approach_right, r.steps, e.instruction])
    return buf.getvalue()


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="urbannav closed-loop", description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path)
    p.add_argument("--compare", nargs="*", default=[],
                   help="more run directories (e.g. the text-blind control) driven on the same episodes")
    p.add_argument("--episodes", type=int, default=12, help="episodes per split and condition")
    p.add_argument("--split", nargs="+", default=list(episodes_lib.SPLITS), choices=episodes_lib.SPLITS)
    p.add_argument("--conditions", nargs="+", default=list(episodes_lib.CONDITIONS),
                   choices=episodes_lib.CONDITIONS)
    p.add_argument("--no-oracle", action="store_true")
    p.add_argument("--no-random-instruction", action="store_true")
    p.add_argument("--pedestrian-collisions", choices=PEDESTRIAN_RULES, default=None,
                   help="which pedestrian contacts end an episode: the ones the agent drives into (at_fault, "
                        "the default: the city's pedestrians never make way), any, or none (pedestrians are "
                        "seen but never collide)")
    p.add_argument("--arrival-threshold", type=float, default=None,
                   help="the Navigator's arrival probability above which a step counts as arrived "
                        f"(default {SimConfig.arrival_threshold})")
    p.add_argument("--arrival-steps", type=int, default=None,
                   help=f"consecutive arrived steps before the agent stops (default {SimConfig.arrival_steps})")
    p.add_argument("--drive-on", default="auto", metavar="auto|label|N",
                   help="steps driven once the arrival rule fires: auto (default) calibrates each run on its "
                        "own training walks, label takes the label's count (pred + 2 - arrival steps)")
    p.add_argument("--mode-memory", type=float, default=None,
                   help="with several predicted paths (model.waypoint_modes > 1): 0 (default) follows each "
                        "step's best-scored path, as the policy was trained and exported; a memory in (0, 1) "
                        "follows the best of the path scores filtered over the steps")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--video", type=int, default=4, help="episodes drawn into episodes.mp4 (0: none)")
    p.add_argument("--maps", type=int, default=None,
                   help="episodes of the run's own policy drawn as maps/<episode>.png (default: all; 0: none)")
    p.add_argument("--out", type=Path, default=None)
    config_args.add_overrides(p, "sim.max_v=1.2", "closed-loop (sim.*)")
    return p


def _check_args(args) -> Path:
    """Every option checked before any work; returns the output directory."""
    if args.episodes < 1:
        raise ClosedLoopError(f"--episodes {args.episodes}: expected an integer >= 1")
    if args.arrival_threshold is not None and not 0.0 <= args.arrival_threshold < 1.0:
        raise ClosedLoopError(f"--arrival-threshold {args.arrival_threshold}: expected a probability in [0, 1)")
    if args.arrival_steps is not None and args.arrival_steps < 1:
        raise ClosedLoopError(f"--arrival-steps {args.arrival_steps}: expected an integer >= 1")
    if args.drive_on not in ("auto", "label") and not (args.drive_on.isdigit() and int(args.drive_on) >= 0):
        raise ClosedLoopError(f"--drive-on {args.drive_on}: expected auto, label or an integer >= 0")
    if args.mode_memory is not None and not 0.0 <= args.mode_memory < 1.0:
        raise ClosedLoopError(f"--mode-memory {args.mode_memory}: expected a number in [0, 1)")
    if args.video < 0:
        raise ClosedLoopError(f"--video {args.video}: expected a number of episodes >= 0")
    if args.maps is not None and args.maps < 0:
        raise ClosedLoopError(f"--maps {args.maps}: expected a number of episodes >= 0")
    out = args.out or args.run_dir / "closed_loop"
    if out.exists() and not out.is_dir():
        raise ClosedLoopError(f"--out {out}: is a file; expected an output directory")
    return out


def _calibrate(methods: list[Method], how: str, enc: Encoders, sim: SimConfig) -> dict[str, dict]:
    """Each policy's drive-on after its arrival rule fires, calibrated once per policy on its own
    training walks (``drive_on_steps``); returns what each method's calibration found."""
    calibration = {}
    for m in methods:
        if m.policy is not None:
            key = id(m.policy)
            if key not in calibration:
                calibration[key] = drive_on_steps(m.policy, how, enc, sim)
            m.drive_on = calibration[key][0]
    drive_on = {m.name: calibration[id(m.policy)][1] for m in methods if m.policy is not None}
    for method_name, rep in drive_on.items():
        print(f"  {method_name}: drive on {rep['drive_on']}" + (f" steps after the arrival rule fires (fired on "
              f"{rep['fired']} of {rep['approaches']} training-walk approaches)" if "fired" in rep else ""), flush=True)
    return drive_on


def sim_config(args: argparse.Namespace, extra: list[str]) -> SimConfig:
    """The closed loop's constants: the defaults, then the ``sim.key=value`` overrides, then the flags given."""
    overrides = [*config_args.overrides(args), *extra]
    for text in overrides:
        if not text.startswith("sim."):
            raise ClosedLoopError(f"override {text!r}: only sim.* keys apply here")
    flags = {"pedestrian_collisions": args.pedestrian_collisions, "arrival_threshold": args.arrival_threshold,
             "arrival_steps": args.arrival_steps, "mode_memory": args.mode_memory}
    sim = config_lib.load_config(None, overrides).sim
    return dataclasses.replace(sim, **{k: v for k, v in flags.items() if v is not None})


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_intermixed_args(argv)
    compare, extra = config_args.split_overrides(args.compare)  # an override after --compare's paths
    args.compare = [Path(c) for c in compare]
    out = _check_args(args)
    sim = sim_config(args, extra)
    policy, cfg = load_policy(args.run_dir)
    others = [(path, *load_policy(path)) for path in args.compare]
    for path, _, c in others:
        if c.synth != cfg.synth:
            raise ClosedLoopError(f"{path}/config.yaml: its synth section differs from {args.run_dir}'s; "
                                  "compared runs must share the benchmark")
    name = cfg.train.name or args.run_dir.name
    methods = [Method(name, policy)]
    if not args.no_random_instruction:
        methods.append(Method(f"{name} (random instruction)", policy, random_instruction=True))
    methods += [Method(c.train.name or path.name, p) for path, p, c in others]
    if not args.no_oracle:
        methods.append(Method("oracle", None))
    t0 = time.perf_counter()
    enc = Encoders.of(cfg.synth)
    drive_on = _calibrate(methods, args.drive_on, enc, sim)
    eps = [e for split in args.split for cond in args.conditions
           for e in episodes_lib.episode_set(cfg.synth, split, cond, args.episodes, args.seed)]
    print(f"closed loop: {len(eps)} episodes x {len(methods)} methods", flush=True)
    results = evaluate(methods, eps, enc, cfg.synth, sim, args.seed, progress=True)
    wall = time.perf_counter() - t0
    bd = breakdown(eps, results)
    for split in args.split:
        for kind, table in (("conditions", conditions_table(bd, split)), ("decisions", decisions_table(bd, split))):
            atomic.write_text(out / f"{kind}_{split}.md", to_markdown(table))
            atomic.write_text(out / f"{kind}_{split}.csv", to_csv(table))
            print(to_markdown(table))
    atomic.write_text(out / "episodes.csv", episodes_csv(eps, results))
    tests = significance.compare(eps, results, reference=name)
    atomic.write_text(out / "significance.md", "\n\n".join(to_markdown(significance.table(tests, s))
                                                             for s in tests) + "\n")
    report = {"run_dir": str(args.run_dir), "compare": [str(p) for p in args.compare], "seed": args.seed,
              "episodes_per_condition": args.episodes, "splits": args.split, "conditions": args.conditions,
              "sim": dataclasses.asdict(sim), "drive_on": drive_on, "scores": to_json(bd), "significance": tests,
              "wall_s": round(wall, 2), "wall_s_per_episode_run": round(wall / max(len(results), 1), 3)}
    atomic.write_text(out / "closed_loop.json", json.dumps(report, indent=2, sort_keys=True) + "\n")
    by_id = {e.episode_id: e for e in eps}
    own = [r for r in results if r.method == name]

    def drawn(picks):
        return [(episodes_lib.city(cfg.synth, by_id[r.episode_id].split, by_id[r.episode_id].city_index),
                 by_id[r.episode_id], r) for r in picks]

    if args.video > 0:
        from urbannav_jax.sim.video import write_video

        write_video(out / "episodes.mp4", drawn(own[: args.video]), sim.substeps)
    if args.maps != 0:
        from urbannav_jax.sim.video import write_maps

        maps = write_maps(out / "maps", drawn(own if args.maps is None else own[: args.maps]))
        print(f"{len(maps)} episode maps in {out / 'maps'}")
    print(f"wrote {out} ({wall:.1f} s, {wall / max(len(results), 1):.2f} s per episode run)")
    return 0
