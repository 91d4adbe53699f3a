"""Visual-odometry poses -> ``traj_data.txt`` per clip folder (docs/REFERENCE.md, "Dataset layout").

Input: camera-to-world poses of one video (or one clip) from a visual-odometry run, in one of

- **TUM** (``tum``): ``t x y z qx qy qz qw`` a line, space separated, ``#`` starts a comment. What
  DPVO's ``demo.py --save_trajectory`` writes; its ``t`` is the index of the frame in DPVO's
  input stream, not seconds (``--time-unit frames``, see :class:`FrameClock`).
- **COLMAP** ``images.txt`` (``colmap``): two lines an image, ``IMAGE_ID QW QX QY QZ TX TY TZ
  CAMERA_ID NAME`` then its 2-D points (possibly empty). The pose is world-to-camera and is
  inverted here. The time is the frame number in ``NAME`` (its last run of digits) over
  ``--fps``. DPVO's ``--save_colmap`` writes no ``NAME``: then ``IMAGE_ID - 1`` (1-based, in
  stream order) is the frame number. Unregistered images are simply absent (a gap).
- **CSV** (``csv``): a header row naming the columns (case-insensitive, any order, other
  columns ignored): a time ``t`` / ``time`` / ``timestamp`` / ``time_s`` (its unit per
  ``--time-unit``) or a frame number ``frame`` / ``frame_index`` / ``frame_id`` (over
  ``--fps``); the position ``x y z`` (or ``tx ty tz``); the rotation ``qx qy qz qw``
  (scalar-last); optionally ``valid`` / ``tracked`` (0/1, true/false, yes/no; false = lost) or
  ``lost`` (true = lost). Poses are camera-to-world, like TUM.

Tracking failures: a NaN or empty pose value, an all-zero quaternion, or a CSV row flagged lost.
Every file is validated before anything is written; a bad value is a :class:`PoseFileError`
naming the file, the line and the field.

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
import csv
import io
import math
import re
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np

from urbannav_jax import atomic, config_args
from urbannav_jax.config import ConfigError, CurateConfig, load_config
from urbannav_jax.data.geometry import quat_to_matrix
from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.official.layout import POSE_COLUMNS, TRAJ_DATA, is_valid_traj_id, scan_frames

PoseFormat = Literal["auto", "tum", "colmap", "csv"]
StampKind = Literal["time", "frame"]
_TIME_TOLERANCE_S = 1e-9  # a row time this close to an input stamp takes that pose exactly

CSV_TIME_NAMES = ("t", "time", "timestamp", "time_s")
CSV_FRAME_NAMES = ("frame", "frame_index", "frame_id")
CSV_POSITION_NAMES = (("x", "y", "z"), ("tx", "ty", "tz"))
CSV_ROTATION_NAMES = ("qx", "qy", "qz", "qw")
CSV_VALID_NAMES = ("valid", "tracked")
CSV_LOST_NAMES = ("lost",)
_TRUE, _FALSE = ("1", "true", "yes", "y", "t"), ("0", "false", "no", "n", "f")


class PoseFileError(UserError, ValueError):
    """A pose file that cannot be imported; the message names the file, line and field."""


@dataclass(frozen=True)
class RawPoses:
    """A parsed pose file, before its stamps are put on a clock. N = input poses."""

    path: Path
    stamps: np.ndarray  # (N,) float64, strictly increasing
    kind: StampKind  # "time": per FrameClock.time_unit; "frame": frame numbers
    poses: np.ndarray  # (N, 7) x y z qx qy qz qw camera-to-world, unit quaternions; NaN = lost
    lines: np.ndarray  # (N,) 1-based line of each pose in the file


@dataclass(frozen=True)
class FrameClock:
    """How a file's stamps become seconds of the video (or clip) the clips were cut from.

    Frame numbers ``n`` are at ``(frame_offset + frame_step * n) / fps`` seconds. For DPVO on a
    video file with ``--stride=s --skip=k`` the stamp ``n`` is decoded frame ``k + s * n + s - 1``
    (its reader keeps the last of each ``s`` frames): ``frame_step=s, frame_offset=k + s - 1``;
    on an image folder it is image ``k + s * n``: ``frame_offset=k``.
    """

    time_unit: Literal["seconds", "frames"] = "seconds"
    fps: float = 0.0
    frame_step: int = 1
    frame_offset: int = 0

    def seconds(self, raw: RawPoses) -> np.ndarray:
        if raw.kind == "time" and self.time_unit == "seconds":
            return raw.stamps
        if not (math.isfinite(self.fps) and self.fps > 0):
            what = "its stamps are frame numbers" if raw.kind == "frame" else "--time-unit frames"
            raise PoseFileError(f"{raw.path}: {what}: pass the frame rate (--fps / fps=), got {self.fps}")
        return (self.frame_offset + self.frame_step * raw.stamps) / self.fps


@dataclass(frozen=True)
class PoseTrack:
    """Camera-to-world poses on the seconds of a video or clip clock."""

    path: Path
    t: np.ndarray  # (N,) seconds, strictly increasing
    poses: np.ndarray  # (N, 7), NaN rows = tracking lost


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


# ----------------------------------------------------------------------------- parsing


def _read_text(path: Path) -> str:
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such pose file")
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise PoseFileError(f"{path}: not a UTF-8 text file (byte {e.start})") from None


def _number(text: str, path: Path, line: int, name: str, *, nan_ok: bool) -> float:
    try:
        value = float(text)
    except ValueError:
        raise PoseFileError(f"{path}: line {line}: field {name!r}: {text!r} is not a number") from None
    if math.isinf(value):
        raise PoseFileError(f"{path}: line {line}: field {name!r} is infinite (NaN marks a lost pose)")
    if math.isnan(value) and not nan_ok:
        raise PoseFileError(f"{path}: line {line}: field {name!r} is NaN: expected a number")
    return value


def _finish(path: Path, stamps: list[float], rows: list[list[float]], lost: list[bool], lines: list[int],
            kind: StampKind) -> RawPoses:
    if not rows:
        raise PoseFileError(f"{path}: no poses")
    s = np.asarray(stamps, dtype=np.float64)
    poses = np.asarray(rows, dtype=np.float64).reshape(-1, 7)
    line_arr = np.asarray(lines)
    bad = np.flatnonzero(np.diff(s) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise PoseFileError(f"{path}: line {line_arr[i]}: field {'t' if kind == 'time' else 'frame'!r}: "
                            f"{s[i]:g} does not increase (previous {s[i - 1]:g} on line {line_arr[i - 1]})")
    norm = np.linalg.norm(poses[:, 3:], axis=1)
    lost_arr = np.asarray(lost) | ~np.isfinite(poses).all(axis=1) | ~(norm > 0)  # zero quaternion: lost
    poses = poses.copy()
    poses[~lost_arr, 3:] /= norm[~lost_arr, None]
    poses[lost_arr] = np.nan
    return RawPoses(path, s, kind, poses, line_arr)


TUM_FIELDS = POSE_COLUMNS  # t x y z qx qy qz qw


def read_tum(path: str | Path) -> RawPoses:
    """TUM trajectory (DPVO ``--save_trajectory``): ``t x y z qx qy qz qw``; ``#`` comments."""
    path = Path(path)
    stamps, rows, lost, lines = [], [], [], []
    for line_no, line in enumerate(_read_text(path).splitlines(), start=1):
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        if len(fields) != len(TUM_FIELDS):
            raise PoseFileError(f"{path}: line {line_no}: expected {len(TUM_FIELDS)} fields "
                                f"({' '.join(TUM_FIELDS)}), got {len(fields)}")
        stamps.append(_number(fields[0], path, line_no, "t", nan_ok=False))
        rows.append([_number(v, path, line_no, n, nan_ok=True) for v, n in zip(fields[1:], TUM_FIELDS[1:])])
        lost.append(False)
        lines.append(line_no)
    return _finish(path, stamps, rows, lost, lines, "time")


