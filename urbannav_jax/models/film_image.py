"""The authors' FiLM network over the current frame's pixels (``model.fusion=film_image``).

This is the image CNN of their UrbanNavFiLM (model/urban_film.py: FiLMNetwork(8, 128, 512)
with every BatchNorm2d replaced by GroupNorm(C // 16 groups, C) by their replace_bn_with_gn),
layer for layer, channels-last:

    stem          3 x [Conv -> ReLU -> GroupNorm]: 3->C k5 s2 p2, C->C k3 s2 p1, C->C k3 s2 p1
    generator     Linear(D_t, 2 K C) -> (B, K, 2, C)
    K blocks      x <- cat(x, coord_w, coord_h)   two planes linspace(-1, 1): one varies along
                  the width, one along the height (the authors' coord_x / coord_y)
                  x <- ReLU(Conv1x1(x)); identity <- x
                  x <- ReLU(film[:, k, 0] * GroupNorm(Conv3x3(x)) + film[:, k, 1]) + identity
    widths        4 x [Conv k3 s2 p1 -> ReLU -> GroupNorm]: C->256->512->1024->1024
    flatten       in torch's (C, H, W) order, so a ported Linear reads the same features

The FiLM order needs care: their forward names ``film[:, k, 0]`` beta and ``film[:, k, 1]``
gamma, passes them positionally as ``(x, beta, gamma)`` into a block whose parameters are
``(x, beta, gamma)``, which passes them on positionally to FiLMTransform, whose parameters
are ``(x, gamma, beta)``. So the transform computes ``film[:, k, 0] * x + film[:, k, 1]``:
index 0 is multiplicative.

Inputs: uint8 RGB (B, S, S, 3), as ``Batch.image`` carries them. Normalisation happens here,
as the authors' transform (ToTensor, then ImageNet mean/std); then the image is resized to
``image_size`` (bilinear, antialiased, as their trainer's ``TF.resize(curr_frame, (224, 224))``
on the normalised tensor; resizing and the per-channel affine commute). Their data config
crops and resizes the frame to 350 x 630, which the FiLM network cannot take as it is (its
coordinate planes assume a square map): the trainer's squash to 224 x 224 is what runs, and
their ``film_feat_size: 4096`` (1024 channels x 2 x 2) is the size a 224 x 224 input gives.

Widths are configurable (``image_channels``, ``image_blocks``, ``image_widths``,
``image_size``; the authors' values are the defaults) because at full width the network costs
about 2 GMAC per sample, too much for the small CPU config. Every norm width must be a
multiple of 16 (the authors' 16 features per group).
"""

from __future__ import annotations

import functools
import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from urbannav_jax.models.layers import NORM_EPS, Linear, symmetric_uniform

Dtype = Any

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
FEATURES_PER_GROUP = 16  # the authors' replace_bn_with_gn(features_per_group=16)


def normalise_pixels(image_BxSxSx3: jax.Array, size: int) -> jax.Array:
    """uint8 RGB -> float32 ImageNet-normalised pixels, resized to (size, size)."""
    if image_BxSxSx3.ndim != 4 or image_BxSxSx3.shape[-1] != 3 or image_BxSxSx3.shape[1] != image_BxSxSx3.shape[2]:
        raise ValueError(f"Batch.image: expected (B, S, S, 3) RGB pixels, got shape {tuple(image_BxSxSx3.shape)}")
    x = image_BxSxSx3.astype(jnp.float32) / 255.0
    mean = jnp.asarray(IMAGENET_MEAN, jnp.float32).reshape(1, 1, 1, 3)
    std = jnp.asarray(IMAGENET_STD, jnp.float32).reshape(1, 1, 1, 3)
    x = (x - mean) / std
    b, s = x.shape[0], x.shape[1]
    if s != size:
        x = jax.image.resize(x, (b, size, size, 3), method="bilinear", antialias=True)
    return x


