"""Visual-odometry poses -> ``traj_data.txt`` per clip folder (docs/REFERENCE.md, "Dataset layout").

Input: the pose files ``curate/pose_files.py`` reads (TUM, COLMAP ``images.txt``, CSV),
validated before anything is written.

Output (the release's format): per clip folder ``<video_id>_<clip:04d>``, rows ``t x y z qx qy
qz qw`` at ``curate.traj_rate_hz`` (5 Hz) on the clip's frame clock: row ``k`` is at ``t = k /
rate`` seconds after the clip's start, which official/video.py puts at ``clip * clip_seconds``
seconds of the video, the time of frame ``0000.jpg``. A clip of ``F`` frames (1 FPS) gets
``F * rate`` rows, so ``rows[::5]`` pairs with the frames one to one. Positions are interpolated
linearly and rotations by slerp between the two input poses around each row time; a row before
the first or after the last input pose (no extrapolation), between input poses more than
``curate.gap_max_s`` apart, or next to a lost pose is NaN, as in the release. Each clip is then
expressed relative to its first pose, ``inverse(T_first) @ T``, so its first row is the origin
(when the first rows are NaN, the first valid row is the reference). Writes are atomic.
"""

from __future__ import annotations

import argparse
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from urbannav_jax import atomic, config_args
from urbannav_jax.config import ConfigError, CurateConfig, load_config
from urbannav_jax.curate.pose_files import (  # noqa: F401  (the readers, importable from here as before)
    _READERS,
    FrameClock,
    PoseFileError,
    PoseFormat,
    PoseTrack,
    RawPoses,
    detect_format,
    load_poses,
    read_colmap_images,
    read_pose_csv,
    read_tum,
)
from urbannav_jax.data.geometry import quat_to_matrix
from urbannav_jax.errors import ArgumentParser
from urbannav_jax.official.layout import TRAJ_DATA, is_valid_traj_id, scan_frames

_TIME_TOLERANCE_S = 1e-9  # a row time this close to an input stamp takes that pose exactly
SECONDS = FrameClock()  # stamps in seconds of the video


@dataclass(frozen=True)
class ClipSpan:
    """Where a clip lies on the pose file's clock and how many pose rows it gets."""

    clip_id: str
    directory: Path
    start_s: float
    n_rows: int


@dataclass(frozen=True)
class ImportedClip:
    clip_id: str
    path: Path  # the traj_data.txt
    rows: int
    nan_rows: int
    skipped: bool = False  # it existed and skip_existing kept it


# ----------------------------------------------------------------------------- resampling


