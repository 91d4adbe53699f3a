"""Reader of the official UrbanNav dataset layout (docs/REFERENCE.md, "Dataset layout").

One folder per trajectory, ``<youtube_id>_<clip:04d>``, holding

- ``0000.jpg, 0001.jpg, ...``: frames at 1 FPS, numbered contiguously from 0000;
- ``traj_data.txt``: 5 Hz camera poses, one row ``t x y z qx qy qz qw`` per line;
- ``label.json``: ``{"<t_g:04d>": [{"prompt": str, "bbox": [x1, y1, x2, y2], "distance": m}]}``.

Parsing is strict: every departure from that layout becomes a :class:`Problem` naming the
trajectory, the file and the line or field. :func:`inspect_trajectory` collects all of them
(the validator reports them); :func:`read_trajectory` raises :class:`LayoutError` at the first
error. Warnings (a NaN truncation, goals the truncation cuts off) never stop a read.

Pose semantics (docs/REFERENCE.md, "Sampler"): the 1 Hz poses are ``poses[::pose_stride]``, truncated at the first row
holding a NaN in ``x .. qw`` (the time column is ignored, as in the authors' code). The authors
meant this truncation, but their ``argmin`` drops any trajectory holding a NaN; here a NaN row is
not a fault, the raw 5 Hz rows are kept as they are and :attr:`OfficialTrajectory.len_1hz` is
the truncated length.

Goal checks, precisely (``M = len(poses[::pose_stride])``, ``L`` = ``M`` after truncation,
``F`` = number of frames):

- ``t_g >= M``: error ``goal_outside_poses``, the label names a time the clip has no pose for;
- ``t_g >= F``: error ``goal_outside_frames``, the goal frame has no jpg;
- ``L <= t_g < M``: warning ``goal_after_nan``, a goal the sampler can never use because the
  poses were truncated before it (the sampler keeps only ``t_g < L``).

This module needs NumPy and the standard library only; image decoding lives in ``validate``.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from urbannav_jax.official.labels import LABELS, LabelEntry, parse_labels
from urbannav_jax.official.problems import Kind, LayoutError, Problem

__all__ = [  # the readers' names, importable from here as before the labels and problems moved out
    "DEFAULT_POSE_STRIDE", "Kind", "LABELS", "LabelEntry", "LayoutError", "OfficialTrajectory", "POSE_COLUMNS",
    "Problem", "TRAJ_DATA", "frame_name", "inspect_trajectory", "is_valid_traj_id", "iter_trajectories",
    "list_trajectory_ids", "parse_labels", "parse_traj_data", "read_trajectory", "scan_frames", "truncated_length",
]

TRAJ_DATA = "traj_data.txt"
POSE_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
DEFAULT_POSE_STRIDE = 5  # 5 Hz poses, 1 FPS frames

# A trajectory id is a folder name taken from files downloaded from the internet (the split
# pickles), so it must never reach outside the dataset root: no separators, no leading dot.
_TRAJ_ID_RE = re.compile(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,254}")
_FRAME_RE = re.compile(r"(\d{4,})\.jpg")


@dataclass(frozen=True)
class OfficialTrajectory:
    """A parsed trajectory folder. P = 5 Hz pose rows, F = frames."""

    traj_id: str
    directory: Path
    t: np.ndarray  # (P,) float64, the time column of traj_data.txt
    poses: np.ndarray  # (P, 7) float64 x y z qx qy qz qw, NaN rows kept as in the file
    frame_paths: tuple[Path, ...]  # (F,) 0000.jpg .. in order, contiguous
    labels: tuple[LabelEntry, ...]  # sorted by t_g, file order within a goal
    pose_stride: int
    len_1hz: int  # 1 Hz pose count after [::pose_stride] and truncation at the first NaN
    warnings: tuple[Problem, ...] = field(default=())

    @property
    def n_frames(self) -> int:
        return len(self.frame_paths)

    @property
    def poses_1hz(self) -> np.ndarray:
        """(len_1hz, 7) the 1 Hz poses the sampler uses."""
        return self.poses[:: self.pose_stride][: self.len_1hz]

    @property
    def goals(self) -> tuple[int, ...]:
        """Distinct goal frames t_g, ascending."""
        return tuple(sorted({e.t_g for e in self.labels}))

    def frame_path(self, index: int) -> Path:
        return self.directory / frame_name(index)


def frame_name(index: int) -> str:
    """The official frame file name: ``str(index).zfill(4) + '.jpg'`` as the authors build it."""
    return f"{index:04d}.jpg"


def is_valid_traj_id(traj_id: object) -> bool:
    """True for a string that is safe as a folder name under the dataset root."""
    return isinstance(traj_id, str) and _TRAJ_ID_RE.fullmatch(traj_id) is not None


def truncated_length(poses_Px7: np.ndarray, pose_stride: int = DEFAULT_POSE_STRIDE) -> int:
    """1 Hz pose count: rows ``[::pose_stride]`` up to (not including) the first with a NaN."""
    nan_1hz = np.isnan(poses_Px7[::pose_stride]).any(axis=1)
    return int(np.argmax(nan_1hz)) if nan_1hz.any() else int(nan_1hz.shape[0])


# --------------------------------------------------------------------------- traj_data.txt


@dataclass(frozen=True)
class _PoseTable:
    t: np.ndarray  # (P,)
    poses: np.ndarray  # (P, 7)
    lines: np.ndarray  # (P,) 1-based line number of each row in the file


def parse_traj_data(path: Path, traj_id: str) -> tuple[_PoseTable | None, list[Problem]]:
    """Parse ``traj_data.txt``: 8 whitespace-separated floats a line; blank lines are skipped.

    NaN values are accepted (truncation, not a fault); inf or text is an error naming the line.
    Returns ``(None, problems)`` when any row is bad: a half-parsed pose table is never used.
    """
    problems: list[Problem] = []

    def problem(kind: Kind, where: str, message: str) -> None:
        problems.append(Problem(kind, traj_id, TRAJ_DATA, where, message))

    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        problem(Kind.UNREADABLE_FILE, f"byte {e.start}", f"not UTF-8 text ({e.reason})")
        return None, problems
    except OSError as e:
        problem(Kind.UNREADABLE_FILE, "", f"cannot read: {e.strerror or e}")
        return None, problems

    rows: list[list[float]] = []
    lines: list[int] = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        fields = line.split()
        if not fields:
            continue
        if len(fields) != len(POSE_COLUMNS):
            problem(Kind.WRONG_COLUMN_COUNT, f"line {line_no}",
                    f"expected {len(POSE_COLUMNS)} columns ({' '.join(POSE_COLUMNS)}), "
                    f"got {len(fields)}")
            continue
        try:
            values = [float(v) for v in fields]
        except ValueError:
            bad = next(v for v in fields if not _is_float(v))
            column = POSE_COLUMNS[fields.index(bad)]
            problem(Kind.UNPARSABLE_ROW, f"line {line_no}",
                    f"column {column!r}: {bad!r} is not a number")
            continue
        infinite = [c for c, v in zip(POSE_COLUMNS, values) if math.isinf(v)]
        if infinite:
            problem(Kind.NON_FINITE_VALUE, f"line {line_no}",
                    f"column {infinite[0]!r} is infinite (NaN marks a lost pose; inf is not allowed)")
            continue
        rows.append(values)
        lines.append(line_no)

    if problems:
        return None, problems
    if not rows:
        problem(Kind.EMPTY_POSES, "", "no pose rows")
        return None, problems
    table = np.asarray(rows, dtype=np.float64)
    return _PoseTable(t=table[:, 0], poses=table[:, 1:], lines=np.asarray(lines)), problems


def _is_float(value: str) -> bool:
    try:
        float(value)
    except ValueError:
        return False
    return True


def _nan_warnings(table: _PoseTable, pose_stride: int, traj_id: str) -> list[Problem]:
    nan_rows = np.flatnonzero(np.isnan(table.poses).any(axis=1))
    if nan_rows.size == 0:
        return []
    first = int(nan_rows[0])
    total_1hz = len(table.poses[::pose_stride])
    kept = truncated_length(table.poses, pose_stride)
    effect = (f"1 Hz poses truncated to {kept} of {total_1hz}" if kept < total_1hz
              else f"not on the 1 Hz grid (rows [::{pose_stride}]); 1 Hz poses unaffected")
    return [Problem(Kind.NAN_TRUNCATED, traj_id, TRAJ_DATA, f"line {table.lines[first]}",
                    f"NaN pose ({nan_rows.size} NaN rows in all): {effect}", "warning")]


# --------------------------------------------------------------------------- frames


def scan_frames(directory: Path, traj_id: str) -> tuple[list[Path], list[Problem]]:
    """The frames ``0000.jpg ..`` of a folder, in order; gaps and odd names are problems."""
    problems: list[Problem] = []
    indexed: dict[int, Path] = {}
    try:
        entries = sorted(os.scandir(directory), key=lambda e: e.name)
    except OSError as e:
        return [], [Problem(Kind.UNREADABLE_FILE, traj_id, "", "",
                            f"cannot list the folder: {e.strerror or e}")]
    for entry in entries:
        name = entry.name
        if not name.lower().endswith(".jpg"):
            continue  # traj_data.txt, label.json and anything else the release adds
        match = _FRAME_RE.fullmatch(name)
        if match is None or frame_name(int(match.group(1))) != name:
            problems.append(Problem(Kind.BAD_FRAME_NAME, traj_id, name, "",
                                    "ignored: a frame is named <index:04d>.jpg, e.g. 0007.jpg",
                                    "warning"))
            continue
        indexed[int(match.group(1))] = Path(entry.path)
    if not indexed:
        problems.append(Problem(Kind.NO_FRAMES, traj_id, "", "", "no frames (0000.jpg ...)"))
        return [], problems
    count = max(indexed) + 1
    missing = np.setdiff1d(np.arange(count), np.fromiter(indexed, int, len(indexed)))
    # One problem per run of missing frames, so a stray 9999.jpg cannot flood the report.
    for run in np.split(missing, np.flatnonzero(np.diff(missing) > 1) + 1) if missing.size else ():
        first, last = int(run[0]), int(run[-1])
        where = "" if first == last else f"frames {first:04d}..{last:04d} ({len(run)} missing)"
        problems.append(Problem(Kind.MISSING_FRAME, traj_id, frame_name(first), where,
                                f"frame missing: numbering must be contiguous 0000..{count - 1:04d}"))
    return [indexed[i] for i in sorted(indexed)], problems


# --------------------------------------------------------------------------- a trajectory


def _goal_problems(labels: Iterable[LabelEntry], *, total_1hz: int | None, len_1hz: int | None,
                   n_frames: int | None, traj_id: str) -> list[Problem]:
    problems = []
    for t_g in sorted({e.t_g for e in labels}):
        where = f"key '{t_g:04d}'"
        if total_1hz is not None and t_g >= total_1hz:
            problems.append(Problem(Kind.GOAL_OUTSIDE_POSES, traj_id, LABELS, where,
                                    f"goal frame {t_g} >= {total_1hz}, the number of 1 Hz poses"))
        elif len_1hz is not None and t_g >= len_1hz:
            problems.append(Problem(Kind.GOAL_AFTER_NAN, traj_id, LABELS, where,
                                    f"goal frame {t_g} >= {len_1hz}, the 1 Hz pose count after "
                                    "NaN truncation: the sampler will not use it", "warning"))
        if n_frames is not None and t_g >= n_frames:
            problems.append(Problem(Kind.GOAL_OUTSIDE_FRAMES, traj_id, LABELS, where,
                                    f"goal frame {t_g} has no jpg (frames 0000..{n_frames - 1:04d})"))
    return problems


def inspect_trajectory(root: str | os.PathLike[str], traj_id: str, *,
                       pose_stride: int = DEFAULT_POSE_STRIDE
                       ) -> tuple[OfficialTrajectory | None, list[Problem]]:
    """Parse one trajectory folder and collect every problem (errors and warnings).

    Returns the trajectory (``None`` when any error was found) and the problems, in the order
    folder, traj_data.txt, label.json, frames, goals. Images are not opened here.
    """
    if not is_valid_traj_id(traj_id):
        return None, [Problem(Kind.BAD_ID, str(traj_id), "", "",
                              "not a safe folder name (letters, digits, '_', '-', '.'; "
                              "no separators, no leading '.')")]
    directory = Path(root) / traj_id
    if not directory.is_dir():
        return None, [Problem(Kind.MISSING_FOLDER, traj_id, "", "", f"no folder {directory}")]

    problems: list[Problem] = []
    table = None
    if (directory / TRAJ_DATA).is_file():
        table, found = parse_traj_data(directory / TRAJ_DATA, traj_id)
        problems += found
    else:
        problems.append(Problem(Kind.MISSING_FILE, traj_id, TRAJ_DATA, "", "file missing"))
    labels: list[LabelEntry] = []
    labels_ok = (directory / LABELS).is_file()
    if labels_ok:
        labels, found = parse_labels(directory / LABELS, traj_id)
        problems += found
    else:
        problems.append(Problem(Kind.MISSING_FILE, traj_id, LABELS, "", "file missing"))
    frames, found = scan_frames(directory, traj_id)
    problems += found

    total_1hz = len_1hz = None
    if table is not None:
        problems += _nan_warnings(table, pose_stride, traj_id)
        total_1hz = len(table.poses[::pose_stride])
        len_1hz = truncated_length(table.poses, pose_stride)
    # Numbering, not the file count, bounds the goals: a gap is reported on its own.
    n_frames = int(frames[-1].stem) + 1 if frames else None
    problems += _goal_problems(labels, total_1hz=total_1hz, len_1hz=len_1hz,
                               n_frames=n_frames, traj_id=traj_id)
    if total_1hz is not None and n_frames is not None and n_frames != total_1hz:
        problems.append(Problem(Kind.FRAME_POSE_COUNT_MISMATCH, traj_id, "", "",
                                f"{n_frames} frames but {total_1hz} 1 Hz poses "
                                f"({len(table.poses)} rows / stride {pose_stride})", "warning"))

    if table is None or not labels_ok or any(p.severity == "error" for p in problems):
        return None, problems
    trajectory = OfficialTrajectory(
        traj_id=traj_id, directory=directory, t=table.t, poses=table.poses,
        frame_paths=tuple(frames), labels=tuple(labels), pose_stride=pose_stride,
        len_1hz=int(len_1hz), warnings=tuple(problems))
    return trajectory, problems


def read_trajectory(root: str | os.PathLike[str], traj_id: str, *,
                    pose_stride: int = DEFAULT_POSE_STRIDE) -> OfficialTrajectory:
    """Read one trajectory; raises :class:`LayoutError` naming the file and line of the first error."""
    trajectory, problems = inspect_trajectory(root, traj_id, pose_stride=pose_stride)
    if trajectory is None:
        raise LayoutError(next(p for p in problems if p.severity == "error"), root)
    return trajectory


def list_trajectory_ids(root: str | os.PathLike[str]) -> list[str]:
    """Sorted names of the sub-folders of ``root`` that are valid trajectory ids.

    Hidden folders (temporary ``.name.tmp-<pid>`` staging folders) are not trajectories.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: dataset root is not a directory")
    return sorted(e.name for e in os.scandir(root) if e.is_dir() and is_valid_traj_id(e.name))


def iter_trajectories(root: str | os.PathLike[str], traj_ids: Iterable[str], *,
                      pose_stride: int = DEFAULT_POSE_STRIDE) -> Iterator[OfficialTrajectory]:
    """Read trajectories in order; raises at the first bad one (validate first to skip them)."""
    for traj_id in traj_ids:
        yield read_trajectory(root, traj_id, pose_stride=pose_stride)