def coordinate_planes(batch: int, d: int, dtype: Dtype) -> tuple[jax.Array, jax.Array]:
    """(B, d, d, 1) planes: the first varies along the width, the second along the height."""
    coords = jnp.linspace(-1.0, 1.0, d, dtype=jnp.float32).astype(dtype)
    along_w = jnp.broadcast_to(coords.reshape(1, 1, d, 1), (batch, d, d, 1))
    along_h = jnp.broadcast_to(coords.reshape(1, d, 1, 1), (batch, d, d, 1))
    return along_w, along_h


def group_norm(x: jax.Array, *, name: str, dtype: Dtype) -> nn.Module:
    """GroupNorm(C // 16, C) over the channel (last) axis; call inside a compact method."""
    c = x.shape[-1]
    if c % FEATURES_PER_GROUP:
        raise ValueError(f"model.image_channels / model.image_widths: every width must be a multiple of "
                         f"{FEATURES_PER_GROUP} (GroupNorm with 16 channels per group), got {c}")
    return nn.GroupNorm(num_groups=c // FEATURES_PER_GROUP, epsilon=NORM_EPS, dtype=dtype,
                        use_fast_variance=False, name=name)(x)


class Conv2d(nn.Module):
    """torch.nn.Conv2d on channels-last input; kernel (k, k, in, out) = torch weight.transpose(2, 3, 1, 0).

    torch's default initialisation: U(-1/sqrt(fan_in), 1/sqrt(fan_in)), fan_in = in * k * k,
    for the kernel and the bias. A bfloat16 conv accumulates in float32.
    """

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
        c, k = x_BxHxWxC.shape[-1], self.kernel_size
        init = symmetric_uniform(1.0 / math.sqrt(c * k * k))
        kernel = self.param("kernel", init, (k, k, c, self.features), jnp.float32)
        bias = self.param("bias", init, (self.features,), jnp.float32)
        y = conv2d(x_BxHxWxC.astype(self.dtype), kernel.astype(self.dtype), self.stride, self.padding)
        return (y + bias.reshape(1, 1, 1, -1)).astype(self.dtype)


def conv2d(x_BxHxWxC: jax.Array, kernel_KxKxCxO: jax.Array, stride: int, padding: int) -> jax.Array:
    """A zero-padded square convolution, float32-accumulated, in the form XLA:CPU trains fastest.

    XLA:CPU's own convolution is fast forward and for stride 1, but its gradients of a strided
    convolution are not: at the authors' widths the last widening conv's input gradient
    (4 x 4 -> 2 x 2, 1024 channels) took 1.6 s a batch of 16, the stem's first two convs' ~0.3
    and ~0.8 s (forward and both gradients). As explicit patches and one dot (``strided_conv``)
    their gradients are two dots and the patches' transpose (docs/performance.md). A 1 x 1
    convolution is a plain dot. Stride 1 with a wider kernel keeps XLA's convolution, which
    beats the patches there (0.05 s against 0.09-0.11 s for a 3 x 3 at 28 x 28 x 128).
    """
    k = kernel_KxKxCxO.shape[0]
    if k == 1 and stride == 1 and padding == 0:
        return jnp.einsum("bhwc,cd->bhwd", x_BxHxWxC, kernel_KxKxCxO[0, 0], preferred_element_type=jnp.float32)
    if stride == 1:
        return jax.lax.conv_general_dilated(
            x_BxHxWxC, kernel_KxKxCxO, (1, 1), [(padding, padding)] * 2,
            dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=jnp.float32)
    return strided_conv(x_BxHxWxC, kernel_KxKxCxO, stride, padding)


