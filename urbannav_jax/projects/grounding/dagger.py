"""A policy's own closed-loop states as training samples, labelled with the walk a benchmark walker
would take from there (DAgger: Ross, Gordon and Bagnell, AISTATS 2011).

    urbannav dagger RUN_DIR --episodes 128 --out runs/states.npz
    python train.py --config configs/grounded.yaml train.dagger_samples=runs/states.npz train.dagger_share=0.2

A policy trained on the walkers only ever sees the states walkers are in. In closed loop it comes to
a corner later in the turn than a walker would, or a little off the walking line, and there the
walkers' data says little about what to do (docs/research/grounding.md). Here the run's policy
drives episodes in the benchmark's training cities (the closed loop's ``seen`` split, with an
episode seed apart from the closed loop's default). At each step it records what the policy was
given (the context's features, the past poses, the instruction's feature) and labels it with the
walkers' way from the agent's pose to the named landmark: the episode's route rounded as the walkers
round theirs (``walks.walking_line``), at their pace (1 step a second, slower in the turns), from
the agent's offset back to the walking line over ``RETURN_M``. The hallucination targets are the
features of that walk's next frames, seen from the same renderer with the same noise.

Kept are the states a walker's non-arrival sample could be in: at least ``search_lower + 1`` steps
of walk from the goal (the arrival samples stay the walkers'), at most ``BEYOND_M`` farther from the
walking line than the walkers wander (farther, the agent has left the route), and by default only
about the route's turns, from ``BEFORE_TURN_M`` before a corner to ``AFTER_TURN_M`` past it: the
decisions the instruction settles (``--all-states`` keeps the straight walking too). The night
condition's stronger noise is not in the training data, so it is not recorded.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from urbannav_jax import atomic
from urbannav_jax.config import SimConfig
from urbannav_jax.data.batch import SAMPLE_FIELDS
from urbannav_jax.errors import ArgumentParser
from urbannav_jax.projects.grounding.recorded import RECORDED_SYNTH_KEYS
from urbannav_jax.sim import episodes as episodes_lib
from urbannav_jax.sim import world
from urbannav_jax.sim.agents import PolicyDriver, points_at, project_onto
from urbannav_jax.sim.episodes import Episode
from urbannav_jax.sim.rollout import feature_noise, run_episode, turn_vertices, warm_up_poses
from urbannav_jax.synth import walks
from urbannav_jax.synth.build import Encoders

CONDITIONS = ("normal", "noisy", "obstructed")  # the training data's noise: not the night's
WANDER = 0.4  # the walkers wander up to this share of the sidewalk's width off the walking line
BEYOND_M = 1.0  # states up to this much farther off are recorded (their label steps back); farther
# off, the agent has left the route and no walker's step would bring it back in one second
RETURN_M = 5.0  # the label's offset from the walking line decays over this length
BEFORE_TURN_M = walks.LOOKAHEAD  # turn states: from where the walkers choose their goal ...
AFTER_TURN_M = 5.0  # ... to this far past the corner
SEED = 1  # episode seed of the recorded episodes; the closed loop's default is 0
FORMAT = "urbannav-dagger/1"


@dataclasses.dataclass(frozen=True)
class WalkerWay:
    """The walking line of one episode's route and the walkers' pace along it."""

    path: np.ndarray  # (N, 2) dense, rounded corners
    s: np.ndarray  # (N,) arc length
    heading: np.ndarray  # (N,) radians, atan2(dx, dz)
    pace: np.ndarray  # (N,) factor on the walkers' straight-line speed: slower in turns

    @staticmethod
    def of(route: np.ndarray) -> WalkerWay:
        path = walks.walking_line(route)
        s, heading, curvature = walks.path_geometry(path)
        return WalkerWay(path, s, heading, 1.0 / walks.turn_slowdown(curvature))

    def ahead(self, s0: float, steps: int, step_m: float) -> np.ndarray:
        """(steps,) arc lengths of the next 1 Hz positions from ``s0`` at the walkers' pace."""
        out, s = np.empty(steps), s0
        for k in range(steps):
            s = s + step_m * float(np.interp(s, self.s, self.pace))
            out[k] = s
        return np.minimum(out, self.s[-1])


