"""``urbannav replay`` / ``python -m urbannav_jax.replay``: flags -> a Navigator over a recording.

Every input is checked before the drive starts (bundle, navigator config, source, encoders,
output bag), so a bad flag costs nothing.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from urbannav_jax import atomic, config_args
from urbannav_jax import config as config_lib
from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.replay import features as features_lib
from urbannav_jax.replay import movie as movie_lib
from urbannav_jax.replay import sources

EXAMPLES = """examples:
  urbannav replay bundle/ --frames walk_frames/ --instruction "go to the red cafe" --out replay/
  urbannav replay bundle/ --frames walk.mp4 --stride 8 --vision-encoder ckpt/dinov2 --text-encoder ckpt/clip ...
  urbannav replay bundle/ --store data/urbannav_synth/test_unseen --trajectory <id> --goal 0 --out replay/
  urbannav replay bundle/ --bag run.bag --image-topic /camera/image_raw --instruction "..." --out replay/
"""


class ReplayError(UserError, ValueError):
    """A replay command line that does not fit together."""


def build_parser(prog: str = "urbannav replay") -> argparse.ArgumentParser:
    p = ArgumentParser(prog=prog, epilog=EXAMPLES, formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Replay a recording through the navigation loop offline: one PNG per "
                                   "step (frame, planned waypoints, arrival probability, command), a "
                                   "movie, commands.csv, summary.json; from a bag also the /cmd_vel bag.")
    p.add_argument("bundle", type=Path, help="policy bundle directory (from `urbannav export`)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--frames", type=Path, help="a folder of images (file-name order) or a video file")
    src.add_argument("--bag", type=Path, help="a ROS 1 .bag file or a ROS 2 bag directory (needs `rosbags`)")
    src.add_argument("--store", type=Path, help="a feature store split (e.g. data/urbannav_synth/test_unseen): "
                     "its stored features, true poses as odometry, 1 Hz (dt_s=1) and the walk's step length")
    p.add_argument("--trajectory", help="with --store: the trajectory id to replay")
    p.add_argument("--goal", type=int, default=0, help="with --store: which goal of the trajectory (time order)")
    p.add_argument("--start", type=int, default=0, help="with --store: first frame (default 0; ends at the goal)")
    p.add_argument("--instruction", help="the instruction (with --store: default the goal's stored one)")
    p.add_argument("--text-feature", type=Path, help="a .npy (D_t,) text feature instead of --instruction's encoding")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--backend", default="jax", choices=("jax", "onnx"))
    p.add_argument("--config", type=Path, help="navigator config YAML (NavigatorConfig keys)")
    config_args.add_overrides(p, "max_v=0.5", "navigator config")
    p.add_argument("--vision-encoder", type=Path, help="DINOv2 checkpoint dir, when the bundle has no image encoder")
    p.add_argument("--text-encoder", type=Path, help="CLIP text checkpoint dir, when the bundle has no text encoder")
    p.add_argument("--image-topic", help="with --bag: the image topic (default: the bag's only image topic)")
    p.add_argument("--cmd-topic", default="/cmd_vel", help="with --bag: the Twist topic of the output bag")
    p.add_argument("--stride", type=int, default=1, help="use every N-th frame / message (default 1)")
    p.add_argument("--max-steps", type=int, help="stop after this many steps")
    p.add_argument("--video", default="mp4", choices=movie_lib.FORMATS, help="movie of the drive (default mp4)")
    p.add_argument("--fps", type=float, help="movie frame rate (default 1 / dt_s)")
    p.add_argument("--no-pngs", action="store_true", help="write no per-step PNGs")
    p.add_argument("--stop-on-arrival", action="store_true", help="end the replay when the navigator stops")
    return p


def navigator_config(path: Path | None, overrides: list[str], forced: dict | None = None):
    from urbannav_jax.runtime.navigator import NavigatorConfig

    values: dict = {}
    if path is not None:
        values = dataclasses.asdict(NavigatorConfig.from_yaml(path))
    for item in overrides:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ReplayError(f"override {item!r}: expected KEY=VALUE")
        values[key.strip()] = config_lib.yaml_value(raw, f"override {item!r}")
    values.update(forced or {})
    return NavigatorConfig.from_dict(values, source=str(path) if path else "overrides")


def _check(args: argparse.Namespace) -> None:
    if args.store is None and (args.trajectory is not None or args.start or args.goal):
        raise ReplayError("--trajectory, --goal and --start go with --store")
    if args.store is not None and args.trajectory is None:
        raise ReplayError("--store needs --trajectory ID (the trajectory to replay)")
    if args.bag is None and args.image_topic is not None:
        raise ReplayError("--image-topic goes with --bag")
    if args.store is None and args.instruction is None and args.text_feature is None:
        raise ReplayError("give the goal: --instruction TEXT (or --text-feature FILE.npy)")
    if args.stride < 1 or (args.max_steps is not None and args.max_steps < 1):
        raise ReplayError("--stride and --max-steps must be >= 1")
    movie_lib.check_format(args.video)
    check_out_dir(args.out)


def check_out_dir(out: Path) -> None:
    """``--out`` is new, empty, or an earlier replay (its summary.json says so), which the new
    replay replaces whole once it has finished; any other directory is someone else's."""
    from urbannav_jax.replay.loop import SUMMARY_FILE, is_replay_summary

    atomic.check_replaceable_dir(out, lambda d: is_replay_summary(d / SUMMARY_FILE),
                                 what=f"a replay (no {SUMMARY_FILE})", option="--out", error=ReplayError)


