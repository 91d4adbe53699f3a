"""The policy (docs/REFERENCE.md, "Architecture"): every variant's shapes, the authors' parameter
counts, BatchNorm modes, jit / vmap / sharding, bfloat16, and parity with PyTorch's modules where
torch is installed. The film_image variant has its own file, tests/test_film_image.py."""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbannav_jax.config import ModelConfig
from urbannav_jax.data.batch import Batch
from urbannav_jax.models import layers, policy

SMALL = ModelConfig(attn_dim=32, num_layers=1, num_heads=2, ff_factor=2, decoder_dims=(64, 32))
D_V, D_T, C, P = 48, 24, 8, 8


def make_batch(seed: int = 0, b: int = 4, d_v: int = D_V, d_t: int = D_T, context: int = C, pred: int = P,
               shape_only: bool = False) -> Batch:
    """A Batch as the pipeline makes it: float16 features, float32 geometry."""
    r = np.random.default_rng(seed)
    arrays = dict(
        obs=r.normal(size=(b, context, d_v)).astype(np.float16),
        future=r.normal(size=(b, pred, d_v)).astype(np.float16),
        text=r.normal(size=(b, d_t)).astype(np.float16),
        past=np.cumsum(r.normal(size=(b, context, 2)), axis=1).astype(np.float32),
        waypoints=np.cumsum(r.normal(size=(b, pred, 2)) + [1.0, 0.0], axis=1).astype(np.float32),
        arrived=(r.random(b) < 0.5).astype(np.float32),
        goal=r.normal(size=(b, 2)).astype(np.float32),
        step_scale=np.ones(b, np.float32),
        weight=np.ones(b, np.float32),
        index=np.arange(b, dtype=np.int64),
    )
    if shape_only:
        arrays = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in arrays.items()}
    return Batch(**arrays)


def run(variables, batch, cfg, train=False, rng=None) -> policy.Outputs:
    # Eager on purpose: per-op compilations are shared by every variant and test, where one
    # jit per (variant, mode) costs a second or two of XLA time each on a 2-core CPU.
    return policy.apply(variables, batch, cfg, train=train, rng=rng)


@functools.cache
def _jitted_apply(cfg: ModelConfig, train: bool):
    return jax.jit(lambda v, b: policy.apply(v, b, cfg, train=train))


VARIANTS = {
    "film": SMALL,
    "film_off": dataclasses.replace(SMALL, film=False),
    "hallucination_off": dataclasses.replace(SMALL, hallucination=False),
    "film_pose_token": dataclasses.replace(SMALL, pose_token=True),
    "film_layer_norm": dataclasses.replace(SMALL, fusion_norm="layer"),
    "film_no_orientation": dataclasses.replace(SMALL, orientation_head=False),
    "mlp": dataclasses.replace(SMALL, fusion="mlp"),
    "cross_attention": dataclasses.replace(SMALL, fusion="cross_attention"),
    "cross_attention_pose_token": dataclasses.replace(SMALL, fusion="cross_attention", pose_token=True),
}


@pytest.mark.parametrize("name", list(VARIANTS))
def test_every_variant_runs_with_documented_shapes(name):
    cfg = VARIANTS[name]
    batch = make_batch()
    variables = policy.init(jax.random.key(0), batch, cfg)
    for train in (False, True):
        out = run(variables, batch, cfg, train=train)
        assert out.waypoints.shape == (4, P, 2) and out.waypoints.dtype == jnp.float32
        assert out.arrival_logit.shape == (4,) and out.arrival_logit.dtype == jnp.float32
        if cfg.orientation_head:
            assert out.orientation.shape == (4, P, 2)
        else:
            assert out.orientation is None
        if cfg.hallucination:
            assert out.features.shape == (4, P, D_V) and out.features.dtype == jnp.float32
        else:
            assert out.features is None
        assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(out))
    has_bn = cfg.fusion_norm == "batch"
    assert bool(variables["batch_stats"]) == has_bn
    params = variables["params"]
    assert ("film" in params) == (cfg.fusion == "film" and cfg.film)
    assert ("coord_compress" in params) == (cfg.fusion == "mlp" or cfg.pose_token)
    assert ("feature_proj" in params) == cfg.hallucination  # A=32 != D_v=48


