"""What the official layout's readers report: each departure from the layout is a ``Problem``
naming the trajectory, the file and the line or field (``official/layout.py`` has the layout)."""

from __future__ import annotations

import enum
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from urbannav_jax.errors import UserError


class Kind(enum.StrEnum):
    """Every kind of problem the reader and the validator report."""

    # errors: the trajectory cannot be used
    BAD_ID = "bad_id"
    MISSING_FOLDER = "missing_folder"
    MISSING_FILE = "missing_file"
    UNREADABLE_FILE = "unreadable_file"
    EMPTY_POSES = "empty_poses"
    UNPARSABLE_ROW = "unparsable_row"
    WRONG_COLUMN_COUNT = "wrong_column_count"
    NON_FINITE_VALUE = "non_finite_value"
    INVALID_JSON = "invalid_json"
    BAD_LABEL_STRUCTURE = "bad_label_structure"
    BAD_LABEL_KEY = "bad_label_key"
    EMPTY_LABELS = "empty_labels"
    BAD_LABEL_ENTRY = "bad_label_entry"
    GOAL_OUTSIDE_POSES = "goal_outside_poses"
    GOAL_OUTSIDE_FRAMES = "goal_outside_frames"
    NO_FRAMES = "no_frames"
    MISSING_FRAME = "missing_frame"
    UNREADABLE_IMAGE = "unreadable_image"
    # warnings: reported, the trajectory stays usable
    NAN_TRUNCATED = "nan_truncated"
    GOAL_AFTER_NAN = "goal_after_nan"
    FRAME_POSE_COUNT_MISMATCH = "frame_pose_count_mismatch"
    BBOX_UNORDERED = "bbox_unordered"
    BAD_FRAME_NAME = "bad_frame_name"  # a .jpg that is not <index:04d>.jpg: ignored
    DUPLICATE_ID = "duplicate_id"


Severity = Literal["error", "warning"]


@dataclass(frozen=True)
class Problem:
    """One finding: ``kind`` in ``traj_id/file`` at ``where`` (a line, a key, a field)."""

    kind: Kind
    traj_id: str
    file: str  # a name inside the trajectory folder; "" = the folder itself
    where: str  # "line 12", "key '0042' entry 0 field 'bbox'", ""
    message: str
    severity: Severity = "error"

    def __str__(self) -> str:
        location = f"{self.traj_id}/{self.file}" if self.file else f"{self.traj_id}/"
        if self.where:
            location += f" ({self.where})"
        return f"{location}: {self.message} [{self.kind}]"

    def to_dict(self) -> dict[str, str]:
        return {"kind": str(self.kind), "severity": self.severity, "traj_id": self.traj_id,
                "file": self.file, "where": self.where, "message": self.message}


class LayoutError(UserError, ValueError):
    """A trajectory that does not follow the official layout; ``problem`` says where."""

    def __init__(self, problem: Problem, root: str | os.PathLike[str] | None = None):
        prefix = f"{Path(root)}/" if root is not None else ""
        super().__init__(f"{prefix}{problem}")
        self.problem = problem
