"""Open-loop check at the decisions: on the benchmark's own test walks, the windows whose past is
straight and whose future turns (an intersection decision), and whether a policy predicts the
side of the turn. The walkers' turns are set by the goal landmark: a text-blind policy can only
guess the side from the street's layout (where a corner leaves one way open), a policy that reads
the instruction can also find the named landmark in the views.

    urbannav decision-windows runs/urbannav_small runs/urbannav_small_text_blind
    urbannav decision-windows runs/urbannav_small --split train   # memorised?

For each run: windows (current frame i, 8 past, 8 future at 1 Hz, the goal the sampler would
pair: the next goal event at least 11 s ahead), turn-side accuracy (sign of the lateral offset
of the last waypoint), final-waypoint error in steps, the median share of the turn's sideways
reach that the last waypoint predicts, split by what the context showed of the goal: visible at
frame i, visible only in an earlier context frame, or in none of them.
``--split train`` scores the training walks: a policy that is as right there with shuffled
instructions as with the true ones has memorised its walks' turns instead of reading the text.

``text_reader`` is what reading the text alone gets from the views: the side of the context's
strongest match to the instruction's meaning, read off the noise-free scene vectors (the landmark
block: meaning x bearing x range) with the true text latent. The street's layout, which a
text-blind policy reads too, is not in it: a policy may do better by using both.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from urbannav_jax.errors import ArgumentParser
from urbannav_jax.projects.grounding.decisions import FUTURE_TURN_DEG, PAST_STRAIGHT_DEG
from urbannav_jax.runtime import bundle
from urbannav_jax.sim.cli import ClosedLoopError, load_policy
from urbannav_jax.sim.world import relative_to
from urbannav_jax.synth.build import Encoders, split_trajectory
from urbannav_jax.synth.render import BEARINGS, RANGES, landmark_visibility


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
        lm, ctx = tr.target_landmarks[nxt[0]], slice(i - context + 1, i + 1)
        vis = landmark_visibility(tr.city, xz[ctx], yaw[ctx], np.array([lm]))[:, 0] > 0.5  # (context,)
        instruction = tr.targets[nxt[0]].instruction
        rows.append((tr.visual[ctx], enc.text([instruction])[0], relative_to(xz[ctx], xz[i], yaw[i], scale),
                     relative_to(xz[i + 1: i + 1 + pred], xz[i], yaw[i], scale),
                     2 if vis[-1] else 1 if vis.any() else 0,
                     _reader_side(tr, enc, xz[ctx], yaw[ctx], tr.walk.clock + np.arange(len(xz))[ctx], instruction)))
    return rows


def _reader_side(tr, enc, xz: np.ndarray, yaw: np.ndarray, clock: np.ndarray, instruction: str) -> float:
    """Sign of the bearing (+1 right) where the noise-free landmark block of the context frames
    (poses ``xz``, ``yaw``, city clock ``clock``) matches the instruction's latent best, over all
    its frames and bearings."""
    k = enc.concepts.dim
    scene = enc.visual.scene(tr.city, xz, yaw, clock)
    block = scene[:, :k * len(BEARINGS) * len(RANGES)].reshape(-1, len(BEARINGS), len(RANGES), k)
    match = (block @ enc.text.latent(instruction)).sum(2)  # (context, bearings)
    return float(np.sign(BEARINGS[np.unravel_index(np.argmax(match), match.shape)[1]]))


def _by_sight(side_ok: np.ndarray, seen: np.ndarray) -> dict[str, float | None]:
    """Turn-side accuracy over all windows and by what the context showed of the goal."""
    out: dict[str, float | None] = {"turn_side_accuracy": float(side_ok.mean())}
    for code, name in ((2, "goal_visible"), (1, "goal_seen_earlier"), (0, "goal_unseen")):
        m = seen == code
        out[f"turn_side_accuracy_{name}"] = float(side_ok[m].mean()) if m.any() else None
    return out


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="urbannav decision-windows")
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
    obs, text, past, fut, seen, reader = (np.stack([r[k] for r in rows]) for k in range(6))
    truth = np.sign(fut[:, -1, 0])
    report = {"split": args.split, "windows": len(rows),
              "goal_visible_share": float((seen == 2).mean()), "goal_seen_earlier_share": float((seen == 1).mean()),
              "text_reader": _by_sight(reader == truth, seen)}
    rng = np.random.default_rng(0)
    shuffled = text[rng.permutation(len(text))]
    for d, (pol, _) in zip(args.run_dirs, policies):
        for label, t in (("", text), (" (shuffled instructions)", shuffled)):
            out = pol(**{bundle.OBS_FEATURES: obs.astype(np.float32), bundle.TEXT_FEATURE: t.astype(np.float32),
                         bundle.PAST_POSES: past.astype(np.float32)})
            wp = out[bundle.WAYPOINTS]
            side_ok = np.sign(wp[:, -1, 0]) == truth
            fde = np.linalg.norm(wp[:, -1] - fut[:, -1], axis=1)
            report[f"{pol.cfg.train.name or d.name}{label}"] = {
                **_by_sight(side_ok, seen), "final_error_steps": float(fde.mean()),
                # how much of the turn's sideways reach the last waypoint predicts (1: all of it; a
                # blend of the walkers' choices at the corner gives less, and drives straight on)
                "turn_reach_median": float(np.median(wp[:, -1, 0] / fut[:, -1, 0]))}
    text_out = json.dumps(report, indent=2)
    print(text_out)
    if args.out:
        from urbannav_jax import atomic

        atomic.write_text(args.out, text_out + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
