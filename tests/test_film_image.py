"""The film_image policy: the authors' FiLM CNN over the current frame (models/film_image.py)."""

from __future__ import annotations

import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_policy import D_T, D_V, SMALL, P, make_batch

from urbannav_jax.config import ModelConfig
from urbannav_jax.models import film_image, policy

# A small CNN: 40 px -> resized to 32 -> stem 16, 8, 4 -> blocks at 4x4 -> widths 2x2, 1x1
TINY = dataclasses.replace(SMALL, fusion="film_image", image_size=32, image_channels=16, image_blocks=2,
                           image_widths=(16, 32))
AUTHORS_FILM_NETWORK = 18_311_936  # FiLMNetwork(8, 128, 512) with GroupNorm, counted below from its layers


def image_batch(seed: int = 0, b: int = 4, size: int = 40, **kw):
    r = np.random.default_rng(seed + 100)
    return make_batch(seed, b=b, **kw)._replace(image=r.integers(0, 256, (b, size, size, 3), dtype=np.uint8))


@pytest.fixture(scope="module")
def tiny_variables():
    # One jitted init for the module: eagerly, every op of the CNN at every new shape compiles alone.
    batch = image_batch()
    return jax.jit(lambda key: policy.init(key, batch, TINY))(jax.random.key(0))


def test_film_image_shapes_in_train_and_eval_under_strict_rank_promotion(tiny_variables):
    batch, variables = image_batch(), tiny_variables
    with jax.numpy_rank_promotion("raise"):
        for train in (False, True):
            out = jax.jit(functools.partial(policy.apply, cfg=TINY, train=train))(variables, batch)
            assert out.waypoints.shape == (4, P, 2) and out.arrival_logit.shape == (4,)
            assert out.orientation.shape == (4, P, 2)
            assert out.features.shape == (4, P, D_V)
            assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(out))
    p = variables["params"]
    assert {"obsgoal_encoder", "obsgoal_compress", "vision_compress"} <= set(p)  # A=32 != D_v=48
    assert "current_proj" not in p and "film" not in p
    assert p["obsgoal_compress"]["kernel"].shape == (32, D_V)  # 32 channels x 1 x 1
    assert p["obsgoal_encoder"]["block_0"]["conv1"]["kernel"].shape == (1, 1, 16 + 2, 16)


def test_film_image_under_jit_reads_the_pixels(tiny_variables):
    batch, variables = image_batch(), tiny_variables
    with jax.numpy_rank_promotion("raise"):
        apply = jax.jit(functools.partial(policy.apply, cfg=TINY, train=False))
        out = apply(variables, batch)
        again = apply(variables, batch)
        flipped = apply(variables, batch._replace(image=np.ascontiguousarray(batch.image[:, ::-1])))
    np.testing.assert_array_equal(out.waypoints, again.waypoints)
    assert np.abs(np.asarray(flipped.waypoints - out.waypoints)).max() > 1e-6  # the same frame upside down


def test_film_image_without_pixels_names_batch_image(tiny_variables):
    batch, variables = make_batch(), tiny_variables
    with pytest.raises(ValueError, match=r"Batch\.image.*with_image=True"):
        policy.init(jax.random.key(0), batch, TINY)
    with pytest.raises(ValueError, match=r"Batch\.image"):
        policy.apply(variables, batch, TINY, train=False)
    with pytest.raises(ValueError, match=r"Batch\.image: expected \(B=4, S, S, 3\)"):
        policy.apply(variables, batch._replace(image=np.zeros((4, 32, 32), np.uint8)), TINY, train=False)


def test_other_variants_ignore_pixels():
    batch = make_batch()
    variables = policy.init(jax.random.key(0), batch, SMALL)
    a = policy.apply(variables, batch, SMALL, train=False)
    b = policy.apply(variables, image_batch(), SMALL, train=False)
    np.testing.assert_array_equal(a.waypoints, b.waypoints)


def _group_counts(cfg: ModelConfig, size: int) -> dict[str, int]:
    counts = {}

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, nn.GroupNorm) and context.method_name == "__call__":
            counts["/".join(context.module.path)] = (context.module.num_groups, args[0].shape[-1])
        return next_fun(*args, **kwargs)

    net = film_image.FiLMNetwork(cfg.image_channels, cfg.image_blocks, tuple(cfg.image_widths))
    with nn.intercept_methods(record):
        jax.eval_shape(net.init, jax.random.key(0), jax.ShapeDtypeStruct((1, size, size, 3), jnp.float32),
                       jax.ShapeDtypeStruct((1, 512), jnp.float32))
    return counts


