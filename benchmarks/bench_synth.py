"""Time the embedded benchmark's default build and report its sizes and its design statistics.

    python benchmarks/bench_synth.py                 # default SynthConfig into a temp dir
    python benchmarks/bench_synth.py --root data/x   # keep the stores
    python benchmarks/bench_synth.py synth.walks_per_city=96   # dotted overrides (synth.* only)

Budget: the default config builds in <= 60 s on the project's 2-core CPU.
Statistics over the sampler's start windows (docs/REFERENCE.md, "Sampler") of the first ``--diagnose`` train walks:
the share whose 8 future waypoints turn by more than 45 degrees, how often such a turn bends
towards the goal landmark's side, and how often the goal is visible in the 8 observed frames.
"""

from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from urbannav_jax.config import SamplerConfig, load_config  # noqa: E402
from urbannav_jax.data.geometry import planar_relative  # noqa: E402
from urbannav_jax.synth import SPLITS, build_benchmark, describe_split, generate_split  # noqa: E402
from urbannav_jax.synth.render import landmark_visibility  # noqa: E402
from urbannav_jax.synth.walks import clip_frame_positions, dpvo_poses  # noqa: E402


def turn_statistics(trajectories, s_cfg: SamplerConfig) -> dict[str, float]:
    t, h = s_cfg.context, s_cfg.pred
    samples = turns = agree = visible = 0
    for tr in trajectories:
        poses = dpvo_poses(tr.walk, np.random.default_rng(0), vo_noise=0.0, vo_drift=0.0)[::5]
        xz, yaw = tr.walk.frames()
        for ev in tr.events:
            if ev.t_g <= t + s_cfg.search_lower:
                continue
            lm_xz = clip_frame_positions(tr.walk, tr.city.landmarks.xz[ev.landmark])
            lm_pose = np.concatenate([lm_xz, [[0.0, 0.0, 0.0, 1.0]]], axis=1)
            seen = landmark_visibility(tr.city, xz, yaw, np.array([ev.landmark]))[:, 0] > 0.5
            for start in range(max(ev.t_g - s_cfg.search_upper, t), ev.t_g - s_cfg.search_lower + 1):
                s = start - t
                cur = poses[s + t - 1]
                fut = planar_relative(poses[s + t: s + t + h], cur)
                angle = np.degrees(np.arctan2(*(fut[-1] - fut[-3])))
                samples += 1
                if abs(angle) > 45:
                    turns += 1
                    agree += np.sign(angle) == np.sign(planar_relative(lm_pose, cur)[0, 0])
                    visible += seen[s: s + t].any()
    return {"windows": samples, "turn_share": turns / samples, "turn_towards_goal": agree / max(turns, 1),
            "goal_visible_given_turn": visible / max(turns, 1)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", help="where to write the stores (default: a temp dir, removed)")
    ap.add_argument("--diagnose", type=int, default=64, help="train walks for the turn statistics (0 = skip)")
    ap.add_argument("overrides", nargs="*", help="synth.key=value")
    args = ap.parse_args(argv)
    cfg = load_config(None, args.overrides).synth
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(args.root) if args.root else Path(tmp) / "urbannav_synth"
        t0 = time.perf_counter()
        build_benchmark(root, cfg, overwrite=bool(args.root))
        seconds = time.perf_counter() - t0
        print(f"built {root} in {seconds:.1f} s")
        print(f"{'split':<12}{'traj':>6}{'frames':>8}{'poses':>8}{'goals':>7}{'targets':>8}{'instr':>7}{'MB':>7}")
        for split in SPLITS:
            c = describe_split(root / split)
            mb = sum(f.stat().st_size for f in (root / split).iterdir()) / 2**20
            print(f"{split:<12}{c['trajectories']:>6}{c['frames']:>8}{c['pose_rows']:>8}{c['goals']:>7}"
                  f"{c['targets']:>8}{c['instructions']:>7}{mb:>7.1f}")
    if args.diagnose:
        trs = list(itertools.islice(generate_split("train", cfg), args.diagnose))
        stats = turn_statistics(trs, SamplerConfig())
        print(f"sampler windows of {len(trs)} train walks: "
              + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in stats.items()))


if __name__ == "__main__":
    main()
