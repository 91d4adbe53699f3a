"""model.goal_head and loss.w_goal: the head exists only when asked, and its loss scores the goal
direction on in-view goals only."""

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


def test_goal_head_is_off_by_default_and_adds_one_linear_layer():
    batch = make_batch()
    plain = policy.init(jax.random.key(0), batch, SMALL)
    with_goal = policy.init(jax.random.key(0), batch, dataclasses.replace(SMALL, goal_head=True))
    assert "goal_head" not in plain["params"]
    extra = policy.count_params(with_goal["params"]) - policy.count_params(plain["params"])
    assert extra == SMALL.attn_dim * 2 + 2  # film: on the modulated current-frame token
    assert policy.apply(plain, batch, SMALL, train=False).goal is None
    out = policy.apply(with_goal, batch, dataclasses.replace(SMALL, goal_head=True), train=False)
    assert out.goal.shape == (batch.obs.shape[0], 2) and out.goal.dtype == jnp.float32


def test_goal_in_view_is_the_camera_cone():
    goal = jnp.array([[0.0, 10.0], [10.0, 10.0], [20.0, 10.0], [0.0, -5.0], [0.0, 70.0], [-17.0, 10.0]])
    # ahead; 45 deg; 63 deg (outside 60); behind; beyond 60 m; -59.5 deg
    np.testing.assert_array_equal(losses.goal_in_view(goal), [1, 1, 0, 0, 0, 1])


def test_goal_loss_is_one_minus_cosine_over_in_view_goals_only():
    outputs, batch = make_case(b=4)
    batch = batch._replace(goal=np.array([[0.0, 10.0], [10.0, 10.0], [0.0, -5.0], [-5.0, 5.0]], np.float32))
    pred = np.array([[0.0, 3.0], [1.0, 0.0], [0.0, 1.0], [1.0, 1.0]], np.float32)
    outputs = outputs._replace(goal=jnp.asarray(pred))
    terms = losses.loss_terms(outputs, batch, LossConfig())
    # rows 0, 1, 3 in view (cos 1, 1/sqrt2, 0); row 2 behind the camera is left out
    np.testing.assert_allclose(float(terms["goal"]), np.mean([0.0, 1 - 1 / np.sqrt(2), 1.0]), rtol=1e-5)
    total, parts = losses.compute_losses(outputs, batch, dataclasses.replace(LossConfig(), w_goal=2.0))
    without = sum(LossConfig().__getattribute__(f"w_{k}") * v for k, v in parts.items() if k not in ("total", "goal"))
    np.testing.assert_allclose(float(total), float(without + 2.0 * terms["goal"]), rtol=1e-5)


def test_no_goal_term_without_the_head():
    outputs, batch = make_case()
    assert "goal" not in losses.loss_terms(outputs, batch, LossConfig())


def _film_rows(cfg, variables, batch):
    """The FiLM blocks' output, captured: (B, A) or (B, T, A)."""
    module = policy.make_module(cfg, batch.obs.shape[-1], batch.text.shape[-1], batch.obs.shape[1],
                                batch.waypoints.shape[1])
    _, state = module.apply(variables, jnp.asarray(batch.obs), jnp.asarray(batch.text), jnp.asarray(batch.past),
                            train=False, capture_intermediates=lambda m, _: m.name == "film",
                            mutable=["intermediates"])
    return np.asarray(state["intermediates"]["film"]["__call__"][0])


def test_film_context_modulates_every_frame_with_the_same_blocks():
    batch = make_batch()
    cfg = dataclasses.replace(SMALL, film_context=True)
    variables = policy.init(jax.random.key(0), batch, cfg)
    assert "vision_compress" not in variables["params"]  # one projection for all frames
    rows = _film_rows(cfg, variables, batch)
    b, t = batch.obs.shape[:2]
    assert rows.shape == (b, t, SMALL.attn_dim)
    # each frame's row depends on that frame and the text only: the current frame's blocks, per frame
    obs = np.array(batch.obs)
    obs[:, 0] += 1.0
    moved = _film_rows(cfg, variables, batch._replace(obs=obs))
    assert not np.allclose(moved[:, 0], rows[:, 0])
    np.testing.assert_allclose(moved[:, 1:], rows[:, 1:], rtol=1e-6, atol=1e-6)
    text = np.array(batch.text) + 1.0  # and every frame's row reads the text
    assert (~np.isclose(_film_rows(cfg, variables, batch._replace(text=text)), rows).all(-1)).all()
    # off (the authors' layout): only the current frame is modulated
    plain = policy.init(jax.random.key(0), batch, SMALL)
    assert _film_rows(SMALL, plain, batch).shape == (b, SMALL.attn_dim)
    out = policy.apply(variables, batch, cfg, train=False)
    assert out.waypoints.shape == policy.apply(plain, batch, SMALL, train=False).waypoints.shape


@pytest.mark.parametrize("overrides", [["model.fusion=mlp"], ["model.film=false"], ["model.policy=vint_clip"]])
def test_film_context_needs_the_film_fusion(overrides):
    with pytest.raises(ConfigError, match="model.film_context"):
        load_config(overrides=["model.film_context=true", *overrides])
