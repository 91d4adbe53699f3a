"""The one batch structure every module exchanges (docs/ARCHITECTURE.md)."""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np


class Batch(NamedTuple):
    """A batch of B samples; numpy on the host, jax arrays on device (a NamedTuple is a pytree).

    Shapes (context = pred = 8 with the authors' sampler, T = context, H = pred):
      obs        (B, T, D_v) float16  features of frames s .. s+T-1; the current frame is index T-1
      future     (B, H, D_v) float16  features of frames s+T .. s+T+H-1 (hallucination targets)
      text       (B, D_t)    float16  instruction feature
      past       (B, T, 2)   float32  past positions [x, z] in the current frame, step units, + noise
      waypoints  (B, H, 2)   float32  GT future positions [x, z] in the current frame, step units
      arrived    (B,)        float32  1 = the goal is reached in this sample
      goal       (B, 2)      float32  goal-frame position [x, z] in the current frame, metres
      step_scale (B,)        float32  metres per step unit (clamped at min_step_scale)
      weight     (B,)        float32  1 = real sample, 0 = padding
      index      (B,)        int64    store goal index (training) / eval-tuple index; -1 = padding
      image      (B, S, S, 3) uint8   RGB pixels of the current frame (s + T - 1, the frame of
                                      obs[:, -1]), S = 224 by default; None unless the pipeline was
                                      asked for pixels (only the film_image policy reads them)

    Features stay float16 on the host; the model casts. Pixels stay uint8; the model normalises.
    ``image=None`` is an empty pytree, so jit and sharding treat it as absent.
    """

    obs: Any
    future: Any
    text: Any
    past: Any
    waypoints: Any
    arrived: Any
    goal: Any
    step_scale: Any
    weight: Any
    index: Any
    image: Any = None

    @property
    def size(self) -> int:
        return int(self.weight.shape[0])


# Fields that build_sample produces per sample; weight and index are added by the pipeline.
SAMPLE_FIELDS = ("obs", "future", "text", "past", "waypoints", "arrived", "goal", "step_scale")


def stack_samples(samples: list[dict[str, np.ndarray]], index: np.ndarray,
                  weight: np.ndarray | None = None) -> Batch:
    """Stack per-sample dicts (``sampling.build_sample`` outputs) into a Batch; an ``"image"``
    entry, present in every sample or in none, becomes ``Batch.image``."""
    fields = {k: np.stack([s[k] for s in samples]) for k in SAMPLE_FIELDS}
    n = len(samples)
    w = np.ones(n, np.float32) if weight is None else np.asarray(weight, np.float32)
    with_image = sum("image" in s for s in samples)
    if with_image not in (0, n):
        raise ValueError(f"stack_samples: {with_image} of {n} samples carry an image (all or none)")
    image = np.stack([s["image"] for s in samples]) if with_image else None
    return Batch(**fields, weight=w, index=np.asarray(index, np.int64), image=image)