COLMAP_FIELDS = ("IMAGE_ID", "QW", "QX", "QY", "QZ", "TX", "TY", "TZ", "CAMERA_ID", "NAME")


def _frame_number(name: str, image_id: int, path: Path, line: int) -> int:
    if not name:  # DPVO --save_colmap: images numbered 1.. in stream order, no name
        return image_id - 1
    digits = re.findall(r"\d+", Path(name).stem)
    if not digits:
        raise PoseFileError(f"{path}: line {line}: field 'NAME': {name!r} holds no frame number")
    return int(digits[-1])


def read_colmap_images(path: str | Path) -> RawPoses:
    """COLMAP ``images.txt`` (world-to-camera, inverted here); stamps are frame numbers."""
    path = Path(path)
    text_lines = _read_text(path).splitlines()
    found: list[tuple[int, list[float], int]] = []  # (frame, c2w pose, line)
    i = 0
    while i < len(text_lines):
        line_no, line = i + 1, text_lines[i].strip()
        i += 1
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        if len(fields) < 9:
            raise PoseFileError(f"{path}: line {line_no}: expected {' '.join(COLMAP_FIELDS)}, got "
                                f"{len(fields)} fields")
        try:
            image_id, _camera_id = int(fields[0]), int(fields[8])
        except ValueError:
            raise PoseFileError(f"{path}: line {line_no}: fields 'IMAGE_ID' and 'CAMERA_ID' must be "
                                f"integers, got {fields[0]!r} and {fields[8]!r}") from None
        values = [_number(v, path, line_no, n, nan_ok=True) for v, n in zip(fields[1:8], COLMAP_FIELDS[1:8])]
        if i < len(text_lines):  # the POINTS2D line: X Y POINT3D_ID triples, possibly none
            points = text_lines[i].split()
            if points and (points[0].startswith("#") or len(points) % 3):
                raise PoseFileError(f"{path}: line {i + 1}: expected the POINTS2D line of the image on "
                                    f"line {line_no} (X Y POINT3D_ID triples, or empty), got "
                                    f"{len(points)} fields")
            i += 1
        frame = _frame_number(" ".join(fields[9:]), image_id, path, line_no)
        found.append((frame, _colmap_to_camera_to_world(values), line_no))
    found.sort(key=lambda f: f[0])
    for (fa, _, la), (fb, _, lb) in zip(found, found[1:]):
        if fa == fb:
            raise PoseFileError(f"{path}: line {lb}: field 'NAME': frame {fb} already on line {la}")
    return _finish(path, [float(f) for f, _, _ in found], [p for _, p, _ in found], [False] * len(found),
                   [ln for _, _, ln in found], "frame")


