"""The training losses (docs/REFERENCE.md, 'Losses'), each a ``Batch.weight``-weighted mean over samples.

Every term is first reduced per sample (mean over its own elements), then averaged over the
batch with the sample weights, so padding rows (weight 0) contribute nothing and, with all
weights 1, each term equals the authors' plain mean over every element (their
``compute_loss`` in utils/urbannav_trainer.py): every sample has the same element count.

Terms (names are the keys of the returned dict):
  reg      waypoint regression: mean |p - w| ("l1", the code) or mean (p - w)^2 ("l2", the paper)
  ori      1 - mean cos(p_f, w_f) over the horizon, cos = dot / (|p||w| + 1e-8) (the code)
  arr      binary cross-entropy of the arrival logit
  hall     feature hallucination vs ``Batch.future``: MSE (the code) or L1 (the paper), only
           when the model hallucinates
  heading  1 - mean cos(orientation_f, w_f - w_{f-1}) with w_0 the origin (the current pose),
           only when the model has an orientation head; this project's addition (weight
           ``w_heading``; 0 reproduces the authors' total)
  diffusion  NoMaD's noise-prediction MSE, only when the outputs carry the noise pair
           (model.policy=nomad_clip in train mode; weight ``w_diffusion``)
  goal     1 - cos(predicted goal direction, ``Batch.goal``), averaged over the samples whose goal
           is in the current view (``goal_in_view``), only with ``model.goal_head`` (weight
           ``w_goal``); this project's addition
  mode     with ``model.waypoint_modes`` > 1 (several predicted paths): reg and ori score the
           path nearest the truth (by the reg error; winner-takes-all), and this cross-entropy
           trains the path scores to pick it (weight ``w_mode``); this project's addition
  total    the weighted sum
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import optax

from urbannav_jax.config import LossConfig
from urbannav_jax.data.sampling import GOAL_VIEW_DEG, GOAL_VIEW_M

COS_EPS = 1e-8


def _weighted_mean(per_sample_B: jax.Array, weight_B: jax.Array) -> jax.Array:
    # Padding rows are dropped by value, so even a non-finite padding row cannot leak into the
    # sum; an all-padding batch gives 0 for every term, not NaN.
    kept = jnp.where(weight_B > 0, per_sample_B * weight_B, 0.0)
    return jnp.sum(kept) / jnp.maximum(jnp.sum(weight_B), 1e-12)


def _norm(x: jax.Array) -> jax.Array:
    """|x| over the last axis with torch's zero gradient at 0 (jnp.linalg.norm's is NaN there)."""
    sq = jnp.sum(x * x, axis=-1)
    positive = sq > 0
    return jnp.where(positive, jnp.sqrt(jnp.where(positive, sq, 1.0)), 0.0)


def _mean_cos(a_BxPx2: jax.Array, b_BxPx2: jax.Array) -> jax.Array:
    """Per-sample mean over the horizon of the code's cosine, (B,)."""
    dot = jnp.sum(a_BxPx2 * b_BxPx2, axis=-1)
    norms = _norm(a_BxPx2) * _norm(b_BxPx2)
    return jnp.mean(dot / (norms + COS_EPS), axis=-1)


def _per_sample(err: jax.Array) -> jax.Array:
    return jnp.mean(err.reshape(err.shape[0], -1), axis=-1)


def motion_headings(waypoints_BxPx2: jax.Array) -> jax.Array:
    """w_f - w_{f-1} with w_0 = 0: the displacement of every future step, (B, P, 2)."""
    previous = jnp.concatenate([jnp.zeros_like(waypoints_BxPx2[:, :1]), waypoints_BxPx2[:, :-1]], axis=1)
    return waypoints_BxPx2 - previous


