"""Non-learned reference predictors, scored by the same metrics as the policy."""

from __future__ import annotations

import numpy as np


def constant_velocity(past: np.ndarray, pred: int, window: int = 3) -> np.ndarray:
    """Extrapolate the mean velocity of the last ``window`` past steps.

    past: (B, C, 2) past poses in the current frame (step units, as the policy sees them,
    noise included); returns (B, pred, 2) waypoints starting from the origin, which is the
    current pose by construction. A window of a few steps averages out the input noise without
    lagging far behind a turn.
    """
    past = np.asarray(past, dtype=np.float64)
    if past.ndim != 3 or past.shape[-1] != 2:
        raise ValueError(f"past must have shape (B, C, 2), got {past.shape}")
    window = int(min(window, past.shape[1] - 1))
    if window < 1:
        raise ValueError("constant_velocity needs at least two past poses")
    velocity = (past[:, -1] - past[:, -1 - window]) / window  # (B, 2)
    steps = np.arange(1, pred + 1, dtype=np.float64)[None, :, None]
    return (steps * velocity[:, None, :]).astype(np.float32)
