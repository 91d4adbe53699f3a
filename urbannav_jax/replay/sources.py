"""What a replay drives through: a folder of frames, a video, a ROS bag, or a stored trajectory.

Each source is a ``Drive``: how many steps, and an iterator of ``ReplayFrame``. A stored
trajectory of a feature store (the embedded benchmark, ``data/urbannav_synth``) brings its
own features, true poses (used as the robot's odometry) and the true future path; its pixels
are drawn from the benchmark's scene where it is the benchmark, or read from the store's frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np

from urbannav_jax.data import geometry
from urbannav_jax.errors import UserError
from urbannav_jax.runtime.controller import Pose2D

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")
MIN_STEP_SCALE = 0.01  # the sampler's clamp of a trajectory's step scale (docs/REFERENCE.md, "Sampler")


class SourceError(UserError, ValueError):
    """A replay input (folder, video, store, trajectory) that cannot be read."""


class ReplayFrame(NamedTuple):
    index: int
    time_s: float
    rgb: np.ndarray | None  # (H, W, 3) uint8 RGB, or None (features only)
    feature: np.ndarray | None  # (D_v,) precomputed visual feature, or None (encode the pixels)
    timestamp_ns: int | None = None  # the bag message's timestamp
    odometry: Pose2D | None = None  # the robot's pose, where the source knows it
    truth: np.ndarray | None = None  # (P, 2) true future positions in the current frame, step units
    pixels: np.ndarray | None = None  # (S, S, 3) uint8 the policy's own pixels (film_image), where the source has them


class Drive(NamedTuple):
    count: int
    frames: Callable[[], Iterator[ReplayFrame]]
    description: str


# ----------------------------------------------------------------------------- pictures


def _read_rgb(path: Path) -> np.ndarray:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise SourceError(f"{path}: OpenCV cannot read this image")
    return np.ascontiguousarray(bgr[..., ::-1])


def folder_drive(path: Path, dt_s: float, stride: int) -> Drive:
    """Images in a folder, in file-name order, one step each (every ``stride``-th), ``dt_s`` apart."""
    files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[::stride]
    if not files:
        raise SourceError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")

    def frames() -> Iterator[ReplayFrame]:
        for i, f in enumerate(files):
            yield ReplayFrame(i, i * dt_s, _read_rgb(f), None)

    return Drive(len(files), frames, f"{len(files)} images from {path}")


def video_drive(path: Path, stride: int) -> Drive:
    """Every ``stride``-th frame of a video (OpenCV), timed by the video's frame rate."""
    import cv2

    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise SourceError(f"{path}: OpenCV cannot open this video")
    fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
    total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    cap.release()
    if total <= 0:
        raise SourceError(f"{path}: the video holds no frames")
    fps = fps if fps > 0 else 30.0

    def frames() -> Iterator[ReplayFrame]:
        cap = cv2.VideoCapture(str(path))
        try:
            k = i = 0
            while True:
                ok, bgr = cap.read()
                if not ok:
                    break
                if k % stride == 0:
                    yield ReplayFrame(i, k / fps, np.ascontiguousarray(bgr[..., ::-1]), None)
                    i += 1
                k += 1
        finally:
            cap.release()

    return Drive(math.ceil(total / stride), frames, f"{path} ({total} frames at {fps:g} FPS, every {stride})")


def pictures_drive(path: Path, dt_s: float, stride: int) -> Drive:
    if stride < 1:
        raise SourceError(f"--stride {stride}: expected an integer >= 1")
    if path.is_dir():
        return folder_drive(path, dt_s, stride)
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        return video_drive(path, stride)
    if not path.exists():
        raise SourceError(f"{path}: no such folder or video")
    raise SourceError(f"{path}: expected a folder of images or a video ({', '.join(VIDEO_SUFFIXES)})")