# ----------------------------------------------------------------------------- parameter counts

OFFICIAL = ModelConfig()  # attn 1024, 4 layers, 8 heads, ff 4, num_freqs 6


def _official_params(cfg: ModelConfig):
    batch = make_batch(b=2, d_v=1024, d_t=512, shape_only=True)
    return jax.eval_shape(lambda k: policy.init(k, batch, cfg), jax.random.key(0))["params"]


def test_mlp_matches_the_authors_parameter_count_exactly():
    """UrbanNavMLP at the official dims: 63,245,329, component by component."""
    params = _official_params(dataclasses.replace(OFFICIAL, fusion="mlp", orientation_head=False))
    by_module = {k: policy.count_params(v) for k, v in params.items()}
    assert by_module == {
        "coord_compress": 214_016, "vision_compress": 1_049_600,
        "text_compress": 525_312, "text_compress_norm": 2_048,  # torch's Sequential(Linear, BN): 527,360
        "fusion": 8_403_968, "encoder": 4 * 12_596_224, "decoder": 2_664_928,
        "waypoint_head": 528, "arrival_head": 33,
    }
    assert policy.count_params(params) == 63_245_329
    with_head = _official_params(dataclasses.replace(OFFICIAL, fusion="mlp"))
    assert policy.count_params(with_head) == 63_245_329 + 528


def test_film_parameter_count_at_official_dims():
    """The paper's model: the mlp trunk without coord/vision_compress (A == D_v: earlier obs
    enter raw), a 9-token decoder, plus the feature-level FiLM (2 blocks)."""
    params = _official_params(OFFICIAL)
    a = 1024
    film = (512 * 4 * a + 4 * a) + 2 * (a * a + a)  # generator -> 2 x (gamma, beta); two block Linears
    expected = (527_360 + (1024 * a + a) + film + 8_403_968 + 4 * 12_596_224
                + (9 * a * 256 + 256) + 32_896 + 8_256 + 2_080 + 528 + 33 + 528)
    assert policy.count_params(params) == expected == 66_970_145


# ----------------------------------------------------------------------------- behaviour


def test_orientation_is_unit_norm():
    batch = make_batch()
    variables = policy.init(jax.random.key(1), batch, SMALL)
    norms = np.linalg.norm(np.asarray(run(variables, batch, SMALL).orientation), axis=-1)
    np.testing.assert_allclose(norms, 1.0, rtol=1e-5)


def test_batchnorm_updates_statistics_only_in_training():
    batch = make_batch()
    variables = policy.init(jax.random.key(0), batch, SMALL)
    evaluated = run(variables, batch, SMALL, train=False)
    assert jax.tree.all(jax.tree.map(lambda a, b: bool((a == b).all()), evaluated.batch_stats,
                                     variables["batch_stats"]))
    trained = run(variables, batch, SMALL, train=True)
    changed = jax.tree.leaves(jax.tree.map(lambda a, b: bool((a != b).any()), trained.batch_stats,
                                           variables["batch_stats"]))
    assert all(changed) and len(changed) == 6  # mean and var of text_compress_norm, norm1, norm2
    # Eval normalises with running statistics: a row's output does not depend on the other
    # rows. Training normalises with the batch's statistics: it does.
    others = make_batch(seed=5)
    mixed = jax.tree.map(lambda x, y: np.concatenate([x[:2], y[2:]]), batch, others)
    np.testing.assert_allclose(run(variables, mixed, SMALL).waypoints[:2], evaluated.waypoints[:2],
                               rtol=1e-5, atol=1e-6)
    assert not np.allclose(run(variables, mixed, SMALL, train=True).waypoints[:2], trained.waypoints[:2], atol=1e-4)