def label(way: WalkerWay, xz: np.ndarray, psi: float, s0: float, steps: int, step_m: float):
    """(waypoints (steps, 2) metres in the agent's frame, world positions (steps, 2), headings
    (steps,), distance to the walking line) of the walkers' way from the agent's pose at arc length
    ``s0``."""
    p0, n0 = points_at(way.path, way.s, np.array([s0]))
    offset = float((xz - p0[0]) @ n0[0])  # metres right of the walking line
    s_k = way.ahead(s0, steps, step_m)
    p_k, n_k = points_at(way.path, way.s, s_k)
    # Back to the line, not the walkers' wander: it only keeps an offset, and at its widest
    # (WANDER) the body clears the facade by a few centimetres.
    xz_k = p_k + n_k * (offset * np.exp(-(s_k - s0) / RETURN_M))[:, None]
    # the distance, not the offset: behind the route's start the nearest point is its first
    return world.relative_to(xz_k, xz, psi, 1.0), xz_k, np.interp(s_k, way.s, way.heading), \
        float(np.linalg.norm(xz - p0[0]))


class Recorder:
    """``run_episode``'s ``on_step``: the samples of one episode."""

    def __init__(self, ep: Episode, enc: Encoders, synth_cfg, sampler_cfg, sim: SimConfig, text: np.ndarray,
                 seed: int, turns_only: bool = True):
        self.ep, self.enc, self.sim, self.text = ep, enc, sim, text
        self.c = episodes_lib.city(synth_cfg, ep.split, ep.city_index)
        self.way = WalkerWay.of(ep.route)
        # the route's turns, as arc lengths of the walking line (None: every state is recorded)
        corners = ep.route[turn_vertices(ep.route)]
        self.turns = project_onto(self.way.path, self.way.s, corners.reshape(-1, 2)) if turns_only else None
        self.pred, self.min_left = sampler_cfg.pred, (sampler_cfg.search_lower + 1) * sim.step_length_m
        self.noise = feature_noise(synth_cfg.feature_noise, ep, sim)
        self.rng = np.random.default_rng(np.random.SeedSequence([seed, 11, *map(ord, ep.episode_id)]))
        self.s = 0.0
        # the positions of the context's frames: the warm-up walk, then every step (as the
        # Navigator's odometry gives them: the sim's odometry is exact)
        self.track = collections.deque([xz for xz, _, _ in warm_up_poses(ep, sim, sampler_cfg.context)],
                                       maxlen=sampler_cfg.context)
        self.samples: list[dict[str, np.ndarray]] = []

    def __call__(self, xz: np.ndarray, psi: float, clock: float, driver: PolicyDriver) -> None:
        self.track.append(np.array(xz, dtype=np.float64))
        self.s = float(project_onto(self.way.path, self.way.s, xz[None], np.array([self.s]))[0])
        if self.way.s[-1] - self.s < self.min_left:
            return
        if self.turns is not None and not ((self.s >= self.turns - BEFORE_TURN_M)
                                           & (self.s <= self.turns + AFTER_TURN_M)).any():
            return
        step_m = self.sim.step_length_m
        wp, xz_k, psi_k, off = label(self.way, xz, psi, self.s, self.pred, step_m)
        if off > WANDER * self.c.sidewalk + BEYOND_M:
            return
        future = [world.observe(self.enc, self.c, p, float(h), clock + k + 1, self.rng, self.noise)
                  for k, (p, h) in enumerate(zip(xz_k, psi_k))]
        self.samples.append({
            "obs": np.stack(driver.context).astype(np.float16),
            "future": np.stack(future).astype(np.float16),
            "text": self.text.astype(np.float16),
            "past": world.relative_to(np.stack(self.track), xz, psi, step_m).astype(np.float32),
            "waypoints": (wp / step_m).astype(np.float32),
            "arrived": np.float32(0.0),
            "goal": world.relative_to(self.ep.route[-1], xz, psi, 1.0).astype(np.float32),
            "step_scale": np.float32(step_m),
        })