def test_group_norms_have_sixteen_channels_per_group_at_the_authors_dims():
    counts = _group_counts(ModelConfig(), 224)
    assert len(counts) == 3 + 8 + 4
    assert all(groups * 16 == channels for groups, channels in counts.values())
    assert {k.split("/")[0]: v for k, v in counts.items() if k.startswith("widen")} == {
        "widen_0": (16, 256), "widen_1": (32, 512), "widen_2": (64, 1024), "widen_3": (64, 1024)}
    assert counts["stem_0/norm"] == counts["block_7/norm2"] == (8, 128)
    with pytest.raises(ValueError, match="multiple of 16"):
        _group_counts(dataclasses.replace(TINY, image_channels=24), 32)


def test_group_norm_normalises_groups_of_sixteen_channels():
    x = np.random.default_rng(0).normal(size=(2, 3, 3, 32)).astype(np.float32)
    x[..., 16:] = 5.0 + 3.0 * x[..., 16:]  # the second group has another mean and scale
    gn = film_image.ConvNormStage(32, 1, 1, 0)
    v = gn.init(jax.random.key(0), x)
    v["params"]["conv"]["kernel"] = jnp.eye(32).reshape(1, 1, 32, 32)
    v["params"]["conv"]["bias"] = jnp.full((32,), 10.0)  # positive: the ReLU passes everything
    y = np.asarray(gn.apply(v, x))
    for g in (slice(0, 16), slice(16, 32)):
        np.testing.assert_allclose(y[..., g].reshape(2, -1).mean(-1), 0.0, atol=1e-4)
        np.testing.assert_allclose(y[..., g].reshape(2, -1).std(-1), 1.0, atol=1e-3)
    assert abs(y[..., :8].reshape(2, -1).mean(-1)).max() > 1e-3  # not per 8 channels


def test_film_network_parameter_count_at_the_authors_dims():
    net = film_image.FiLMNetwork()
    shapes = jax.eval_shape(net.init, jax.random.key(0), jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.float32),
                            jax.ShapeDtypeStruct((1, 512), jnp.float32))
    conv = lambda i, o, k: i * o * k * k + o  # noqa: E731
    expected = (512 * 2 * 8 * 128 + 2 * 8 * 128                           # film_param_generator
                + conv(3, 128, 5) + 2 * conv(128, 128, 3) + 3 * 256        # stem + its GroupNorms
                + 8 * (conv(130, 128, 1) + conv(128, 128, 3) + 256)        # residual blocks
                + sum(conv(i, o, 3) + 2 * o for i, o in ((128, 256), (256, 512), (512, 1024), (1024, 1024))))
    assert policy.count_params(shapes["params"]) == expected == AUTHORS_FILM_NETWORK
    out = jax.eval_shape(net.apply, shapes, jax.ShapeDtypeStruct((1, 224, 224, 3), jnp.float32),
                         jax.ShapeDtypeStruct((1, 512), jnp.float32))
    assert out.shape == (1, 4096) == (1, film_image.feature_size(224, 128, (256, 512, 1024, 1024)))