def test_init_and_apply_are_deterministic_and_dropout_uses_the_rng():
    batch = make_batch()
    a = policy.init(jax.random.key(3), batch, SMALL)
    b = policy.init(jax.random.key(3), batch, SMALL)
    assert jax.tree.all(jax.tree.map(lambda x, y: bool((x == y).all()), a, b))
    np.testing.assert_array_equal(run(a, batch, SMALL).waypoints, run(a, batch, SMALL).waypoints)

    cfg = dataclasses.replace(SMALL, dropout=0.3)
    k1, k2 = jax.random.key(10), jax.random.key(11)
    w1 = run(a, batch, cfg, train=True, rng=k1).waypoints
    np.testing.assert_array_equal(w1, run(a, batch, cfg, train=True, rng=k1).waypoints)
    assert not np.allclose(w1, run(a, batch, cfg, train=True, rng=k2).waypoints)
    with pytest.raises(ValueError, match="dropout"):
        policy.apply(a, batch, cfg, train=True)
    np.testing.assert_allclose(run(a, batch, cfg).waypoints, run(a, batch, SMALL).waypoints)  # eval: no dropout


def test_vmap_over_two_stacked_parameter_sets_matches_each_alone():
    batch = make_batch()
    members = [policy.init(jax.random.key(k), batch, SMALL) for k in (0, 1)]
    stacked = jax.tree.map(lambda *xs: jnp.stack(xs), *members)
    out = jax.jit(jax.vmap(lambda v: policy.apply(v, batch, SMALL, train=True)))(stacked)
    for i, v in enumerate(members):
        alone = _jitted_apply(SMALL, True)(v, batch)
        np.testing.assert_allclose(out.waypoints[i], alone.waypoints, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(out.batch_stats["fusion"]["norm2"]["mean"][i],
                                   alone.batch_stats["fusion"]["norm2"]["mean"], rtol=1e-5, atol=1e-6)
    assert not np.allclose(out.waypoints[0], out.waypoints[1])
    keys = jax.random.split(jax.random.key(0), 2)  # a sweep's members may also be made by vmap(init)
    vmapped_init = jax.eval_shape(jax.vmap(lambda k, b: policy.init(k, b, SMALL), in_axes=(0, None)), keys, batch)
    assert jax.tree.map(jnp.shape, vmapped_init) == jax.tree.map(jnp.shape, stacked)


def test_bfloat16_computes_in_bf16_and_returns_float32():
    batch = make_batch()
    cfg16 = dataclasses.replace(SMALL, dtype="bfloat16")
    variables = policy.init(jax.random.key(0), batch, cfg16)
    assert {x.dtype for x in jax.tree.leaves(variables)} == {jnp.dtype(jnp.float32)}
    out16 = run(variables, batch, cfg16, train=True)
    out32 = run(variables, batch, SMALL, train=True)
    for x in (out16.waypoints, out16.orientation, out16.arrival_logit, out16.features):
        assert x.dtype == jnp.float32
    assert not np.array_equal(out16.waypoints, out32.waypoints)  # really computed in bf16
    np.testing.assert_allclose(out16.waypoints, out32.waypoints, atol=0.1)
    hlo = jax.jit(lambda v, b: policy.apply(v, b, cfg16, train=False)).lower(variables, batch).as_text()
    assert "bf16" in hlo


@pytest.mark.parametrize("fusion", ["film", "mlp", "cross_attention"])
def test_the_instruction_changes_the_waypoints(fusion):
    cfg = dataclasses.replace(SMALL, fusion=fusion)
    batch = make_batch()
    other = batch._replace(text=make_batch(seed=9).text)
    variables = policy.init(jax.random.key(0), batch, cfg)
    for train in (False, True):
        a = run(variables, batch, cfg, train=train).waypoints
        b = run(variables, other, cfg, train=train).waypoints
        assert np.abs(np.asarray(a) - np.asarray(b)).max() > 1e-4


def test_hallucinated_features_are_the_obs_output_tokens_when_attn_dim_equals_d_v():
    """A == D_v: the authors' layout, no feature projection, features = encoder output tokens 1..P."""
    batch = make_batch(d_v=32)
    variables = policy.init(jax.random.key(0), batch, SMALL)
    assert "feature_proj" not in variables["params"] and "vision_compress" not in variables["params"]
    module = policy.make_module(SMALL, 32, D_T, C, P)
    outs, state = module.apply(variables, batch.obs, batch.text, batch.past, train=False,
                               capture_intermediates=lambda mdl, _: mdl.name == "encoder")
    encoded = state["intermediates"]["encoder"]["__call__"][0]
    np.testing.assert_array_equal(outs[3], encoded[:, 1:1 + P])


def test_bad_inputs_raise_errors_that_name_the_field():
    batch = make_batch()
    variables = policy.init(jax.random.key(0), batch, SMALL)
    with pytest.raises(ValueError, match="Batch.obs"):
        policy.apply(variables, batch._replace(obs=batch.obs[:, 0]), SMALL, train=False)
    with pytest.raises(ValueError, match="Batch.past"):
        policy.apply(variables, batch._replace(past=batch.past[:, :4]), SMALL, train=False)
    with pytest.raises(ValueError, match="do not fit"):  # features of another encoder width
        policy.apply(variables, make_batch(d_v=64), SMALL, train=False)
    with pytest.raises(ValueError, match="do not fit"):  # variables of another fusion
        policy.apply(variables, batch, dataclasses.replace(SMALL, fusion="mlp"), train=False)
    with pytest.raises(ValueError, match="batch of at least 2"):
        policy.apply(variables, jax.tree.map(lambda x: x[:1], batch), SMALL, train=True)


_SHARDED_SCRIPT = textwrap.dedent("""
    import os, sys, json
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    sys.path.insert(0, sys.argv[1]); sys.path.insert(0, os.path.dirname(sys.argv[2]))
    import jax, numpy as np
    from jax.sharding import AxisType, NamedSharding, PartitionSpec as P
    from test_policy import SMALL, make_batch
    from urbannav_jax.models import policy
    batch = make_batch(b=8)
    shapes = jax.eval_shape(lambda b: policy.init(jax.random.key(0), b, SMALL), batch)
    r = np.random.default_rng(0)  # numpy-filled weights: no init to compile in this process
    variables = jax.tree.map(lambda s: (r.normal(size=s.shape) * 0.2 + (s.ndim == 1)).astype(s.dtype), shapes)
    step = jax.jit(lambda v, b: policy.apply(v, b, SMALL, train=True))
    ref = step(variables, batch)
    result = {}
    for kind in ("auto", "explicit"):
        types = (AxisType.Auto,) if kind == "auto" else (AxisType.Explicit,)
        mesh = jax.make_mesh((2,), ("data",), axis_types=types)
        v = jax.device_put(variables, NamedSharding(mesh, P()))
        b = jax.device_put(batch, NamedSharding(mesh, P("data")))
        out = step(v, b)
        rel = lambda x, y: float(np.abs(np.asarray(x) - np.asarray(y)).max() / np.abs(np.asarray(y)).max())
        var = lambda o: o.batch_stats["fusion"]["norm1"]["var"]
        result[kind] = {"waypoints": rel(out.waypoints, ref.waypoints), "stats": rel(var(out), var(ref))}
    print(json.dumps(result))
""")


def test_batch_sharded_over_devices_gives_global_batchnorm_statistics():
    """On 2 fake CPU devices, a batch split over "data" gives the unsharded result: BatchNorm's
    statistics reduce over the global batch under jit, with Auto and Explicit mesh axes."""
    root = Path(__file__).resolve().parents[1]
    proc = subprocess.run([sys.executable, "-c", _SHARDED_SCRIPT, str(root), __file__],
                          capture_output=True, text=True, timeout=300,
                          env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    for kind, diffs in result.items():
        assert diffs["waypoints"] < 1e-5 and diffs["stats"] < 1e-5, (kind, diffs)


# ----------------------------------------------------------------------------- torch parity


def _torch_linear(linear, p):
    import torch
    linear.weight.data = torch.tensor(np.asarray(p["kernel"]).T.copy())
    linear.bias.data = torch.tensor(np.asarray(p["bias"]).copy())


def _torch_norm(norm, p, stats=None):
    import torch
    norm.weight.data = torch.tensor(np.asarray(p["scale"]).copy())
    norm.bias.data = torch.tensor(np.asarray(p["bias"]).copy())
    if stats is not None:
        norm.running_mean.data = torch.tensor(np.asarray(stats["mean"]).copy())
        norm.running_var.data = torch.tensor(np.asarray(stats["var"]).copy())


def test_mlp_fusion_equals_the_pytorch_reference_forward():
    """The mlp variant, built from torch.nn modules as the authors describe it (Linear+BN text,
    shared fusion MLP with BatchNorm1d over (B, C, L), polar coord token appended last,
    sinusoidal positions, norm_first GELU TransformerEncoder, 256-128-64-32 decoder), loaded
    with this model's weights, gives the same outputs in eval and in training mode."""
    torch = pytest.importorskip("torch")
    tnn = torch.nn
    cfg = dataclasses.replace(SMALL, fusion="mlp", num_layers=2)
    batch = make_batch()
    variables = policy.init(jax.random.key(4), batch, cfg)
    r = np.random.default_rng(0)  # non-trivial running statistics for the eval pass
    variables["batch_stats"] = jax.tree.map(lambda x: jnp.asarray(r.uniform(0.5, 1.5, x.shape), jnp.float32),
                                            variables["batch_stats"])
    p, s = variables["params"], variables["batch_stats"]
    a, ff = cfg.attn_dim, cfg.ff_factor

    text_lin, text_bn = tnn.Linear(D_T, a), tnn.BatchNorm1d(a)
    vision, coord = tnn.Linear(D_V, a), tnn.Linear(C * (2 + 4 * cfg.num_freqs), a)
    lin1, bn1, lin2, bn2 = tnn.Linear(a, ff * a), tnn.BatchNorm1d(ff * a), tnn.Linear(ff * a, a), tnn.BatchNorm1d(a)
    layer = tnn.TransformerEncoderLayer(a, cfg.num_heads, ff * a, dropout=0.0, activation="gelu",
                                        batch_first=True, norm_first=True)
    encoder = tnn.TransformerEncoder(layer, cfg.num_layers, enable_nested_tensor=False)
    dims = (C + 2) * a, *cfg.decoder_dims
    decoder = [tnn.Linear(i, o) for i, o in zip(dims[:-1], dims[1:])]
    wp_head, arr_head = tnn.Linear(dims[-1], 2 * P), tnn.Linear(dims[-1], 1)

    _torch_linear(text_lin, p["text_compress"])
    _torch_norm(text_bn, p["text_compress_norm"], s["text_compress_norm"])
    _torch_linear(vision, p["vision_compress"])
    _torch_linear(coord, p["coord_compress"])
    _torch_linear(lin1, p["fusion"]["linear1"])
    _torch_norm(bn1, p["fusion"]["norm1"], s["fusion"]["norm1"])
    _torch_linear(lin2, p["fusion"]["linear2"])
    _torch_norm(bn2, p["fusion"]["norm2"], s["fusion"]["norm2"])
    for i, tl in enumerate(encoder.layers):
        q = p["encoder"][f"layer_{i}"]
        tl.self_attn.in_proj_weight.data = torch.tensor(np.asarray(q["self_attn"]["in_proj_kernel"]).T.copy())
        tl.self_attn.in_proj_bias.data = torch.tensor(np.asarray(q["self_attn"]["in_proj_bias"]).copy())
        _torch_linear(tl.self_attn.out_proj, q["self_attn"]["out_proj"])
        _torch_linear(tl.linear1, q["linear1"])
        _torch_linear(tl.linear2, q["linear2"])
        _torch_norm(tl.norm1, q["norm1"])
        _torch_norm(tl.norm2, q["norm2"])
    for i, lin in enumerate(decoder):
        _torch_linear(lin, p["decoder"][f"linear_{i}"])
    _torch_linear(wp_head, p["waypoint_head"])
    _torch_linear(arr_head, p["arrival_head"])

    def torch_forward(train: bool):
        for m in (text_bn, bn1, bn2, encoder):
            m.train(train)
        text = torch.tensor(batch.text.astype(np.float32))
        obs = torch.tensor(batch.obs.astype(np.float32))
        past = torch.tensor(batch.past)
        x, y = past[..., 0:1], past[..., 1:2]
        rad, theta = torch.sqrt(x ** 2 + y ** 2), torch.atan2(y, x)
        f = 2.0 ** torch.arange(cfg.num_freqs, dtype=torch.float32)
        enc = torch.cat([rad, theta, torch.sin(theta * f), torch.cos(theta * f), torch.sin(rad * f),
                         torch.cos(rad * f)], -1)
        tokens = torch.cat([text_bn(text_lin(text))[:, None], vision(obs)], 1)
        h = torch.relu(bn1(lin1(tokens).permute(0, 2, 1)).permute(0, 2, 1))
        h = bn2(lin2(h).permute(0, 2, 1)).permute(0, 2, 1)
        h = torch.cat([h, coord(enc.reshape(len(text), -1))[:, None]], 1)
        pos = torch.arange(C + 2, dtype=torch.float32)[:, None]
        div = torch.exp(torch.arange(0, a, 2, dtype=torch.float32) * (-np.log(10000.0) / a))
        pe = torch.zeros(C + 2, a)
        pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * div), torch.cos(pos * div)
        z = encoder(h + pe).reshape(len(text), -1)
        for i, lin in enumerate(decoder):
            z = lin(z) if i == len(decoder) - 1 else torch.relu(lin(z))
        return wp_head(z).reshape(-1, P, 2).detach().numpy(), arr_head(z)[:, 0].detach().numpy()

    for train in (False, True):
        out = run(variables, batch, cfg, train=train)
        wp, logit = torch_forward(train)
        np.testing.assert_allclose(out.waypoints, wp, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(out.arrival_logit, logit, rtol=1e-4, atol=1e-5)
    # torch momentum 0.1 == flax momentum 0.9 (the variance differs by torch's unbiased n/(n-1))
    np.testing.assert_allclose(out.batch_stats["fusion"]["norm1"]["mean"], bn1.running_mean.numpy(),
                               rtol=1e-4, atol=1e-6)


def test_cross_attention_layer_equals_torch_multihead_attention():
    torch = pytest.importorskip("torch")
    a, heads = 16, 4
    x = np.random.default_rng(0).normal(size=(3, 5, a)).astype(np.float32)
    ctx = np.random.default_rng(1).normal(size=(3, 7, a)).astype(np.float32)
    mha = layers.MultiHeadAttention(heads)
    v = mha.init(jax.random.key(0), x, ctx, deterministic=True)
    ours = mha.apply(v, x, ctx, deterministic=True)
    ref = torch.nn.MultiheadAttention(a, heads, batch_first=True)
    ref.in_proj_weight.data = torch.tensor(np.asarray(v["params"]["in_proj_kernel"]).T.copy())
    ref.in_proj_bias.data = torch.tensor(np.asarray(v["params"]["in_proj_bias"]).copy())
    _torch_linear(ref.out_proj, v["params"]["out_proj"])
    theirs = ref(torch.tensor(x), torch.tensor(ctx), torch.tensor(ctx), need_weights=False)[0].detach().numpy()
    np.testing.assert_allclose(ours, theirs, rtol=1e-5, atol=1e-5)


def test_sinusoidal_positions_and_polar_embedding_formulas():
    pe = layers.sinusoidal_positions(10, 6)
    k = np.arange(3)
    np.testing.assert_allclose(pe[4, 0::2], np.sin(4 / 10000 ** (2 * k / 6)), rtol=1e-6)
    np.testing.assert_allclose(pe[4, 1::2], np.cos(4 / 10000 ** (2 * k / 6)), rtol=1e-6)
    enc = np.asarray(layers.polar_embedding(jnp.array([[[0.0, 2.0]]]), 3))[0, 0]
    r, th, f = 2.0, np.pi / 2, np.array([1.0, 2.0, 4.0])
    np.testing.assert_allclose(enc, np.concatenate([[r, th], np.sin(th * f), np.cos(th * f), np.sin(r * f),
                                                    np.cos(r * f)]), rtol=1e-6, atol=1e-6)
