"""Walking videos -> official-layout clip folders of 1 FPS frames (OpenCV).

``split_video("abc.mp4", out)`` writes ``out/abc_0000/0000.jpg ..``, ``out/abc_0001/..``: clip
``c`` covers video time ``[c * clip_seconds, (c + 1) * clip_seconds)`` and its frame ``k`` is the
decoded frame nearest to time ``c * clip_seconds + k / fps_out`` (ties go to the earlier frame).

What the authors did, and where this differs:

- ``scripts/split_video_parallel.py`` cuts 120 s segments with ``ffmpeg -c copy``. A stream copy
  can only cut at keyframes, so their clips start near, not at, multiples of 120 s. It keeps every
  segment, the last one however short (``ceil(duration / 120)`` segments).
- ``scripts/extract_video_frames.py`` then saves every ``stride``-th decoded frame of a segment,
  counting frames, not time. At 30 FPS with stride 30 that is one frame a second, the same frames
  as here (frame ``30 k``); at 25 or 24 FPS a fixed stride drifts off the 5 Hz pose clock, while
  nearest-to-each-second stays on it.
- Here clips are cut frame-exactly in one decoding pass, and a last clip shorter than
  ``min_clip_seconds`` (default 18 s) is dropped: the sampler needs ``context + search_lower =
  8 + 10`` 1 Hz poses before a trajectory is usable, so a shorter tail can never give a sample.
  ``min_clip_seconds=0`` keeps every tail with at least one frame, as the authors did.

Frame times come from ``CAP_PROP_FPS`` (``timestamps="fps"``: frame ``i`` is at ``i / fps``, exact
for the constant-frame-rate videos of the release) or from the container's presentation times
(``timestamps="stream"``, ``CAP_PROP_POS_MSEC``, for variable-frame-rate files).

Writes are atomic per video: every clip is built in a hidden staging folder under ``out_root`` and
renamed into place only after the whole video decoded; a corrupt or truncated video leaves nothing.

CLI::

    urbannav split-video VIDEO... --out DIR [--clip-seconds 120] [--fps-out 1]
        [--min-clip-seconds 18] [--jpeg-quality 95] [--size 360x640] [--skip-existing]
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.official.layout import frame_name, is_valid_traj_id

# Container frame counts can be estimates (from duration x fps); a shortfall beyond this many
# frames means the stream ended early (truncated download), not a rounding in the header.
_TRUNCATION_TOLERANCE_FRAMES = 2
_TRUNCATION_TOLERANCE_SHARE = 0.005


class VideoError(UserError, RuntimeError):
    """A video that cannot be split; the message names the file."""


@dataclass(frozen=True)
class VideoInfo:
    path: Path
    fps: float
    reported_frames: int  # CAP_PROP_FRAME_COUNT; 0 when the container does not say
    width: int
    height: int


def _open(path: Path) -> tuple[cv2.VideoCapture, VideoInfo]:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such video file")
    if path.stat().st_size == 0:
        raise VideoError(f"{path}: empty file (0 bytes)")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoError(f"{path}: OpenCV could not open the video (not a video, corrupt, or a "
                         f"codec this OpenCV build cannot decode)")
    fps = capture.get(cv2.CAP_PROP_FPS)
    if not (math.isfinite(fps) and fps > 0):
        capture.release()
        raise VideoError(f"{path}: frame rate (CAP_PROP_FPS) is {fps}, expected a positive number")
    count = capture.get(cv2.CAP_PROP_FRAME_COUNT)
    info = VideoInfo(path, float(fps), int(count) if math.isfinite(count) and count > 0 else 0,
                     int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
                     int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)))
    return capture, info


def probe_video(video_path: str | os.PathLike[str]) -> VideoInfo:
    """Open a video and read its header; raises :class:`VideoError` naming the file."""
    capture, info = _open(Path(video_path))
    capture.release()
    return info


def split_video(video_path: str | os.PathLike[str], out_root: str | os.PathLike[str], *,
                clip_seconds: float = 120, fps_out: float = 1, min_clip_seconds: float = 18.0,
                jpeg_quality: int = 95, size: tuple[int, int] | None = None,
                timestamps: Literal["fps", "stream"] = "fps", video_id: str | None = None,
                overwrite: bool = False, allow_truncated: bool = False) -> list[str]:
    """Split one video into clip folders of frames; returns the clip ids written, in order.

    ``size`` (h, w) resizes frames (INTER_AREA; the release's frames are 360x640), None keeps
    the source size. ``video_id`` defaults to the file stem. A clip folder that already exists is
    an error unless ``overwrite``. A video whose decoded frames fall short of its header's count
    is an error unless ``allow_truncated`` (then the frames decoded are used). A video shorter
    than ``min_clip_seconds`` gives no clip: the result is ``[]`` and nothing is written.
    """
    video_path, out_root = Path(video_path), Path(out_root)
    video_id = video_path.stem if video_id is None else video_id
    if not is_valid_traj_id(video_id):
        raise ValueError(f"{video_path}: video id {video_id!r} is not a safe folder name "
                         "(letters, digits, '_', '-', '.'); pass video_id=")
    per_clip = clip_seconds * fps_out
    if not (clip_seconds > 0 and fps_out > 0 and abs(per_clip - round(per_clip)) < 1e-9):
        raise ValueError(f"clip_seconds * fps_out must be a positive whole number of frames, "
                         f"got {clip_seconds} * {fps_out}")
    if not 0 <= jpeg_quality <= 100:
        raise ValueError(f"jpeg_quality: expected 0..100, got {jpeg_quality}")
    if timestamps not in ("fps", "stream"):
        raise ValueError(f"timestamps: expected 'fps' or 'stream', got {timestamps!r}")
    per_clip = int(round(per_clip))

    capture, info = _open(video_path)
    if fps_out > info.fps:
        capture.release()
        raise ValueError(f"{video_path}: fps_out {fps_out} exceeds the video's {info.fps} FPS")
    out_root.mkdir(parents=True, exist_ok=True)
    staging = out_root / f".{video_id}.tmp-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        n_samples, duration = _extract(capture, info, staging, video_id, per_clip, fps_out,
                                       [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)], size,
                                       timestamps, allow_truncated)
        clip_ids = _keep_clips(staging, video_id, n_samples, per_clip, duration, clip_seconds,
                               min_clip_seconds)
        _commit(staging, out_root, clip_ids, overwrite)
        return clip_ids
    finally:
        capture.release()
        shutil.rmtree(staging, ignore_errors=True)


def _extract(capture: cv2.VideoCapture, info: VideoInfo, staging: Path, video_id: str,
             per_clip: int, fps_out: float, params: list[int], size: tuple[int, int] | None,
             timestamps: str, allow_truncated: bool) -> tuple[int, float]:
    """Decode once, writing the frame nearest each sample time; returns (samples, duration s)."""
    def write(frame: np.ndarray, j: int) -> None:
        clip_dir = staging / clip_id(video_id, j // per_clip)
        clip_dir.mkdir(exist_ok=True)
        if size is not None:
            frame = cv2.resize(frame, (size[1], size[0]), interpolation=cv2.INTER_AREA)
        path = clip_dir / frame_name(j % per_clip)
        if not cv2.imwrite(str(path), frame, params):
            raise VideoError(f"{info.path}: cv2.imwrite failed for {path}")

    j = 0  # next sample; its time is j / fps_out
    previous: tuple[np.ndarray, float] | None = None
    decoded = 0
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        t = decoded / info.fps if timestamps == "fps" else capture.get(cv2.CAP_PROP_POS_MSEC) / 1e3
        if previous is not None and not t > previous[1]:
            raise VideoError(f"{info.path}: frame {decoded} time {t:.4f} s does not increase "
                             f"(previous {previous[1]:.4f} s); try timestamps='fps'")
        while j / fps_out <= t:  # the sample time lies between the previous frame and this one
            target = j / fps_out
            nearer_previous = previous is not None and target - previous[1] <= t - target
            write(previous[0] if nearer_previous else frame, j)
            j += 1
        previous = (frame, t)
        decoded += 1
    if decoded == 0:
        raise VideoError(f"{info.path}: no frame could be decoded")
    shortfall = info.reported_frames - decoded
    if shortfall > max(_TRUNCATION_TOLERANCE_FRAMES,
                       _TRUNCATION_TOLERANCE_SHARE * info.reported_frames) and not allow_truncated:
        raise VideoError(f"{info.path}: decoded {decoded} of the {info.reported_frames} frames its "
                         "header reports (truncated or corrupt; allow_truncated=True keeps them)")
    duration = previous[1] + 1.0 / info.fps  # the last frame lasts one frame period
    while j / fps_out < duration:  # sample times after the last frame's start, within the video
        write(previous[0], j)
        j += 1
    return j, duration


def clip_id(video_id: str, clip: int) -> str:
    """Official trajectory id of a clip: ``<video id>_<clip:04d>``."""
    return f"{video_id}_{clip:04d}"


def _keep_clips(staging: Path, video_id: str, n_samples: int, per_clip: int, duration: float,
                clip_seconds: float, min_clip_seconds: float) -> list[str]:
    full, tail_frames = divmod(n_samples, per_clip)
    ids = [clip_id(video_id, c) for c in range(full)]
    if tail_frames:
        tail_seconds = duration - full * clip_seconds
        if tail_seconds >= min_clip_seconds:
            ids.append(clip_id(video_id, full))
        else:
            shutil.rmtree(staging / clip_id(video_id, full))
    return ids


def _commit(staging: Path, out_root: Path, clip_ids: list[str], overwrite: bool) -> None:
    existing = [c for c in clip_ids if (out_root / c).exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{out_root / existing[0]}: clip folder exists "
                              f"({len(existing)} of {len(clip_ids)} clips; overwrite=True replaces)")
    for c in clip_ids:  # each rename is atomic: a clip folder is complete or absent
        if (out_root / c).exists():
            shutil.rmtree(out_root / c)
        os.replace(staging / c, out_root / c)


def parse_size(text: str) -> tuple[int, int]:
    """``HxW`` -> (H, W), both whole numbers >= 1 (argparse's type for ``--size``)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HxW such as 360x640, got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"expected HxW with both sides >= 1, got {text!r}")
    return h, w


def check_command(args) -> None:
    """Every option and every video before the first is split: one line, exit 2, nothing written.
    (A video that fails midway, a frame that does not decode, is counted and the others go on.)"""
    per_clip = args.clip_seconds * args.fps_out
    if not (args.clip_seconds > 0 and args.fps_out > 0 and abs(per_clip - round(per_clip)) < 1e-9):
        raise VideoError(f"--clip-seconds {args.clip_seconds} x --fps-out {args.fps_out}: expected a positive "
                         "whole number of frames a clip")
    if not (math.isfinite(args.min_clip_seconds) and args.min_clip_seconds >= 0):
        raise VideoError(f"--min-clip-seconds {args.min_clip_seconds}: expected a number of seconds >= 0")
    if not 0 <= args.jpeg_quality <= 100:
        raise VideoError(f"--jpeg-quality {args.jpeg_quality}: expected 0..100")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise VideoError(f"--out {out}: is a file; expected the output root folder")
    seen: dict[str, str] = {}
    for video in args.videos:
        path = Path(video)
        if not is_valid_traj_id(path.stem):
            raise VideoError(f"{path}: video id {path.stem!r} is not a safe folder name "
                             "(letters, digits, '_', '-', '.')")
        if path.stem in seen:
            raise VideoError(f"{path}: its clips would be named like {seen[path.stem]}'s (the same file stem)")
        seen[path.stem] = str(path)
        try:
            info = probe_video(path)
        except FileNotFoundError as e:
            raise VideoError(str(e)) from None
        if args.fps_out > info.fps:
            raise VideoError(f"{path}: --fps-out {args.fps_out} exceeds the video's {info.fps:g} FPS")


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="urbannav split-video",
        description="Split walking videos into clips of 1 FPS frames in the official layout.")
    parser.add_argument("videos", nargs="+", help="video files; the clip ids use the file stem")
    parser.add_argument("--out", required=True, help="output root (one folder per clip)")
    parser.add_argument("--clip-seconds", type=float, default=120)
    parser.add_argument("--fps-out", type=float, default=1)
    parser.add_argument("--min-clip-seconds", type=float, default=18.0,
                        help="drop a last clip shorter than this (0 keeps any, as the authors)")
    parser.add_argument("--jpeg-quality", type=int, default=95)
    parser.add_argument("--size", type=parse_size, default=None, help="resize frames to HxW")
    parser.add_argument("--timestamps", choices=("fps", "stream"), default="fps")
    parser.add_argument("--allow-truncated", action="store_true")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--overwrite", action="store_true", help="replace existing clip folders")
    group.add_argument("--skip-existing", action="store_true",
                       help="skip a video whose first clip folder exists (resume a run)")
    args = parser.parse_args(argv)
    check_command(args)
    failures = 0
    for video in args.videos:
        if args.skip_existing and (Path(args.out) / clip_id(Path(video).stem, 0)).exists():
            print(f"{video}: skipped (clips exist)")
            continue
        try:
            ids = split_video(video, args.out, clip_seconds=args.clip_seconds,
                              fps_out=args.fps_out, min_clip_seconds=args.min_clip_seconds,
                              jpeg_quality=args.jpeg_quality, size=args.size,
                              timestamps=args.timestamps, overwrite=args.overwrite,
                              allow_truncated=args.allow_truncated)
        except (VideoError, FileNotFoundError, FileExistsError, ValueError) as e:
            print(f"error: {e}", file=sys.stderr)
            failures += 1
            continue
        print(f"{video}: {len(ids)} clips" + (f" ({ids[0]} .. {ids[-1]})" if ids else ""))
    return 1 if failures else 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main)