def _colmap_to_camera_to_world(values: list[float]) -> list[float]:
    """COLMAP's ``QW QX QY QZ TX TY TZ`` (x_cam = R x_world + t) -> camera-to-world pose row."""
    qw, qx, qy, qz, tx, ty, tz = values
    q = np.array([qx, qy, qz, qw])
    norm = float(np.linalg.norm(q))
    if not (norm > 0) or not math.isfinite(norm):
        return [math.nan] * 7  # lost
    rot = quat_to_matrix(q / norm)
    centre = -rot.T @ np.array([tx, ty, tz])
    inverse = np.array([-qx, -qy, -qz, qw]) / norm  # the conjugate rotates world <- camera
    return [*centre.tolist(), *inverse.tolist()]


def _csv_column(header: list[str], names: Sequence[str], path: Path, required: bool, what: str) -> int | None:
    hits = [i for i, h in enumerate(header) if h in names]
    if len(hits) > 1:
        raise PoseFileError(f"{path}: line 1: header names the {what} twice ({header[hits[0]]!r}, "
                            f"{header[hits[1]]!r})")
    if not hits:
        if required:
            raise PoseFileError(f"{path}: line 1: header has no {what} column (expected one of "
                                f"{', '.join(names)}; got {', '.join(header)})")
        return None
    return hits[0]