def bag_drive(path: Path, topic: str | None, stride: int) -> tuple[Drive, str, bool]:
    """The image topic of a ROS 1 / ROS 2 bag; also the topic read and whether it is ROS 2."""
    from urbannav_jax.replay import bags

    ros2 = bags.is_ros2_bag(path)
    topic, count = bags.image_topic(path, topic)

    def frames() -> Iterator[ReplayFrame]:
        t0 = None
        for k, msg in enumerate(bags.read_images(path, topic)):
            if k % stride:
                continue
            t0 = msg.timestamp_ns if t0 is None else t0
            yield ReplayFrame(k // stride, (msg.timestamp_ns - t0) / 1e9, msg.rgb, None, msg.timestamp_ns)

    return Drive(math.ceil(count / stride), frames, f"{count} images on {topic} in {path}"), topic, ros2


# ----------------------------------------------------------------------------- a stored trajectory


def camera_to_planar(pose_7: np.ndarray) -> Pose2D:
    """A camera pose row (x y z qx qy qz qw; OpenCV axes, y down) -> the planar REP 103 pose.

    Forward on the ground is the camera's z axis projected on x-z, left is -x: a level camera's
    ``relative_xz`` of these poses equals ``geometry.planar_relative`` of the rows.
    """
    p = np.asarray(pose_7, np.float64)
    forward = geometry.quat_to_matrix(p[3:7])[:, 2]
    return Pose2D(float(p[2]), float(-p[0]), math.atan2(-forward[0], forward[2]))


class StoredGoal(NamedTuple):
    traj_index: int
    traj_id: str
    t_goal: int
    instruction: str
    text_feature: np.ndarray  # (D_t,) float32
    step_length_m: float


def stored_goal(store, traj_id: str, goal: int) -> StoredGoal:
    """Goal number ``goal`` (in time order) of trajectory ``traj_id``: its first instruction."""
    try:
        i = store.traj_index(traj_id)
    except (KeyError, ValueError, UserError):
        ids = [store.traj_id(k) for k in range(min(5, store.num_trajectories))]
        raise SourceError(f"{store.path}: no trajectory {traj_id!r} (e.g. {', '.join(ids)})") from None
    rows = np.flatnonzero(np.asarray(store.goal_traj) == i)
    rows = rows[np.argsort(np.asarray(store.goal_t)[rows], kind="stable")]
    if not 0 <= goal < len(rows):
        raise SourceError(f"{store.path}: trajectory {traj_id!r} has {len(rows)} goals; --goal {goal} is not one "
                          f"(0 to {len(rows) - 1})")
    g = int(rows[goal])
    target = int(store.goal_target_offset[g])
    instr = int(store.target_instr[target])
    scale = max(float(store.traj_step_scale[i]), MIN_STEP_SCALE)
    return StoredGoal(i, traj_id, int(store.goal_t[g]), store.instruction(instr),
                      np.asarray(store.text_features(instr), np.float32), scale)


def _pixels(store) -> Callable[[int, int], np.ndarray] | None:
    """Where the stored trajectory's pictures come from, or None (the replay draws features only)."""
    from urbannav_jax.data import frames as frames_lib

    if store.has_frames:
        return frames_lib.StoreFrames(store)
    try:
        return frames_lib.generated_frames(store, 224)  # the embedded benchmark's full drawing size
    except frames_lib.FramesError:
        return None


def store_drive(store, goal: StoredGoal, pred: int, first: int, last: int | None,
                image_size: int | None = None) -> Drive:
    """Frames ``first .. last`` (default: up to the goal frame) with their stored features, and
    with ``image_size`` the (S, S, 3) pixels a film_image policy trained on this store reads."""
    poses = store.poses_1hz(goal.traj_index)
    n = len(poses)
    last = min(goal.t_goal if last is None else last, n - 1)
    if not 0 <= first <= last:
        raise SourceError(f"{store.path}: trajectory {goal.traj_id!r}: start frame {first} is not within "
                          f"0..{last} (its {n} frames, up to the goal at {goal.t_goal})")
    draw = _pixels(store)
    policy_pixels = None
    if image_size is not None:
        from urbannav_jax.config import DataConfig
        from urbannav_jax.data import frames as frames_lib

        policy_pixels = frames_lib.frame_source(DataConfig(frame_size=image_size), store)  # as training read them

    def frames() -> Iterator[ReplayFrame]:
        for k, t in enumerate(range(first, last + 1)):
            future = poses[t + 1: t + 1 + pred]
            truth = np.full((pred, 2), np.nan)
            if len(future):
                truth[: len(future)] = geometry.planar_relative(future, poses[t]) / goal.step_length_m
            feature = np.asarray(store.frame_features(goal.traj_index, [t])[0], np.float32)
            rgb = draw(goal.traj_index, t) if draw is not None else None
            px = policy_pixels(goal.traj_index, t) if policy_pixels is not None else None
            yield ReplayFrame(k, float(t), rgb, feature, None, camera_to_planar(poses[t]), truth, px)

    where = "drawn from the benchmark's scene" if draw is not None else "no pictures"
    return Drive(last - first + 1, frames, f"{store.path} trajectory {goal.traj_id} frames {first}..{last} "
                                           f"(goal at {goal.t_goal}; {where})")