def _patches_dot(patches_BxHoxWoxKKC: jax.Array, kernel_KxKxCxO: jax.Array) -> jax.Array:
    b, ho, wo, kkc = patches_BxHoxWoxKKC.shape
    out = kernel_KxKxCxO.shape[-1]
    y = jnp.dot(patches_BxHoxWoxKKC.reshape(b * ho * wo, kkc), kernel_KxKxCxO.reshape(kkc, out),
                preferred_element_type=jnp.float32)
    return y.reshape(b, ho, wo, out)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def strided_conv(x_BxHxWxC: jax.Array, kernel_KxKxCxO: jax.Array, stride: int, padding: int) -> jax.Array:
    """The convolution as ``conv_patches`` and one dot, with the patches' own transpose as its
    input gradient.

    Autodiff would transpose each of the k * k strided tap slices into a zero-interleaved pad of
    the whole padded input and add them up: at the stem's 112 x 112 x 128 that is nine 106 MB
    buffers, and XLA re-adds them inside each of the gradient's consumers (~0.3 s of a 1.9 s
    step). ``patches_transpose`` reads the patches' gradient once and writes the input gradient
    once. The two dot gradients are JAX's own (``jax.vjp`` of the same dot), so the kernel
    gradient and the patches' gradient are what autodiff computes.
    """
    return _patches_dot(conv_patches(x_BxHxWxC, kernel_KxKxCxO.shape[0], stride, padding), kernel_KxKxCxO)


def _strided_conv_fwd(x, kernel, stride, padding):
    patches = conv_patches(x, kernel.shape[0], stride, padding)
    return _patches_dot(patches, kernel), (patches, kernel, x.shape)


def _strided_conv_bwd(stride, padding, residuals, dy):
    patches, kernel, x_shape = residuals
    _, dot_vjp = jax.vjp(_patches_dot, patches, kernel)
    d_patches, d_kernel = dot_vjp(dy)
    dx = patches_transpose(d_patches, x_shape, kernel.shape[0], stride, padding)
    # Materialised once: left fusible, XLA recomputes the tap sum inside every consumer.
    return jax.lax.optimization_barrier(dx.astype(patches.dtype)), d_kernel


strided_conv.defvjp(_strided_conv_fwd, _strided_conv_bwd)


def conv_patches(x_BxHxWxC: jax.Array, k: int, stride: int, padding: int) -> jax.Array:
    """(B, Ho, Wo, k * k * C): each output position's k x k input window, taps in the HWIO
    kernel's row-major (row, column, channel) order, so that ``patches @ kernel.reshape(-1, O)``
    is the convolution."""
    # Not lax.conv_general_dilated_patches: that is itself a (grouped) convolution, whose gradient
    # is the slow path this form avoids; slices and a concatenation differentiate to pads and adds.
    b, h, w, c = x_BxHxWxC.shape
    ho, wo = (h + 2 * padding - k) // stride + 1, (w + 2 * padding - k) // stride + 1
    xp = jnp.pad(x_BxHxWxC, ((0, 0), (padding, padding), (padding, padding), (0, 0)))
    taps = [jax.lax.slice(xp, (0, i, j, 0), (b, i + stride * (ho - 1) + 1, j + stride * (wo - 1) + 1, c),
                          (1, stride, stride, 1))
            for i in range(k) for j in range(k)]
    return jnp.concatenate(taps, axis=-1)


def patches_transpose(d_patches_BxHoxWoxKKC: jax.Array, x_shape: tuple[int, ...], k: int, stride: int,
                      padding: int) -> jax.Array:
    """The transpose of ``conv_patches``: each input pixel's sum over the taps that read it.

    Input row ``stride * m + r`` is read by tap row ``i = r + stride * t`` of output row ``m - t``,
    so each of the stride x stride phases of the padded input is a sum of the phase's taps, each
    shifted by ``(t, u)`` output positions; the phases interleave into the padded input's grid.
    """
    b, h, w, c = x_shape
    _, ho, wo, _ = d_patches_BxHoxWoxKKC.shape
    taps = d_patches_BxHoxWoxKKC.reshape(b, ho, wo, k, k, c)
    reach = (k - 1) // stride  # the largest shift t
    m, n = ho + reach, wo + reach  # every phase on one (m, n) grid
    phase_rows = []
    for r in range(stride):
        phases = []
        for q in range(stride):
            acc = jnp.zeros((b, m, n, c), taps.dtype)
            for i in range(r, k, stride):
                for j in range(q, k, stride):
                    t, u = i // stride, j // stride
                    acc = acc + jnp.pad(taps[:, :, :, i, j], ((0, 0), (t, m - ho - t), (u, n - wo - u), (0, 0)))
            phases.append(acc)
        phase_rows.append(jnp.stack(phases, axis=3))  # (B, m, n, stride, C)
    grid = jnp.stack(phase_rows, axis=2).reshape(b, m * stride, n * stride, c)  # rows m * stride + r
    hp, wp = h + 2 * padding, w + 2 * padding
    grid = jnp.pad(grid[:, :hp, :wp], ((0, 0), (0, max(0, hp - m * stride)), (0, max(0, wp - n * stride)), (0, 0)))
    return grid[:, padding:padding + h, padding:padding + w]