def test_film_network_matches_the_pytorch_re_creation():
    """FiLMNetwork layer for layer against a torch re-creation of the authors' (their argument
    swap, arange coordinate planes, GroupNorm, NCHW flatten), weights ported by import-torch."""
    torch = pytest.importorskip("torch")
    from authors_torch_models import FiLMNet

    from urbannav_jax.interop import torch_import

    torch.manual_seed(0)
    ref = FiLMNet(blocks=2, c=16, d_t=D_T, widths=(16, 32)).eval()
    with torch.no_grad():
        for p in ref.parameters():  # non-trivial norms and a strong FiLM
            p.add_(0.3 * torch.randn_like(p))
    assert sum(p.numel() for p in FiLMNet().parameters()) == AUTHORS_FILM_NETWORK
    sd = {f"obsgoal_encoder.{k}": v.numpy() for k, v in ref.state_dict().items()}
    rules = torch_import._rules("film_image")
    params: dict = {}
    for key, value in sd.items():
        collection, path, transform = next(fn(m) for rx, fn in rules if (m := rx.match(key)))
        node = params
        for k in path[1:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = jnp.asarray(transform(value))
    r = np.random.default_rng(0)
    pixels = r.normal(size=(3, 48, 48, 3)).astype(np.float32)
    text = r.normal(size=(3, D_T)).astype(np.float32)
    net = film_image.FiLMNetwork(16, 2, (16, 32))
    ours = jax.jit(net.apply)({"params": params}, pixels, text)  # one compile, not one per op
    with torch.no_grad():
        theirs = ref(torch.tensor(pixels).permute(0, 3, 1, 2), torch.tensor(text)).flatten(1).numpy()
    assert ours.shape == theirs.shape == (3, 32 * 2 * 2)
    np.testing.assert_allclose(ours, theirs, rtol=1e-4, atol=1e-4)


def test_pixels_are_normalised_and_resized():
    img = np.full((1, 8, 8, 3), 255, np.uint8)
    x = film_image.normalise_pixels(jnp.asarray(img), 8)
    np.testing.assert_allclose(x[0, 0, 0], (1 - np.array(film_image.IMAGENET_MEAN)) / film_image.IMAGENET_STD,
                               rtol=1e-6)
    assert film_image.normalise_pixels(jnp.asarray(img), 4).shape == (1, 4, 4, 3)
    with pytest.raises(ValueError, match=r"Batch\.image"):
        film_image.normalise_pixels(jnp.zeros((1, 8, 6, 3), jnp.uint8), 8)


def test_resize_matches_torch_antialiased_bilinear():
    """The authors' trainer resizes the normalised frame with TF.resize (bilinear, antialias=True)."""
    torch = pytest.importorskip("torch")
    img = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    x = torch.tensor(img).permute(0, 3, 1, 2).float() / 255.0
    mean, std = torch.tensor(film_image.IMAGENET_MEAN), torch.tensor(film_image.IMAGENET_STD)
    x = (x - mean[:, None, None]) / std[:, None, None]
    theirs = torch.nn.functional.interpolate(x, size=(40, 40), mode="bilinear", antialias=True, align_corners=False)
    ours = film_image.normalise_pixels(jnp.asarray(img), 40)
    np.testing.assert_allclose(ours, theirs.permute(0, 2, 3, 1).numpy(), atol=1e-5)


@pytest.mark.parametrize("k,stride,padding,size", [(5, 2, 2, 15), (3, 2, 1, 8), (3, 2, 1, 7), (3, 2, 1, 4),
                                                    (1, 1, 0, 6), (3, 1, 1, 6)])
def test_conv2d_matches_xla_convolution_and_its_gradients(k, stride, padding, size):
    """Each of conv2d's forms (patches and a dot, a plain dot, XLA's conv) is the same convolution,
    forward and in both gradients, at odd and even sizes, the authors' strides and paddings."""
    rng = np.random.default_rng(k * 100 + size)
    x = jnp.asarray(rng.normal(size=(2, size, size, 5)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(k, k, 5, 7)).astype(np.float32))

    def reference(x, w):
        return jax.lax.conv_general_dilated(x, w, (stride, stride), [(padding, padding)] * 2,
                                            dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                            precision=jax.lax.Precision.HIGHEST)

    ours = film_image.conv2d(x, w, stride, padding)
    ref = reference(x, w)
    assert ours.shape == ref.shape and ours.dtype == jnp.float32
    np.testing.assert_allclose(ours, ref, rtol=1e-5, atol=1e-4)
    probe = jnp.asarray(rng.normal(size=ref.shape).astype(np.float32))
    g_ours = jax.grad(lambda x, w: jnp.sum(film_image.conv2d(x, w, stride, padding) * probe), (0, 1))(x, w)
    g_ref = jax.grad(lambda x, w: jnp.sum(reference(x, w) * probe), (0, 1))(x, w)
    for a, b in zip(g_ours, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-4)


def test_strided_conv_gradients_keep_their_operands_bfloat16():
    """Under train.precision=bf16 the custom gradient returns each cotangent in its operand's
    dtype, close to the float32 gradients."""
    rng = np.random.default_rng(3)
    x = jnp.asarray(rng.normal(size=(2, 9, 9, 16)).astype(np.float32))
    w = jnp.asarray(rng.normal(size=(3, 3, 16, 8)).astype(np.float32)) * 0.1
    probe = jnp.asarray(rng.normal(size=(2, 5, 5, 8)).astype(np.float32))

    def loss(x, w):
        return jnp.sum(film_image.conv2d(x, w, 2, 1) * probe)

    g32 = jax.grad(loss, (0, 1))(x, w)
    g16 = jax.grad(loss, (0, 1))(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16))
    for a, b in zip(g16, g32):
        assert a.dtype == jnp.bfloat16
        np.testing.assert_allclose(np.asarray(a, np.float32), b, rtol=0.05, atol=0.05 * float(jnp.max(jnp.abs(b))))