def record(policy, cfg, eps: list[Episode], enc: Encoders, sim: SimConfig, seed: int, turns_only: bool = True,
           progress: bool = False) -> tuple[dict[str, np.ndarray], list[dict]]:
    """(the samples of every episode stacked by field, one summary row per episode)."""
    samples, rows = [], []
    for k, ep in enumerate(eps):
        text = enc.text([ep.instruction])[0]
        driver = PolicyDriver(policy, sim, text, None)
        rec = Recorder(ep, enc, cfg.synth, cfg.sampler, sim, text, seed, turns_only)
        result = run_episode(ep, "dagger", driver, enc, cfg.synth, sim, seed, on_step=rec)
        samples += rec.samples
        rows.append({"episode": ep.episode_id, "outcome": result.outcome, "samples": len(rec.samples),
                     "turns_reached": result.turns_reached, "turns_taken": result.turns_taken})
        if progress and (k + 1) % 20 == 0:
            print(f"  {k + 1}/{len(eps)} episodes, {len(samples)} samples", flush=True)
    if not samples:
        raise ValueError("no state was recorded: every episode left the route at once")
    return {f: np.stack([s[f] for s in samples]) for f in SAMPLE_FIELDS}, rows


def meta_of(cfg) -> dict:
    """What the samples depend on, checked by the training side (``recorded.RecordedSamples``)."""
    synth = dataclasses.asdict(cfg.synth)
    return {"format": FORMAT, "synth": {k: synth[k] for k in RECORDED_SYNTH_KEYS},
            "context": cfg.sampler.context, "pred": cfg.sampler.pred}


def save(path: Path, arrays: dict[str, np.ndarray], meta: dict) -> Path:
    with atomic.replacing(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, meta=np.array(json.dumps(meta, sort_keys=True)), **arrays)
    return path


def _parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog="urbannav dagger", description=__doc__.split("\n")[0])
    p.add_argument("run_dir", type=Path, help="a run trained on the embedded benchmark (urbannav_synth)")
    p.add_argument("--episodes", type=int, default=64, help="episodes per condition (normal, noisy, obstructed)")
    p.add_argument("--seed", type=int, default=SEED,
                   help=f"episode seed (default {SEED}; the closed loop's episodes are seed 0's)")
    p.add_argument("--out", type=Path, required=True, help="the .npz to write (train.dagger_samples)")
    p.add_argument("--all-states", action="store_true",
                   help="record every state on the route, not only those from 15 m before a turn to 5 m past it")
    return p


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax.sim.cli import ClosedLoopError, load_policy

    args = _parser().parse_args(argv)
    if args.episodes < 1:
        raise ClosedLoopError(f"--episodes {args.episodes}: expected an integer >= 1")
    if args.out.suffix != ".npz":
        raise ClosedLoopError(f"--out {args.out}: expected a path ending in .npz")
    policy, cfg = load_policy(args.run_dir)
    if policy.reads_pixels:
        raise ClosedLoopError(f"{args.run_dir}/config.yaml: model.fusion=film_image reads pixels; recorded samples "
                              "hold features only, expected a feature policy")
    # Pedestrians never end an episode here: the states after a contact are states too.
    sim = SimConfig(pedestrian_collisions="none")
    t0 = time.perf_counter()
    enc = Encoders.of(cfg.synth)
    eps = [e for cond in CONDITIONS for e in episodes_lib.episode_set(cfg.synth, "seen", cond, args.episodes,
                                                                      args.seed)]
    print(f"recording {len(eps)} episodes of {args.run_dir}", flush=True)
    arrays, rows = record(policy, cfg, eps, enc, sim, args.seed, turns_only=not args.all_states, progress=True)
    meta = {**meta_of(cfg), "run_dir": str(args.run_dir), "seed": args.seed, "turns_only": not args.all_states,
            "episodes": rows}
    save(args.out, arrays, meta)
    wall = time.perf_counter() - t0
    turns = sum(r["turns_reached"] for r in rows), sum(r["turns_taken"] for r in rows)
    print(f"wrote {args.out}: {len(arrays['obs'])} samples from {len(eps)} episodes; the policy took "
          f"{turns[1]} of the {turns[0]} turns it came to ({wall:.1f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
