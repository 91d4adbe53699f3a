"""Mixed precision: the bfloat16 dense layer's custom VJP, the float32 path left as it was, a
bfloat16 train step that keeps float32 params, optimizer state and loss, and the config key."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_golden import TINY, golden_batch

from urbannav_jax import config as config_lib
from urbannav_jax.models import layers
from urbannav_jax.training import loop, optim


def _operands(m=48, k=96, n=80, seed=0):
    r = np.random.default_rng(seed)
    x = jnp.asarray(r.normal(size=(m, k)), jnp.float32)
    kernel = jnp.asarray(r.normal(size=(k, n)) / np.sqrt(k), jnp.float32)
    bias = jnp.asarray(r.normal(size=(n,)), jnp.float32)
    cot = jnp.asarray(r.normal(size=(m, n)), jnp.float32)
    return x, kernel, bias, cot


def _plain_dense(x, kernel, bias, dtype):
    """The dense layer as autodiff sees it without the custom VJP."""
    y = jnp.matmul(x.astype(dtype), kernel.astype(dtype), preferred_element_type=jnp.float32)
    return (y + bias.astype(jnp.float32).reshape((1,) * (y.ndim - 1) + (-1,))).astype(dtype)


def _grads(fn, x, kernel, bias, cot):
    loss = lambda x, k, b: jnp.sum(fn(x, k, b).astype(jnp.float32) * cot)  # noqa: E731
    return jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(x, kernel, bias)


def _rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return np.linalg.norm(a - b) / np.linalg.norm(b)


def test_bf16_dense_gradients_equal_the_plain_bf16_dense():
    x, kernel, bias, cot = _operands()
    ours = _grads(lambda x, k, b: layers.dense(x, k, b, jnp.bfloat16), x, kernel, bias, cot)
    plain = _grads(lambda x, k, b: _plain_dense(x, k, b, jnp.bfloat16), x, kernel, bias, cot)
    exact = _grads(lambda x, k, b: _plain_dense(x, k, b, jnp.float32), x, kernel, bias, cot)
    for name, a, b, e in zip(("x", "kernel", "bias"), ours, plain, exact):
        assert a.dtype == b.dtype == jnp.float32, name  # gradients reach float32 params as float32
        assert _rel_err(a, b) < 1e-2, name  # bf16 has 8 mantissa bits: ~4e-3 per rounding
        assert _rel_err(a, e) < 2e-2, name
    y = jax.jit(lambda x: layers.dense(x, kernel, bias, jnp.bfloat16))(x)
    assert y.dtype == jnp.bfloat16
    np.testing.assert_array_equal(np.asarray(y, np.float32),
                                  np.asarray(_plain_dense(x, kernel, bias, jnp.bfloat16), np.float32))


def test_bf16_dense_on_token_tensors_keeps_the_shape_and_gradients():
    x, kernel, bias, _ = _operands(m=4 * 9)
    x3 = x.reshape(4, 9, -1)
    cot = jnp.asarray(np.random.default_rng(1).normal(size=(4, 9, kernel.shape[1])), jnp.float32)
    f = lambda fn: jax.grad(lambda x: jnp.sum(fn(x).astype(jnp.float32) * cot))(x3)  # noqa: E731
    ours = f(lambda x: layers.dense(x, kernel, bias, jnp.bfloat16))
    plain = f(lambda x: _plain_dense(x, kernel, bias, jnp.bfloat16))
    assert ours.shape == x3.shape and _rel_err(ours, plain) < 1e-2


def test_bf16_backward_reads_physically_transposed_operands():
    x, kernel, bias, cot = _operands()
    jaxpr = jax.make_jaxpr(jax.grad(lambda k: jnp.sum(layers.dense(x, k, bias, jnp.bfloat16).astype(jnp.float32)
                                                        * cot)))(kernel)
    assert str(jaxpr).count("optimization_barrier") == 2  # x.T and kernel.T, each copied once


def test_physical_transpose_is_the_transpose():
    m = jnp.arange(12.0).reshape(3, 4)
    np.testing.assert_array_equal(layers.physical_transpose(m), m.T)


def test_f32_dense_is_the_plain_matmul_bit_for_bit():
    x, kernel, bias, cot = _operands()
    y = jax.jit(lambda x, k, b: layers.dense(x, k, b, jnp.float32))(x, kernel, bias)
    np.testing.assert_array_equal(y, jax.jit(lambda x, k, b: _plain_dense(x, k, b, jnp.float32))(x, kernel, bias))
    ours = _grads(lambda x, k, b: layers.dense(x, k, b, jnp.float32), x, kernel, bias, cot)
    plain = _grads(lambda x, k, b: _plain_dense(x, k, b, jnp.float32), x, kernel, bias, cot)
    for a, b in zip(ours, plain):
        np.testing.assert_array_equal(a, b)
    jaxpr = jax.make_jaxpr(jax.grad(lambda k: jnp.sum(layers.dense(x, k, bias, jnp.float32))))(kernel)
    assert "optimization_barrier" not in str(jaxpr) and "custom_vjp" not in str(jaxpr)


# ----------------------------------------------------------------------------- the train step


def _one_step(precision):
    cfg = config_lib.load_config(None, TINY + [f"train.precision={precision}"])
    tx = optim.make_optimizer(cfg.optim, 100)
    batch = golden_batch()
    with loop.one_off_setup():
        state = loop.create_train_state(jax.random.key(0), batch, cfg.model, tx)
        key = jax.random.key(1)
    step = jax.jit(functools.partial(loop.train_step, cfg=cfg, tx=tx))
    new_state, metrics = step(state, jax.device_put(batch), key)
    return cfg, new_state, jax.device_get(metrics)


def test_bf16_train_step_keeps_float32_params_state_and_loss():
    cfg, state, metrics = _one_step("bf16")
    assert cfg.model.dtype == "bfloat16"
    for name, v in metrics.items():
        assert v.dtype == np.float32 and np.isfinite(v), name
    for tree in (state.params, state.opt_state, state.batch_stats):
        for leaf in jax.tree.leaves(tree):
            assert leaf.dtype in (jnp.float32, jnp.int32), leaf.dtype  # int32: the optimizer's step count
    _, _, reference = _one_step("f32")
    for name in ("loss", "reg", "arr", "grad_norm"):  # the same step up to bfloat16 rounding
        assert float(metrics[name]) == pytest.approx(float(reference[name]), rel=5e-2), name


# ----------------------------------------------------------------------------- the config key


def test_precision_sets_the_compute_dtype_and_back():
    assert config_lib.load_config(None, ["train.precision=bf16"]).model.dtype == "bfloat16"
    assert config_lib.load_config(None, ["model.dtype=bfloat16"]).train.precision == "bf16"
    default = config_lib.load_config(None, [])
    assert (default.train.precision, default.model.dtype) == ("f32", "float32")
    saved = config_lib.from_dict(config_lib.to_dict(config_lib.load_config(None, ["train.precision=bf16"])))
    assert (saved.train.precision, saved.model.dtype) == ("bf16", "bfloat16")


@pytest.mark.parametrize("overrides", [["train.precision=bf16", "model.dtype=float32"],
                                       ["train.precision=f32", "model.dtype=bfloat16"]])
def test_contradicting_precision_and_dtype_is_one_clear_error(overrides):
    with pytest.raises(config_lib.ConfigError, match=r"train.precision=.* contradicts model.dtype"):
        config_lib.load_config(None, overrides)


def test_unknown_precision_is_rejected():
    with pytest.raises(config_lib.ConfigError, match="train.precision"):
        config_lib.load_config(None, ["train.precision=fp16"])