def quat_multiply(a_Nx4: np.ndarray, b_Nx4: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of scalar-last quaternions (rotation b first, then a)."""
    ax, ay, az, aw = np.moveaxis(a_Nx4, -1, 0)
    bx, by, bz, bw = np.moveaxis(b_Nx4, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz], axis=-1)


def slerp(q0_Nx4: np.ndarray, q1_Nx4: np.ndarray, alpha_N: np.ndarray) -> np.ndarray:
    """Spherical interpolation of unit quaternions along the shorter arc."""
    dot = np.sum(q0_Nx4 * q1_Nx4, axis=-1)
    q1 = np.where(dot[:, None] < 0, -q1_Nx4, q1_Nx4)
    theta = np.arccos(np.clip(np.abs(dot), 0.0, 1.0))
    sin = np.sin(theta)
    near = sin < 1e-9  # (almost) the same rotation: the linear blend is exact to rounding
    safe = np.where(near, 1.0, sin)
    w0 = np.where(near, 1.0 - alpha_N, np.sin((1.0 - alpha_N) * theta) / safe)
    w1 = np.where(near, alpha_N, np.sin(alpha_N * theta) / safe)
    q = w0[:, None] * q0_Nx4 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample(track: PoseTrack, times_s: np.ndarray, gap_max_s: float) -> np.ndarray:
    """(M, 7) poses at ``times_s``: linear positions and slerp rotations, NaN where no pose may be had.

    NaN where a time lies outside the input's span, between two input poses more than
    ``gap_max_s`` apart, or next to a lost input pose.
    """
    ts, poses = track.t, track.poses
    times_s = np.asarray(times_s, dtype=np.float64)
    out = np.full((times_s.shape[0], 7), np.nan)
    if ts.size == 0:
        return out
    valid = np.isfinite(poses).all(axis=1)
    i = np.clip(np.searchsorted(ts, times_s + _TIME_TOLERANCE_S, side="right") - 1, 0, ts.size - 1)
    exact = np.abs(times_s - ts[i]) <= _TIME_TOLERANCE_S
    hit = exact & valid[i]
    out[hit] = poses[i[hit]]
    j = np.minimum(i + 1, ts.size - 1)
    between = (~exact & (times_s > ts[i]) & (j > i) & (times_s < ts[j]) & valid[i] & valid[j]
               & (ts[j] - ts[i] <= gap_max_s + _TIME_TOLERANCE_S))
    a, b = i[between], j[between]
    alpha = (times_s[between] - ts[a]) / (ts[b] - ts[a])
    out[between, :3] = poses[a, :3] + alpha[:, None] * (poses[b, :3] - poses[a, :3])
    out[between, 3:] = slerp(poses[a, 3:], poses[b, 3:], alpha)
    return out


def relative_to_first(poses_Mx7: np.ndarray) -> np.ndarray:
    """``inverse(T_first) @ T`` for every row; the first valid row becomes the origin. NaN rows stay NaN."""
    out = np.full_like(poses_Mx7, np.nan)
    valid = np.flatnonzero(np.isfinite(poses_Mx7).all(axis=1))
    if valid.size == 0:
        return out
    first = poses_Mx7[valid[0]]
    rows = poses_Mx7[valid]
    conj = np.array([-first[3], -first[4], -first[5], first[6]])
    out[valid, :3] = (rows[:, :3] - first[:3]) @ quat_to_matrix(first[3:])  # rows of R0^T (p - p0)
    q = quat_multiply(np.broadcast_to(conj, rows[:, 3:].shape), rows[:, 3:])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    out[valid, 3:] = np.where(q[:, 3:] < 0, -q, q)  # qw >= 0: the first row reads 0 0 0 1
    return out


def clip_rows(track: PoseTrack, start_s: float, n_rows: int, rate_hz: float, gap_max_s: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """(t (M,), poses (M, 7)) of one clip: row k at ``start_s + k / rate_hz``, relative to its first pose."""
    t = np.arange(n_rows, dtype=np.float64) / rate_hz
    return t, relative_to_first(resample(track, start_s + t, gap_max_s))


def format_traj_data(t_M: np.ndarray, poses_Mx7: np.ndarray) -> str:
    """``t x y z qx qy qz qw`` lines; 9 significant digits (float32 poses need 7), ``nan`` for lost."""
    return "".join(" ".join(f"{v:.9g}" for v in (tk, *row)) + "\n" for tk, row in zip(t_M.tolist(), poses_Mx7.tolist()))


# ----------------------------------------------------------------------------- clips


def _clip_id(video_id: str, clip: int) -> str:
    from urbannav_jax.official.video import clip_id

    return clip_id(video_id, clip)


def _rows_for(directory: Path, traj_id: str, cfg: CurateConfig) -> int:
    """``frames * rate`` for a folder of 1 FPS frames (so rows[::5] pair with frames), else a full clip."""
    frames, _ = scan_frames(directory, traj_id)
    n_frames = int(frames[-1].stem) + 1 if frames else 0
    seconds = n_frames if n_frames else cfg.traj_clip_seconds
    return int(round(seconds * cfg.traj_rate_hz))


def video_clips(clips_root: str | Path, video_id: str, cfg: CurateConfig | None = None) -> list[ClipSpan]:
    """The clip folders ``<video_id>_<clip:04d>`` under ``clips_root``, with their start times.

    official/video.py starts clip ``c`` at ``c * clip_seconds`` of the video.
    """
    cfg = CurateConfig() if cfg is None else cfg
    root = Path(clips_root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: clips folder is not a directory")
    pattern = re.compile(re.escape(video_id) + r"_(\d{4,})")
    spans = []
    for entry in sorted(root.iterdir()):
        match = pattern.fullmatch(entry.name)
        if match is None or not entry.is_dir() or entry.name != _clip_id(video_id, int(match.group(1))):
            continue
        clip = int(match.group(1))
        spans.append(ClipSpan(entry.name, entry, clip * cfg.traj_clip_seconds, _rows_for(entry, entry.name, cfg)))
    return spans


def _check_track(track: PoseTrack, spans: list[ClipSpan], cfg: CurateConfig) -> None:
    """Mistakes that would silently give all-NaN or misplaced poses, caught before writing."""
    dt = np.diff(track.t)
    if dt.size and float(np.median(dt)) > cfg.gap_max_s:
        raise PoseFileError(f"{track.path}: poses are a median {float(np.median(dt)):.3g} s apart, above "
                            f"curate.gap_max_s={cfg.gap_max_s}: every row would be NaN (raise the key, or "
                            "check --time-unit / --fps)")
    end = max(s.start_s + s.n_rows / cfg.traj_rate_hz for s in spans)
    if track.t[-1] > end + cfg.traj_clip_seconds:
        raise PoseFileError(f"{track.path}: poses run to t={track.t[-1]:.6g} s but the clips end at {end:.6g} s: "
                            "are the stamps frame numbers (--time-unit frames --fps N)?")


class ImportPlan(NamedTuple):
    """What ``import_poses`` will write, every file already parsed and checked: (clip, text or
    None for a kept clip) pairs. ``write`` writes them."""

    clips: list[tuple[ImportedClip, str | None]]

    def write(self) -> list[ImportedClip]:
        for clip, text in self.clips:
            if text is not None:
                atomic.write_text(clip.path, text)
        return [clip for clip, _ in self.clips]


def import_poses(pose_file: str | Path, clips_root: str | Path, **kw) -> list[ImportedClip]:
    """``plan_import`` then write: ``traj_data.txt`` into every clip folder a pose file covers."""
    return plan_import(pose_file, clips_root, **kw).write()


def plan_import(pose_file: str | Path, clips_root: str | Path, *, video_id: str | None = None,
                clip: str | None = None, fmt: PoseFormat = "auto", clock: FrameClock = SECONDS,
                cfg: CurateConfig | None = None, skip_existing: bool = False) -> ImportPlan:
    """The ``traj_data.txt`` of every clip folder a pose file covers, one entry a clip, computed
    and checked but not written (``ImportPlan.write``).

    ``video_id`` (default: the pose file's stem, as DPVO names its output ``<name>.txt``): the
    poses cover the whole video and are split into the folders ``<video_id>_<clip:04d>`` that
    official/video.py wrote under ``clips_root``. ``clip``: the poses cover that one clip folder
    and their clock starts at the clip's start. ``skip_existing`` keeps a clip whose
    ``traj_data.txt`` exists (resuming).
    """
    pose_file, clips_root = Path(pose_file), Path(clips_root)
    cfg = CurateConfig() if cfg is None else cfg
    if video_id is not None and clip is not None:
        raise PoseFileError(f"{pose_file}: give a video id or a clip id, not both")
    if clip is not None:
        if not is_valid_traj_id(clip) or not (clips_root / clip).is_dir():
            raise FileNotFoundError(f"{clips_root / clip}: no such clip folder")
        spans = [ClipSpan(clip, clips_root / clip, 0.0, _rows_for(clips_root / clip, clip, cfg))]
    else:
        video_id = pose_file.stem if video_id is None else video_id
        spans = video_clips(clips_root, video_id, cfg)
        if not spans:
            raise FileNotFoundError(f"{clips_root}: no clip folders {video_id}_NNNN (cut the video with "
                                    "official/video.py first, or pass the video id)")
    track = load_poses(pose_file, fmt, clock)
    _check_track(track, spans, cfg)
    planned = []
    for span in spans:
        target = span.directory / TRAJ_DATA
        if skip_existing and target.is_file():
            planned.append((ImportedClip(span.clip_id, target, 0, 0, skipped=True), None))
            continue
        t, poses = clip_rows(track, span.start_s, span.n_rows, cfg.traj_rate_hz, cfg.gap_max_s)
        planned.append((ImportedClip(span.clip_id, target, len(t), int(np.isnan(poses).any(axis=1).sum())),
                        format_traj_data(t, poses)))
    return ImportPlan(planned)


# ----------------------------------------------------------------------------- CLI


def load_curate_config(path: str | None, overrides: Sequence[str]) -> CurateConfig:
    """The ``curate`` section of a YAML config plus ``curate.key=value`` overrides."""
    for text in overrides:
        if not text.startswith("curate."):
            raise ConfigError(f"override {text!r}: only curate.* keys apply here")
    return load_config(path, overrides).curate


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(
        prog="urbannav import-poses",
        description="Visual-odometry poses (TUM, COLMAP images.txt, CSV) -> traj_data.txt at 5 Hz in each clip "
                    "folder, relative to the clip's first pose.")
    p.add_argument("poses", nargs="+", metavar="FILE|key=value",
                   help="pose files, each covering the video named by its stem; curate.key=value tokens among "
                        "them are config overrides")
    p.add_argument("--clips", type=Path, required=True, help="the folder of clip folders official/video.py wrote")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--video", help="video id of the (single) pose file (default: its stem)")
    who.add_argument("--clip", help="the (single) pose file covers this one clip folder; its t=0 is the clip start")
    p.add_argument("--format", choices=("auto", *_READERS), default="auto",
                   help="auto: .csv -> csv, images.txt -> colmap, else tum")
    p.add_argument("--time-unit", choices=("seconds", "frames"), default="seconds",
                   help="unit of TUM / CSV time stamps (DPVO's TUM file: frames)")
    p.add_argument("--fps", type=float, default=0.0, help="frame rate that frame numbers count")
    p.add_argument("--frame-step", type=int, default=1, help="decoded frames per frame number (DPVO --stride)")
    p.add_argument("--frame-offset", type=int, default=0,
                   help="decoded frame of frame number 0 (DPVO on a video: skip + stride - 1)")
    p.add_argument("--skip-existing", action="store_true", help="keep clips that already have traj_data.txt")
    p.add_argument("--config", default=None, help="YAML config whose curate section applies")
    p.add_argument("--set", dest="set_overrides", action="append", default=[], help=argparse.SUPPRESS)
    args = p.parse_intermixed_args(argv)
    poses, overrides = config_args.split_overrides(args.poses)
    args.poses = [Path(x) for x in poses]
    if not args.poses:
        raise PoseFileError("expected at least one pose file")
    if len(args.poses) > 1 and (args.video or args.clip):
        raise PoseFileError("--video / --clip name one pose file's video or clip: pass one file with them")
    if args.frame_step < 1 or args.frame_offset < 0:
        raise PoseFileError(f"--frame-step {args.frame_step} / --frame-offset {args.frame_offset}: "
                            "expected >= 1 / >= 0")
    cfg = load_curate_config(args.config, [*overrides, *args.set_overrides])
    clock = FrameClock(args.time_unit, args.fps, args.frame_step, args.frame_offset)
    # Every file parsed, placed on its clock and checked against its clips first: a bad one fails
    # before any clip is written.
    plans = [plan_import(path, args.clips, video_id=args.video, clip=args.clip, fmt=args.format, clock=clock,
                         cfg=cfg, skip_existing=args.skip_existing) for path in args.poses]
    for path, plan in zip(args.poses, plans):
        done = plan.write()
        written = [c for c in done if not c.skipped]
        nan = sum(c.nan_rows for c in written)
        print(f"{path}: {len(written)} clips written, {len(done) - len(written)} kept, "
              f"{nan} NaN rows of {sum(c.rows for c in written)}", file=sys.stdout)
    return 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main)
