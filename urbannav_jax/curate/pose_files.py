"""Pose files of a visual-odometry run, parsed and put on a video's clock (``load_poses``).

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
"""

from __future__ import annotations

import csv
import io
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from urbannav_jax.data.geometry import quat_to_matrix
from urbannav_jax.errors import UserError
from urbannav_jax.official.layout import POSE_COLUMNS

PoseFormat = Literal["auto", "tum", "colmap", "csv"]
StampKind = Literal["time", "frame"]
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
