"""What every model returns: ``Outputs``, the contract between the models, the losses, the
evaluation and the export."""

from __future__ import annotations

from typing import Any, NamedTuple

import jax


class Outputs(NamedTuple):
    """Policy outputs, all float32 whatever the compute dtype.

    waypoints     (B, P, 2)    future positions in the current frame, step units
    orientation   (B, P, 2)    unit motion headings per future step, or None (no head)
    arrival_logit (B,)         logit of "the goal is reached"
    features      (B, P, D_v)  hallucinated features of the next P frames, or None
    batch_stats   pytree       updated BatchNorm statistics when train=True, else the input ones
    noise_pred    (B, P, 2)    model.policy=nomad_clip in train mode: the predicted diffusion noise,
    noise_target  (B, P, 2)    and the noise it was made with (losses.py adds their MSE); else None
    goal          (B, 2)       model.goal_head: the direction of the instruction's goal in the
                               current frame [x, z] (unnormalised; losses.py scores its cosine); else None
    modes         (B, K, P, 2) model.waypoint_modes = K > 1: every predicted path (``waypoints`` is
    mode_logits   (B, K)       the best-scored one) and the scores; else None
    """

    waypoints: jax.Array
    orientation: jax.Array | None
    arrival_logit: jax.Array
    features: jax.Array | None
    batch_stats: Any
    noise_pred: jax.Array | None = None
    noise_target: jax.Array | None = None
    goal: jax.Array | None = None
    modes: jax.Array | None = None
    mode_logits: jax.Array | None = None
