"""The official UrbanNav dataset layout: reader, validator, split files, video tools.

``layout`` reads one trajectory folder (``read_trajectory``); ``validate`` checks a whole split
and writes a report of every problem (``validate_dataset``); ``splits`` loads the official split
pickles safely and plain-text id lists (``load_split``); ``video`` turns walking videos into clip
folders of 1 FPS frames (``split_video``; it needs OpenCV, so import it from its module).

Names are loaded on first use, so ``python -m urbannav_jax.official.validate`` runs its module
once and importing the package costs nothing.
"""

import importlib

_EXPORTS = {
    "Kind": "layout", "LabelEntry": "layout", "LayoutError": "layout",
    "OfficialTrajectory": "layout", "Problem": "layout", "inspect_trajectory": "layout",
    "is_valid_traj_id": "layout", "iter_trajectories": "layout",
    "list_trajectory_ids": "layout", "read_trajectory": "layout", "truncated_length": "layout",
    "SplitFileError": "splits", "load_split": "splits", "save_split": "splits",
    "ValidationError": "validate", "ValidationReport": "validate", "validate_dataset": "validate",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