def read_pose_csv(path: str | Path) -> RawPoses:
    """CSV with a header row; accepted column names in the module docstring."""
    path = Path(path)
    rows_in = list(csv.reader(io.StringIO(_read_text(path))))
    if not rows_in or not any(c.strip() for c in rows_in[0]):
        raise PoseFileError(f"{path}: line 1: expected a header row naming the columns")
    header = [h.strip().lower() for h in rows_in[0]]
    time_col = _csv_column(header, CSV_TIME_NAMES, path, False, "time")
    frame_col = _csv_column(header, CSV_FRAME_NAMES, path, False, "frame")
    if (time_col is None) == (frame_col is None):
        raise PoseFileError(f"{path}: line 1: expected exactly one stamp column, a time "
                            f"({', '.join(CSV_TIME_NAMES)}) or a frame ({', '.join(CSV_FRAME_NAMES)})")
    positions = next((names for names in CSV_POSITION_NAMES if names[0] in header), CSV_POSITION_NAMES[0])
    pose_cols = [_csv_column(header, (n,), path, True, n) for n in (*positions, *CSV_ROTATION_NAMES)]
    valid_col = _csv_column(header, CSV_VALID_NAMES, path, False, "valid flag")
    lost_col = _csv_column(header, CSV_LOST_NAMES, path, False, "lost flag")
    stamp_col, stamp_name = (time_col, header[time_col]) if time_col is not None else (frame_col, header[frame_col])

    stamps, rows, lost, lines = [], [], [], []
    for line_no, row in enumerate(rows_in[1:], start=2):
        if not any(c.strip() for c in row):
            continue
        if len(row) != len(header):
            raise PoseFileError(f"{path}: line {line_no}: expected {len(header)} fields as the header, got {len(row)}")
        stamps.append(_number(row[stamp_col], path, line_no, stamp_name, nan_ok=False))
        rows.append([math.nan if not row[c].strip() else
                     _number(row[c], path, line_no, header[c], nan_ok=True) for c in pose_cols])
        flag = False
        if valid_col is not None:
            flag = not _boolean(row[valid_col], path, line_no, header[valid_col])
        if lost_col is not None:
            flag = flag or _boolean(row[lost_col], path, line_no, header[lost_col])
        lost.append(flag)
        lines.append(line_no)
    return _finish(path, stamps, rows, lost, lines, "time" if time_col is not None else "frame")


def _boolean(text: str, path: Path, line: int, name: str) -> bool:
    value = text.strip().lower()
    if value in _TRUE:
        return True
    if value in _FALSE:
        return False
    raise PoseFileError(f"{path}: line {line}: field {name!r}: expected 1/0, true/false or yes/no, got {text!r}")


def detect_format(path: Path) -> Literal["tum", "colmap", "csv"]:
    """``.csv`` -> csv; a file named ``images.txt`` -> colmap; anything else -> tum."""
    if path.suffix.lower() == ".csv":
        return "csv"
    if path.name.lower() == "images.txt":
        return "colmap"
    return "tum"


_READERS = {"tum": read_tum, "colmap": read_colmap_images, "csv": read_pose_csv}


def load_poses(path: str | Path, fmt: PoseFormat = "auto", clock: FrameClock = FrameClock()) -> PoseTrack:
    """Parse and validate a pose file and put its stamps on the seconds of its clock."""
    path = Path(path)
    if fmt not in ("auto", *_READERS):
        raise PoseFileError(f"{path}: format {fmt!r}: expected one of auto, {', '.join(_READERS)}")
    raw = _READERS[detect_format(path) if fmt == "auto" else fmt](path)
    return PoseTrack(path, clock.seconds(raw), raw.poses)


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
                clip: str | None = None, fmt: PoseFormat = "auto", clock: FrameClock = FrameClock(),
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
