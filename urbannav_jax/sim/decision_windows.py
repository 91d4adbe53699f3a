"""Open-loop check at the decisions: on the benchmark's own test walks, the windows whose past is
straight and whose future turns (an intersection decision), and whether a policy predicts the
side of the turn. Where the walkers' turns are set by the goal landmark, only the instruction
tells the side: a text-blind policy is at chance there, a policy that reads it is not.

    python -m urbannav_jax.sim.decision_windows runs/urbannav_small runs/urbannav_small_text_blind
    python -m urbannav_jax.sim.decision_windows runs/urbannav_small --split train   # memorised?

For each run: windows (current frame i, 8 past, 8 future at 1 Hz, the goal the sampler would
pair: the next goal event at least 11 s ahead), turn-side accuracy (sign of the lateral offset
of the last waypoint), final-waypoint error in steps, the median share of the turn's sideways
reach that the last waypoint predicts, with the goal visible or not at frame i.
``--split train`` scores the training walks: a policy that is as right there with shuffled
instructions as with the true ones has memorised its walks' turns instead of reading the text.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from urbannav_jax.data.sampling import FUTURE_TURN_DEG, PAST_STRAIGHT_DEG
from urbannav_jax.runtime import bundle
from urbannav_jax.sim.cli import ClosedLoopError, load_policy
from urbannav_jax.sim.world import relative_to
from urbannav_jax.synth.build import Encoders, split_trajectory
from urbannav_jax.synth.render import landmark_visibility


def _windows(tr, enc, context: int, pred: int):
    xz, yaw = tr.walk.frames()
    scale = float(np.linalg.norm(np.diff(xz, axis=0), axis=1).mean())
    goals = sorted({(t.t_g, i) for i, t in enumerate(tr.targets)})
    rows = []
    for i in range(context - 1, len(xz) - pred):
        past_turn = abs(np.rad2deg(yaw[i] - yaw[i - context + 1]))
        fut_turn = np.rad2deg(yaw[i + pred] - yaw[i])
        nxt = [k for t_g, k in goals if t_g >= i + 11]
        if past_turn > PAST_STRAIGHT_DEG or abs(fut_turn) < FUTURE_TURN_DEG or not nxt:
            continue
        lm = tr.target_landmarks[nxt[0]]
        vis = float(landmark_visibility(tr.city, xz[i:i + 1], yaw[i:i + 1], np.array([lm]))[0, 0]) > 0.5
        rows.append((tr.visual[i - context + 1: i + 1], enc.text([tr.targets[nxt[0]].instruction])[0],
                     relative_to(xz[i - context + 1: i + 1], xz[i], yaw[i], scale),
                     relative_to(xz[i + 1: i + 1 + pred], xz[i], yaw[i], scale), vis))
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m urbannav_jax.sim.decision_windows")
    p.add_argument("run_dirs", type=Path, nargs="+")
    p.add_argument("--walks", type=int, default=8, help="walks per city")
    p.add_argument("--split", choices=("test_unseen", "test_seen", "train"), default="test_unseen",
                   help="whose walks: the unseen cities' (default) or the training cities' own or new ones")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    policies = [load_policy(d) for d in args.run_dirs]
    cfg = policies[0][1]
    enc = Encoders.of(cfg.synth)
    rows = []
    cities, walks = {"test_unseen": (cfg.synth.test_unseen_cities, cfg.synth.test_unseen_walks_per_city),
                     "test_seen": (cfg.synth.train_cities, cfg.synth.test_seen_walks_per_city),
                     "train": (cfg.synth.train_cities, cfg.synth.walks_per_city)}[args.split]
    for c in range(cities):
        for w in range(min(args.walks, walks)):
            rows += _windows(split_trajectory(args.split, cfg.synth, c, w, enc), enc,
                             cfg.sampler.context, cfg.sampler.pred)
    if not rows:
        raise ClosedLoopError(f"{args.run_dirs[0]}: no decision windows in the first {args.walks} {args.split} "
                              "walks of each city (a straight context, then a turn of 45 degrees or more); "
                              "give more --walks")
    obs, text, past, fut, vis = (np.stack([r[k] for r in rows]) for k in range(5))
    report = {"split": args.split, "windows": len(rows), "goal_visible_share": float(vis.mean())}
    rng = np.random.default_rng(0)
    shuffled = text[rng.permutation(len(text))]
    for d, (pol, _) in zip(args.run_dirs, policies):
        for label, t in (("", text), (" (shuffled instructions)", shuffled)):
            out = pol(**{bundle.OBS_FEATURES: obs.astype(np.float32), bundle.TEXT_FEATURE: t.astype(np.float32),
                         bundle.PAST_POSES: past.astype(np.float32)})
            wp = out[bundle.WAYPOINTS]
            side_ok = np.sign(wp[:, -1, 0]) == np.sign(fut[:, -1, 0])
            fde = np.linalg.norm(wp[:, -1] - fut[:, -1], axis=1)
            report[f"{pol.cfg.train.name or d.name}{label}"] = {
                "turn_side_accuracy": float(side_ok.mean()), "final_error_steps": float(fde.mean()),
                # how much of the turn's sideways reach the last waypoint predicts (1: all of it; a
                # blend of the walkers' choices at the corner gives less, and drives straight on)
                "turn_reach_median": float(np.median(wp[:, -1, 0] / fut[:, -1, 0])),
                "turn_side_accuracy_goal_visible": float(side_ok[vis].mean()) if vis.any() else None,
                "turn_side_accuracy_goal_hidden": float(side_ok[~vis].mean()) if (~vis).any() else None}
    text_out = json.dumps(report, indent=2)
    print(text_out)
    if args.out:
        from urbannav_jax import atomic

        atomic.write_text(args.out, text_out + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
