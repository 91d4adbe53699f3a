"""model.waypoint_modes: several predicted paths, the best-scored one as the prediction, trained
winner-takes-all with a cross-entropy on the scores; one mode is the policy as it was."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_losses import make_case
from test_policy import SMALL, make_batch

from urbannav_jax.config import ConfigError, LossConfig, load_config
from urbannav_jax.models import policy
from urbannav_jax.training import losses

K3 = dataclasses.replace(SMALL, waypoint_modes=3)


def test_three_modes_predict_three_paths_and_return_the_best_scored():
    batch = make_batch()
    one = policy.init(jax.random.key(0), batch, SMALL)
    three = policy.init(jax.random.key(0), batch, K3)
    decoder_out = one["params"]["waypoint_head"]["kernel"].shape[0]
    pred = batch.waypoints.shape[1]
    extra = policy.count_params(three["params"]) - policy.count_params(one["params"])
    assert extra == 2 * (decoder_out * pred * 2 + pred * 2) + decoder_out * 3 + 3  # two more paths, the scores
    assert policy.apply(one, batch, SMALL, train=False).modes is None
    out = policy.apply(three, batch, K3, train=False)
    b = batch.obs.shape[0]
    assert out.modes.shape == (b, 3, pred, 2) and out.mode_logits.shape == (b, 3)
    best = np.argmax(np.asarray(out.mode_logits), axis=-1)
    np.testing.assert_array_equal(np.asarray(out.waypoints), np.asarray(out.modes)[np.arange(b), best])
    # the export boundary reads the horizon off the head's width
    again = policy.forward(three, batch.obs, batch.text, batch.past, K3, train=False)
    np.testing.assert_array_equal(np.asarray(again.waypoints), np.asarray(out.waypoints))


def test_the_path_nearest_the_truth_is_scored_and_the_scores_learn_it():
    outputs, batch = make_case(b=2)
    gt = np.asarray(batch.waypoints)
    off = np.ones_like(gt)
    modes = np.stack([gt + 2 * off, gt + 0.1 * off, gt - 3 * off], axis=1).astype(np.float32)  # mode 1 nearest
    logits = np.array([[5.0, 0.0, 0.0], [0.0, 0.0, 0.0]], np.float32)
    outputs = outputs._replace(waypoints=jnp.asarray(modes[:, 0]), modes=jnp.asarray(modes),
                               mode_logits=jnp.asarray(logits))
    cfg = LossConfig()  # l1
    terms = losses.loss_terms(outputs, batch, cfg)
    np.testing.assert_allclose(float(terms["reg"]), 0.1, rtol=1e-5)  # mode 1's error, not mode 0's (2.0)
    ce = [-jax.nn.log_softmax(jnp.asarray(row))[1] for row in logits]
    np.testing.assert_allclose(float(terms["mode"]), float(np.mean(ce)), rtol=1e-5)

    def total(m):
        return losses.compute_losses(outputs._replace(modes=m), batch, cfg)[0]

    g = np.asarray(jax.grad(total)(jnp.asarray(modes)))
    assert np.abs(g[:, 1]).sum() > 0 and np.abs(g[:, [0, 2]]).sum() == 0  # only the winner is regressed
    assert "mode" not in losses.loss_terms(make_case()[0], make_case()[1], cfg)


def test_waypoint_modes_are_checked():
    with pytest.raises(ConfigError, match="model.waypoint_modes"):
        load_config(overrides=["model.waypoint_modes=0"])
    with pytest.raises(ConfigError, match="model.waypoint_modes=3"):
        load_config(overrides=["model.waypoint_modes=3", "model.policy=vint_clip"])
