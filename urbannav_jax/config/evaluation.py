"""How a trained model is scored (``eval``)."""

from __future__ import annotations

import typing
from dataclasses import dataclass
from typing import Literal

from urbannav_jax.config.fields import POSITIVE, knob

# The reference methods the main job scores beside the policy.
Baseline = Literal["constant_velocity"]
BASELINES: tuple[str, ...] = typing.get_args(Baseline)


@dataclass(frozen=True)
class EvalConfig:
    """How a trained model is scored; every key is resumable (scoring never changes the params)."""

    # which metrics fill the tables: "exact" (per sample) or "official" (the authors' per-batch mean)
    mode: Literal["exact", "official"] = knob("exact", resumable=True)
    batch_size: int = knob(256, POSITIVE, resumable=True)
    # the authors' test loader: batch 16, drop_last
    official_batch_size: int = knob(16, POSITIVE, resumable=True)
    # evaluation tuples drawn per (trajectory, goal)
    samples_per_goal: int = knob(1, POSITIVE, resumable=True)
    baselines: tuple[Baseline, ...] = knob(("constant_velocity",), resumable=True)
