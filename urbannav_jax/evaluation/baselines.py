"""Non-learned reference predictors, scored by the same metrics as the policy."""

from __future__ import annotations

import numpy as np

from urbannav_jax.config import BASELINES, Config
from urbannav_jax.errors import UserError
from urbannav_jax.evaluation.predictions import Predictor, PredictorOutput
from urbannav_jax.evaluation.scoring import EvalStores, evaluate_predictor


class UnknownBaselineError(UserError, ValueError):
    pass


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


def baseline_predictor(name: str, pred: int) -> Predictor:
    if name == "constant_velocity":
        return lambda batch: PredictorOutput(constant_velocity(np.asarray(batch.past, np.float32), pred))
    raise UnknownBaselineError(f"eval.baselines: unknown baseline {name!r} (known: {', '.join(BASELINES)})")


def baseline_results(cfg: Config, name: str, eval_stores: EvalStores) -> dict[str, dict]:
    """Scores of a baseline on every evaluation split (the same fixed sets as the policy)."""
    predictor = baseline_predictor(name, cfg.sampler.pred)
    return {split: evaluate_predictor(predictor, store, store_dir, cfg)
            for split, (store, store_dir) in eval_stores.items()}


def display_name(name: str) -> str:
    return name.replace("_", " ")

