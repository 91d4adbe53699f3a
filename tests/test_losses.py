"""The losses (docs/REFERENCE.md, "Losses") against the authors' formulas written out in NumPy, masking, and sweeps."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbannav_jax.config import LossConfig
from urbannav_jax.data.batch import Batch
from urbannav_jax.models.policy import Outputs
from urbannav_jax.training import losses

B, P, D = 6, 8, 5


def make_case(seed: int = 0, b: int = B):
    r = np.random.default_rng(seed)
    batch = Batch(
        obs=np.zeros((b, 8, D), np.float16),
        future=r.normal(size=(b, P, D)).astype(np.float16),
        text=np.zeros((b, 4), np.float16),
        past=np.zeros((b, 8, 2), np.float32),
        waypoints=np.cumsum(r.normal(size=(b, P, 2)) + [1.0, 0.0], axis=1).astype(np.float32),
        arrived=(r.random(b) < 0.5).astype(np.float32),
        goal=np.zeros((b, 2), np.float32),
        step_scale=np.ones(b, np.float32),
        weight=np.ones(b, np.float32),
        index=np.arange(b, dtype=np.int64),
    )
    heading = r.normal(size=(b, P, 2))
    outputs = Outputs(
        waypoints=jnp.asarray(r.normal(size=(b, P, 2)) * 3, jnp.float32),
        orientation=jnp.asarray(heading / np.linalg.norm(heading, axis=-1, keepdims=True), jnp.float32),
        arrival_logit=jnp.asarray(r.normal(size=b) * 2, jnp.float32),
        features=jnp.asarray(r.normal(size=(b, P, D)), jnp.float32),
        batch_stats={},
    )
    return outputs, batch


def authors_terms(outputs: Outputs, batch: Batch) -> dict[str, float]:
    """utils/urbannav_trainer.py compute_loss, transcribed to NumPy (plain means over everything)."""
    pred, gt = np.asarray(outputs.waypoints, np.float64), batch.waypoints.astype(np.float64)
    logit, label = np.asarray(outputs.arrival_logit, np.float64), batch.arrived.astype(np.float64)
    p, g = pred.reshape(-1, 2), gt.reshape(-1, 2)
    cos = (p * g).sum(1) / (np.linalg.norm(p, axis=1) * np.linalg.norm(g, axis=1) + 1e-8)
    bce = np.maximum(logit, 0) - logit * label + np.log1p(np.exp(-np.abs(logit)))
    feat = np.asarray(outputs.features, np.float64) - batch.future.astype(np.float64)
    return {"reg": np.abs(pred - gt).mean(), "ori": 1 - cos.mean(), "arr": bce.mean(), "hall": (feat ** 2).mean()}


def test_unit_weights_reproduce_the_authors_formulas_and_total():
    outputs, batch = make_case()
    cfg = LossConfig(w_heading=0.0)  # the authors' loss exactly
    total, terms = losses.compute_losses(outputs, batch, cfg)
    ref = authors_terms(outputs, batch)
    for name, value in ref.items():
        np.testing.assert_allclose(float(terms[name]), value, rtol=1e-5, err_msg=name)
    authors_total = ref["reg"] + 1.0 * ref["arr"] + 5.0 * ref["ori"] + 0.1 * ref["hall"]  # their train_epoch
    np.testing.assert_allclose(float(total), authors_total, rtol=1e-5)
    assert float(terms["total"]) == float(total)


def test_paper_forms_l2_regression_and_l1_hallucination():
    outputs, batch = make_case(1)
    _, terms = losses.compute_losses(outputs, batch, LossConfig(reg_form="l2", hall_form="l1"))
    diff = np.asarray(outputs.waypoints) - batch.waypoints
    fdiff = np.asarray(outputs.features) - batch.future.astype(np.float32)
    np.testing.assert_allclose(float(terms["reg"]), (diff ** 2).mean(), rtol=1e-5)
    np.testing.assert_allclose(float(terms["hall"]), np.abs(fdiff).mean(), rtol=1e-5)


def test_heading_term_against_numpy_and_zero_for_the_true_headings():
    outputs, batch = make_case(2)
    w = batch.waypoints.astype(np.float64)
    motion = np.diff(np.concatenate([np.zeros((B, 1, 2)), w], axis=1), axis=1)  # w_f - w_{f-1}, w_0 = 0
    o = np.asarray(outputs.orientation, np.float64)
    cos = (o * motion).sum(-1) / (np.linalg.norm(o, axis=-1) * np.linalg.norm(motion, axis=-1) + 1e-8)
    _, terms = losses.compute_losses(outputs, batch, LossConfig())
    np.testing.assert_allclose(float(terms["heading"]), 1 - cos.mean(), rtol=1e-5)

    true = motion / np.linalg.norm(motion, axis=-1, keepdims=True)
    perfect_outputs = outputs._replace(orientation=jnp.asarray(true, jnp.float32))
    _, perfect = losses.compute_losses(perfect_outputs, batch, LossConfig())
    assert abs(float(perfect["heading"])) < 1e-6


def test_padding_rows_contribute_nothing():
    outputs, batch = make_case(3)
    real = 4
    weight = np.array([1, 1, 1, 1, 0, 0], np.float32)
    garbage = batch._replace(weight=weight, waypoints=batch.waypoints.copy(), future=batch.future.copy())
    garbage.waypoints[real:] = 1e6  # padding rows may hold anything, NaN included
    garbage.future[real:] = np.nan
    _, padded = losses.compute_losses(outputs, garbage, LossConfig())
    head = lambda tree: jax.tree.map(lambda x: x[:real], tree)  # noqa: E731
    _, alone = losses.compute_losses(head(outputs), head(batch), LossConfig())
    for name in alone:
        np.testing.assert_allclose(float(padded[name]), float(alone[name]), rtol=1e-5, err_msg=name)
    _, empty = losses.compute_losses(outputs, batch._replace(weight=np.zeros(B, np.float32)), LossConfig())
    assert {name: float(v) for name, v in empty.items()} == dict.fromkeys(alone, 0.0)  # not NaN


def test_fractional_weights_are_a_weighted_mean_of_per_sample_losses():
    outputs, batch = make_case(4)
    weight = np.array([0.5, 2.0, 1.0, 0.0, 1.5, 1.0], np.float32)
    _, terms = losses.compute_losses(outputs, batch._replace(weight=weight), LossConfig())
    per_sample_reg = np.abs(np.asarray(outputs.waypoints) - batch.waypoints).mean(axis=(1, 2))
    np.testing.assert_allclose(float(terms["reg"]), (per_sample_reg * weight).sum() / weight.sum(), rtol=1e-5)


def test_absent_heads_drop_their_terms():
    outputs, batch = make_case(5)
    _, terms = losses.compute_losses(outputs._replace(features=None, orientation=None), batch, LossConfig())
    assert set(terms) == {"reg", "ori", "arr", "total"}


def test_weight_overrides_vmap_for_a_sweep_and_gradients_stay_finite():
    outputs, batch = make_case(6)
    cfg = LossConfig()
    w_ori = jnp.array([0.0, 5.0, 10.0])
    totals = jax.vmap(lambda w: losses.compute_losses(outputs, batch, cfg, weights={"ori": w})[0])(w_ori)
    _, terms = losses.compute_losses(outputs, batch, cfg)
    base = float(terms["total"]) - 5.0 * float(terms["ori"])
    np.testing.assert_allclose(np.asarray(totals), base + np.asarray(w_ori) * float(terms["ori"]), rtol=1e-5)
    with pytest.raises(ValueError, match="unknown terms"):
        losses.compute_losses(outputs, batch, cfg, weights={"orientation": 1.0})

    # A zero prediction and a zero ground-truth step (a walker standing still) keep finite
    # gradients: torch's norm has gradient 0 at the origin, jnp.linalg.norm's is NaN.
    wp = outputs.waypoints.at[0, 0].set(0.0)
    still = batch._replace(waypoints=batch.waypoints.copy())
    still.waypoints[1, :2] = 0.0
    grads = jax.grad(lambda o: losses.compute_losses(o, still, cfg)[0])(outputs._replace(waypoints=wp))
    assert all(np.isfinite(np.asarray(g)).all() for g in jax.tree.leaves(grads))


def test_bad_config_and_mismatched_shapes_are_named():
    outputs, batch = make_case()
    with pytest.raises(ValueError, match="loss.reg_form"):
        losses.compute_losses(outputs, batch, dataclasses.replace(LossConfig(), reg_form="huber"))
    with pytest.raises(ValueError, match="Batch.waypoints"):
        losses.compute_losses(outputs, batch._replace(waypoints=batch.waypoints[:, :4]), LossConfig())
