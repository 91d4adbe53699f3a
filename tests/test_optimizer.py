"""The fused AdamW (optim.fused_adamw) against the optax composition it replaces (optim.reference_adamw)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from urbannav_jax.training import optim

SCHEDULE = optax.warmup_cosine_decay_schedule(0.0, 1e-2, warmup_steps=3, decay_steps=40, end_value=0.0)
HYPER = dict(b1=0.9, b2=0.999, eps=1e-8, weight_decay=1e-2)


def _params(seed=0):
    r = np.random.default_rng(seed)
    return {"dense": {"kernel": jnp.asarray(r.normal(size=(33, 17)), jnp.float32),
                      "bias": jnp.asarray(r.normal(size=(17,)), jnp.float32)},
            "scale": jnp.asarray(r.normal(size=(5, 2, 3)), jnp.float32)}


def _run(tx, steps, grad_scale, seed=1):
    """``steps`` jitted updates with seeded gradients; -> (params, state, per-step lr)."""
    r = np.random.default_rng(seed)
    params = _params()
    state = tx.init(params)

    @jax.jit
    def step(p, s, g):
        u, s = tx.update(g, s, p)
        return optax.apply_updates(p, u), s

    rates = []
    for t in range(steps):
        scale = grad_scale(t)
        grads = jax.tree.map(lambda x, s=scale: jnp.asarray(r.normal(size=x.shape) * s, jnp.float32), params)
        params, state = step(params, state, grads)
        rates.append(float(optim.applied_learning_rate(state)))
    return params, state, rates


def test_unclipped_update_is_bit_identical_to_optax():
    ref = _run(optim.reference_adamw(SCHEDULE, **HYPER), 12, lambda t: 1.0)
    fused = _run(optim.fused_adamw(SCHEDULE, **HYPER), 12, lambda t: 1.0)
    assert jax.tree.structure(ref[1]) == jax.tree.structure(fused[1])
    for a, b in zip(jax.tree.leaves(ref[:2]), jax.tree.leaves(fused[:2])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert ref[2] == fused[2] and fused[2][0] == 0.0 and fused[2][3] == pytest.approx(1e-2)


def test_clip_matches_optax_within_one_rounding_and_exactly_when_inactive():
    clip = dict(HYPER, clip_norm=1.0)
    # gradients of norm ~20 on even steps (clipped) and ~0.05 on odd ones (not)
    scale = lambda t: 2.0 if t % 2 == 0 else 0.005  # noqa: E731
    ref = _run(optim.reference_adamw(SCHEDULE, **clip), 10, scale)
    fused = _run(optim.fused_adamw(SCHEDULE, **clip), 10, scale)
    assert jax.tree.structure(ref[1]) == jax.tree.structure(fused[1])
    for a, b in zip(jax.tree.leaves(ref[:2]), jax.tree.leaves(fused[:2])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6, atol=1e-9)
    # A clip that never triggers scales by exactly 1.0; the extra multiply may still change which
    # products XLA contracts into FMAs, so the params agree to a rounding (measured: 6 of 561 by 1 ulp).
    never = dict(HYPER, clip_norm=1e6)
    plain = _run(optim.reference_adamw(SCHEDULE, **HYPER), 6, lambda t: 1.0)
    unclipped = _run(optim.fused_adamw(SCHEDULE, **never), 6, lambda t: 1.0)
    for a, b in zip(jax.tree.leaves(plain[0]), jax.tree.leaves(unclipped[0])):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=4e-7, atol=1e-9)


def test_clip_bounds_the_step_as_clipping_should():
    """With a huge gradient the first Adam step is lr * sign(g) whatever the clip; the clip shows in
    the moments: mu after one step is (1 - b1) * g * clip / |g|, so its global norm is (1 - b1) * clip."""
    tx = optim.fused_adamw(lambda c: 1e-3, **dict(HYPER, clip_norm=0.5))
    params = _params()
    grads = jax.tree.map(lambda x: jnp.full_like(x, 100.0), params)
    _, state = tx.update(grads, tx.init(params), params)
    mu = state[1].inner_state[0].mu
    assert float(optax.tree.norm(mu)) == pytest.approx(0.1 * 0.5, rel=1e-5)


def test_make_optimizer_is_the_fused_one_with_the_configs_clip():
    from urbannav_jax import config as config_lib

    cfg = config_lib.load_config(None, ["optim.grad_clip=1.0", "optim.lr=1e-3"]).optim
    tx = optim.make_optimizer(cfg, 100)
    ref = optim.reference_adamw(optim.learning_rate_schedule(cfg, 100), b1=cfg.b1, b2=cfg.b2, eps=1e-8,
                                weight_decay=cfg.weight_decay, clip_norm=cfg.grad_clip)
    params = _params()
    assert jax.tree.structure(tx.init(params)) == jax.tree.structure(ref.init(params))
    grads = jax.tree.map(jnp.ones_like, params)
    u_fused, _ = tx.update(grads, tx.init(params), params)
    u_ref, _ = ref.update(grads, ref.init(params), params)
    for a, b in zip(jax.tree.leaves(u_fused), jax.tree.leaves(u_ref)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-6)
    with pytest.raises(ValueError, match="needs the params"):
        tx.update(grads, tx.init(params))