def text_feature_file(path: Path, d_t: int):
    """``--text-feature``: a .npy of one finite (D_t,) feature (or (1, D_t)), float."""
    import zipfile

    import numpy as np

    try:
        feature = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise ReplayError(f"--text-feature {path}: not a readable .npy ({' '.join(str(e).split())[:120]})") from None
    if not isinstance(feature, np.ndarray) or not np.issubdtype(feature.dtype, np.floating) \
            or feature.reshape(-1).shape != (d_t,) or feature.ndim > 2:
        got = f"{feature.dtype} {feature.shape}" if isinstance(feature, np.ndarray) else type(feature).__name__
        raise ReplayError(f"--text-feature {path}: expected a float ({d_t},) text feature (the policy's D_t), "
                          f"got {got}")
    if not np.isfinite(feature).all():
        raise ReplayError(f"--text-feature {path}: expected finite values")
    return feature.reshape(-1).astype(np.float32)


def _instruction(args, policy, d_t: int, store, goal) -> tuple[object, str]:
    """(the goal's text feature, the instruction it says): from ``--text-feature``, from
    ``--instruction`` through the bundle's (or ``--text-encoder``'s) CLIP, else the stored goal's."""
    if args.text_feature is not None:
        return text_feature_file(args.text_feature, d_t), args.instruction or str(args.text_feature)
    if args.instruction is not None:
        encode = features_lib.text_feature(policy, args.text_encoder, d_t, store)
        if encode is None:
            raise ReplayError("--instruction needs a text encoder: this bundle has none; pass --text-encoder "
                              "CLIP_DIR (or --text-feature FILE.npy)")
        return encode(args.instruction), args.instruction
    return goal.text_feature, goal.instruction


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_intermixed_args(argv)
    _check(args)
    from urbannav_jax import runtime
    from urbannav_jax.replay import bags
    from urbannav_jax.replay.loop import run_replay
    from urbannav_jax.runtime import bundle
    from urbannav_jax.runtime.navigator import Navigator

    policy = runtime.load(args.bundle, backend=args.backend)
    spec = {s.name: s for s in policy.spec.inputs}
    d_v, d_t = int(spec[bundle.OBS_FEATURES].shape[2]), int(spec[bundle.TEXT_FEATURE].shape[1])
    image_size = int(spec[bundle.IMAGE].shape[1]) if bundle.IMAGE in spec else None  # film_image reads pixels too
    store, goal = None, None
    if args.store is not None:
        from urbannav_jax.data.store import FeatureStore

        store = FeatureStore.open(args.store)
        if store.d_v != d_v or store.d_t != d_t:
            raise ReplayError(f"{args.store}: features are {store.d_v}/{store.d_t}-d (visual/text), the policy "
                              f"takes {d_v}/{d_t}-d")
        goal = sources.stored_goal(store, args.trajectory, args.goal)
        # the recording fixes time, scale and poses: 1 Hz frames, the walk's step, its true poses
        cfg = navigator_config(args.config, config_args.overrides(args),
                               {"dt_s": 1.0, "step_length_m": goal.step_length_m, "poses": "odometry"})
        pred = int(policy.spec.outputs[0].shape[1])
        drive = sources.store_drive(store, goal, pred, args.start, None, image_size)
    else:
        cfg = navigator_config(args.config, config_args.overrides(args))
        if args.bag is not None:
            drive, _, ros2 = sources.bag_drive(args.bag, args.image_topic, args.stride)
            bag_name = "cmd_vel" if ros2 else "cmd_vel.bag"
        else:
            drive = sources.pictures_drive(args.frames, cfg.dt_s, args.stride)
        if cfg.poses == "odometry":
            raise ReplayError("navigator config poses=odometry: a replay of frames has no odometry; "
                              "use poses=dead_reckoning")

    goal_feature, instruction = _instruction(args, policy, d_t, store, goal)
    image = None
    if store is None:
        image = features_lib.image_feature(policy, args.vision_encoder, d_v)
        if image is None:
            raise ReplayError("replaying pictures needs an image encoder: this bundle has none; pass "
                              "--vision-encoder DINOV2_DIR (the encoder the policy's features came from)")

    image_input = None
    if image_size is not None and store is None:
        from urbannav_jax.data.frames import crop_and_resize

        image_input = lambda frame: crop_and_resize(frame, image_size)  # the training crop of camera frames
    nav = Navigator(policy, cfg, image_feature=image, image_input=image_input)
    nav.set_goal(goal_feature)
    print(f"replay: {drive.description}; {cfg}")
    # everything goes to a staging directory that replaces --out at the end: a frame that turns
    # out unreadable midway leaves an earlier replay there as it was, never a mix of two
    with atomic.replacing_dir(args.out) as staging:
        result = run_replay(nav, drive, instruction, staging, movie=args.video, fps=args.fps,
                            max_steps=args.max_steps, pngs=not args.no_pngs, stop_on_arrival=args.stop_on_arrival)
        if args.bag is not None:
            stamped = [(r.timestamp_ns, (r.linear_mps, r.angular_radps)) for r in result.records]
            from urbannav_jax.runtime.controller import Command

            bags.write_twists(staging / bag_name, [(t, Command(*c)) for t, c in stamped], ros2=ros2,
                              topic=args.cmd_topic)
            print(f"replay: {len(stamped)} Twist messages on {args.cmd_topic} -> {args.out / bag_name}")
    result = result._replace(out_dir=args.out, movie=None if result.movie is None else args.out / result.movie.name)
    stop = "never stopped" if result.stopped_at is None else f"stopped at step {result.stopped_at}"
    print(f"replay: {len(result.records)} steps, {stop}; wrote {args.out}"
          + (f" and {result.movie.name}" if result.movie else ""))
    return 0