class ConvNormStage(nn.Module):
    """The authors' _conv_layer: Conv -> ReLU -> norm (GroupNorm after replace_bn_with_gn)."""

    features: int
    kernel_size: int
    stride: int
    padding: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = Conv2d(self.features, self.kernel_size, self.stride, self.padding, self.dtype, name="conv")(x)
        return group_norm(nn.relu(x), name="norm", dtype=self.dtype)


class FiLMResidualBlock(nn.Module):
    """conv1x1 -> ReLU -> (identity) -> conv3x3 -> GroupNorm -> scale * x + shift -> ReLU -> + identity."""

    channels: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x_BxHxWxC2: jax.Array, scale_BxC: jax.Array | None, shift_BxC: jax.Array | None) -> jax.Array:
        x = nn.relu(Conv2d(self.channels, 1, dtype=self.dtype, name="conv1")(x_BxHxWxC2))
        identity = x
        x = group_norm(Conv2d(self.channels, 3, padding=1, dtype=self.dtype, name="conv2")(x),
                       name="norm2", dtype=self.dtype)
        if scale_BxC is not None:
            b, c = scale_BxC.shape
            x = scale_BxC.reshape(b, 1, 1, c) * x + shift_BxC.reshape(b, 1, 1, c)
        return nn.relu(x) + identity


class FiLMNetwork(nn.Module):
    """The authors' FiLMNetwork with GroupNorm: pixels (B, S, S, 3) float + text (B, D_t) -> (B, F).

    F = widths[-1] * h * w in torch's (C, H, W) flatten order (4096 at the authors' 224 x 224).
    ``film=False`` drops the generator and runs the blocks unmodulated (the Table 3 ablation).
    """

    channels: int = 128
    num_blocks: int = 8
    widths: tuple[int, ...] = (256, 512, 1024, 1024)
    film: bool = True
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, pixels_BxSxSx3: jax.Array, text_BxDt: jax.Array) -> jax.Array:
        b, c, dtype = pixels_BxSxSx3.shape[0], self.channels, self.dtype
        x = pixels_BxSxSx3.astype(dtype)
        for i, (k, s, p) in enumerate(((5, 2, 2), (3, 2, 1), (3, 2, 1))):
            x = ConvNormStage(c, k, s, p, dtype, name=f"stem_{i}")(x)
        film_BxKx2xC = None
        if self.film:
            film = Linear(2 * self.num_blocks * c, dtype=dtype, name="film_generator")(text_BxDt)
            film_BxKx2xC = film.reshape(b, self.num_blocks, 2, c)
        along_w, along_h = coordinate_planes(b, x.shape[1], dtype)
        for i in range(self.num_blocks):
            scale, shift = (None, None) if film_BxKx2xC is None else (film_BxKx2xC[:, i, 0], film_BxKx2xC[:, i, 1])
            x = jnp.concatenate([x, along_w, along_h], axis=-1)
            x = FiLMResidualBlock(c, dtype, name=f"block_{i}")(x, scale, shift)
        for i, width in enumerate(self.widths):
            x = ConvNormStage(width, 3, 2, 1, dtype, name=f"widen_{i}")(x)
        return jnp.transpose(x, (0, 3, 1, 2)).reshape(b, -1)


def feature_size(image_size: int, channels: int, widths: tuple[int, ...]) -> int:
    """Length of FiLMNetwork's flattened output for a square input (4096 at 224 and the authors' widths)."""
    d = image_size
    for _ in range(3 + len(widths)):  # every stride-2 conv: floor((d + 2p - k) / 2) + 1 = ceil(d / 2)
        d = (d + 1) // 2
    return (widths[-1] if widths else channels) * d * d
