"""The feature store's format, schema version 1: every array's dtype and shape, the manifest's
counts, and the types the writer and the reader share (docs/ARCHITECTURE.md, "Feature store")."""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

import numpy as np

from urbannav_jax.errors import UserError

SCHEMA_VERSION = 1
MANIFEST = "manifest.json"
_HASH_CHUNK = 1 << 24  # bytes per read when verify() rehashes a file

# name -> (dtype, trailing shape given the manifest's d_v / d_t); the leading dim is the row count.
_SCHEMA: dict[str, tuple[str, tuple[str, ...]]] = {
    "visual": ("float16", ("d_v",)),
    "frame_valid": ("uint8", ()),
    "text": ("float16", ("d_t",)),
    "instruction_bytes": ("uint8", ()),
    "instruction_offsets": ("int64", ()),
    "traj_id_bytes": ("uint8", ()),
    "traj_id_offsets": ("int64", ()),
    "poses": ("float32", ("7",)),
    "traj_pose_offset": ("int64", ()),
    "traj_pose_len": ("int64", ()),
    "traj_frame_offset": ("int64", ()),
    "traj_frame_len": ("int64", ()),
    "traj_len": ("int64", ()),
    "traj_step_scale": ("float32", ()),
    "target_traj": ("int32", ()),
    "target_goal": ("int32", ()),
    "target_instr": ("int64", ()),
    "target_distance": ("float32", ()),
    "target_bbox": ("float32", ("4",)),
    "goal_traj": ("int32", ()),
    "goal_t": ("int32", ()),
    "goal_target_offset": ("int64", ()),
    "goal_target_count": ("int64", ()),
}

# The leading dimension of each array, as a function of the manifest counts.
_ROWS: dict[str, Callable[[dict[str, int]], int]] = {
    "visual": lambda c: c["frames"],
    "frame_valid": lambda c: c["frames"],
    "text": lambda c: c["instructions"],
    "instruction_offsets": lambda c: c["instructions"] + 1,
    "traj_id_offsets": lambda c: c["trajectories"] + 1,
    "poses": lambda c: c["pose_rows"],
    **{n: (lambda c: c["trajectories"]) for n in (
        "traj_pose_offset", "traj_pose_len", "traj_frame_offset", "traj_frame_len", "traj_len",
        "traj_step_scale")},
    **{n: (lambda c: c["targets"]) for n in (
        "target_traj", "target_goal", "target_instr", "target_distance", "target_bbox")},
    **{n: (lambda c: c["goals"]) for n in (
        "goal_traj", "goal_t", "goal_target_offset", "goal_target_count")},
}
_COUNTS = ("trajectories", "frames", "pose_rows", "instructions", "targets", "goals")

# Arrays a store may hold or lack. ``frames``: the RGB pixels of every frame, rows aligned with
# ``visual``, S = ``manifest["frame_size"]``; all trajectories have them or none does.
_OPTIONAL_SCHEMA: dict[str, tuple[str, tuple[str, ...]]] = {
    "frames": ("uint8", ("frame_size", "frame_size", "3")),
}
_ROWS["frames"] = lambda c: c["frames"]


class StoreError(UserError, RuntimeError):
    """A feature store that is missing, damaged, or being written with invalid input."""


VerifyMode = Literal["first_use", "always", "never"]
_VERIFY_MODES: tuple[str, ...] = ("first_use", "always", "never")
VERIFIED = ".verified.json"  # beside the arrays: which file contents were last checked
VERIFIED_SCHEMA = "urbannav-store-verified/1"


_EXPONENT_BITS = {2: 0x7C00, 4: 0x7F800000}  # float16 / float32: all set = inf or NaN


def _nonfinite_rows(rows: np.ndarray) -> np.ndarray:
    """Row mask of NaN/inf. A first pass over the exponent bits as integers (about 3x faster than
    ``np.isfinite`` on float16) finds the common case, no bad value, at hashing speed."""
    mask = _EXPONENT_BITS[rows.dtype.itemsize]
    bits = rows.view(rows.dtype.str.replace("f", "u"))
    if np.bitwise_and(bits, mask).max() != mask:
        return np.zeros(len(rows), dtype=bool)
    return ~np.isfinite(rows).reshape(len(rows), -1).all(axis=1)


# Arrays scanned while they are hashed. Poses may hold NaN after a trajectory's usable prefix
# (a lost pose truncates it there, docs/REFERENCE.md, 'Sampler'), never inf, and never NaN
# inside the prefix the writer measured; features and text hold neither.
_FINITE_SCANS: dict[str, Callable[[np.ndarray], np.ndarray]] = {
    "visual": _nonfinite_rows, "text": _nonfinite_rows, "poses": _nonfinite_rows,
}


def _fill(fh, view: memoryview) -> int:
    """Read into ``view`` until it is full or the file ends (a raw read may return less)."""
    n = 0
    while n < len(view) and (k := fh.readinto(view[n:])):
        n += k
    return n


class IntegrityReport(NamedTuple):
    """What ``FeatureStore.check_integrity`` did."""

    hashed_files: int
    hashed_bytes: int
    unchanged_files: int  # skipped: same size and mtime as at the recorded verification
    seconds: float

    def __str__(self) -> str:
        return (f"hashed {self.hashed_files} file(s), {self.hashed_bytes / 1e6:.1f} MB in {self.seconds:.2f} s; "
                f"{self.unchanged_files} unchanged since the last verification")


class Target(NamedTuple):
    """One landmark instruction reachable at goal frame ``t_g`` (a ``label.json`` entry)."""

    t_g: int
    instruction: str
    distance: float  # metres from the walker to the landmark at t_g
    bbox: tuple[float, float, float, float]  # x1 y1 x2 y2 in the frame


def _le(dtype: str) -> np.dtype:
    return np.dtype(dtype).newbyteorder("<")


def valid_prefix_len(poses_1hz: np.ndarray) -> int:
    """Rows before the first row holding a NaN (or another non-finite value).

    The authors mean to truncate at the first NaN; their ``argmin`` over the mask drops (docs/REFERENCE.md, "Sampler")
    any trajectory that holds one. Truncation is the intended behaviour and what the store keeps.
    An infinite value is treated like NaN: no step statistic survives it.
    """
    bad = ~np.isfinite(poses_1hz).all(axis=1)
    return int(np.argmax(bad)) if bad.any() else int(poses_1hz.shape[0])