def loss_terms(outputs: Any, batch: Any, cfg: LossConfig) -> dict[str, jax.Array]:
    """The unweighted terms present for these outputs (float32 scalars)."""
    if cfg.reg_form not in ("l1", "l2"):
        raise ValueError(f"loss.reg_form: expected 'l1' or 'l2', got {cfg.reg_form!r}")
    if cfg.hall_form not in ("mse", "l1"):
        raise ValueError(f"loss.hall_form: expected 'mse' or 'l1', got {cfg.hall_form!r}")
    weight = jnp.asarray(batch.weight, jnp.float32)
    pred = outputs.waypoints.astype(jnp.float32)
    gt = jnp.asarray(batch.waypoints, jnp.float32)
    if pred.shape != gt.shape:
        raise ValueError(f"Batch.waypoints: expected shape {pred.shape} (the predictions), got {gt.shape}")

    def reg_error(d: jax.Array) -> jax.Array:
        return jnp.abs(d) if cfg.reg_form == "l1" else d * d

    modes = getattr(outputs, "modes", None)
    mode_term = {}
    if modes is not None:  # winner-takes-all: score the path nearest the truth, teach the scores which
        errors_BxK = jnp.mean(reg_error(modes - gt[:, None]), axis=(-2, -1))
        nearest = jnp.argmin(errors_BxK, axis=-1)
        pred = jnp.take_along_axis(modes, nearest[:, None, None, None], axis=1)[:, 0]
        mode_term["mode"] = _weighted_mean(optax.softmax_cross_entropy_with_integer_labels(
            outputs.mode_logits.astype(jnp.float32), nearest), weight)
    diff = pred - gt
    terms = {
        "reg": _weighted_mean(_per_sample(reg_error(diff)), weight),
        "ori": _weighted_mean(1.0 - _mean_cos(pred, gt), weight),
        "arr": _weighted_mean(optax.sigmoid_binary_cross_entropy(
            outputs.arrival_logit.astype(jnp.float32), jnp.asarray(batch.arrived, jnp.float32)), weight),
    }
    if outputs.features is not None:
        fdiff = outputs.features.astype(jnp.float32) - jnp.asarray(batch.future, jnp.float32)
        err = fdiff * fdiff if cfg.hall_form == "mse" else jnp.abs(fdiff)
        terms["hall"] = _weighted_mean(_per_sample(err), weight)
    if outputs.orientation is not None:
        headings = motion_headings(gt)
        terms["heading"] = _weighted_mean(1.0 - _mean_cos(outputs.orientation.astype(jnp.float32), headings), weight)
    if getattr(outputs, "goal", None) is not None:
        goal = jnp.asarray(batch.goal, jnp.float32)
        cos = jnp.sum(outputs.goal * goal, -1) / (_norm(outputs.goal) * _norm(goal) + COS_EPS)
        terms["goal"] = _weighted_mean(1.0 - cos, weight * goal_in_view(goal))
    terms.update(mode_term)
    if getattr(outputs, "noise_pred", None) is not None:  # nomad_clip in train mode (models/nomad.py)
        ndiff = outputs.noise_pred.astype(jnp.float32) - outputs.noise_target.astype(jnp.float32)
        terms["diffusion"] = _weighted_mean(_per_sample(ndiff * ndiff), weight)
    return terms


def goal_in_view(goal_Bx2: jax.Array) -> jax.Array:
    """(B,) 1.0 where the goal [x, z] (metres, current frame) is ahead, within GOAL_VIEW_DEG of the
    view axis and GOAL_VIEW_M: only there can the frame show which way it lies."""
    x, z = goal_Bx2[:, 0], goal_Bx2[:, 1]
    bearing_ok = jnp.abs(x) <= z * jnp.tan(jnp.deg2rad(GOAL_VIEW_DEG))
    return ((z > 0.5) & bearing_ok & (x * x + z * z <= GOAL_VIEW_M ** 2)).astype(jnp.float32)


def loss_weights(cfg: LossConfig) -> dict[str, float]:
    return {"reg": cfg.w_reg, "ori": cfg.w_ori, "arr": cfg.w_arr, "hall": cfg.w_hall, "heading": cfg.w_heading,
            "diffusion": cfg.w_diffusion, "goal": cfg.w_goal, "mode": cfg.w_mode}


def compute_losses(outputs: Any, batch: Any, cfg: LossConfig,
                   weights: Mapping[str, jax.Array | float] | None = None) -> tuple[jax.Array, dict[str, jax.Array]]:
    """(total, {term: value, ..., "total": total}).

    ``weights`` overrides some of ``cfg``'s term weights with (possibly traced) scalars, so a
    loss-weight sweep can ``vmap`` over them: ``weights={"ori": w_ori_K}`` under ``vmap``.
    """
    w = loss_weights(cfg)
    if weights is not None:
        unknown = set(weights) - set(w)
        if unknown:
            raise ValueError(f"loss weights: unknown terms {sorted(unknown)}; expected some of {sorted(w)}")
        w.update(weights)
    terms = loss_terms(outputs, batch, cfg)
    total = sum(jnp.asarray(w[name], jnp.float32) * value for name, value in terms.items())
    return total, {**terms, "total": total}
