"""Building blocks of the UrbanNav policy (docs/REFERENCE.md, "Architecture"), in Flax Linen.

Conventions every block shares, so that the model starts where the authors' PyTorch model
starts and their checkpoints port by transposing weights:

- Linear layers use PyTorch's default initialisation, U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for the
  kernel and the bias; a kernel is stored (in, out), i.e. ``torch_weight.T``.
- Attention keeps torch's fused ``in_proj`` (A, 3A) with Xavier-uniform init and zero biases.
- Norms use epsilon 1e-5; BatchNorm momentum 0.9 is torch's momentum 0.1 (Flax weighs the
  old statistic, torch the new one). Flax keeps the biased batch variance in its running
  average where torch keeps the unbiased one: the eval-time variances differ by n/(n-1)
  (144/143 for B=16, 9 tokens), which only matters when comparing running statistics.
- ``dtype`` is the compute dtype; parameters stay float32. A bfloat16 matmul accumulates in
  float32 (``preferred_element_type``) and rounds its result once.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

Dtype = Any
Initializer = Callable[[jax.Array, tuple[int, ...], Dtype], jax.Array]

NORM_EPS = 1e-5
BATCHNORM_MOMENTUM = 0.9  # torch momentum 0.1


def symmetric_uniform(bound: float) -> Initializer:
    """U(-bound, bound), the distribution torch's Linear and Xavier initialisers draw from."""

    def init(key: jax.Array, shape: tuple[int, ...], dtype: Dtype = jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def physical_transpose(m_MxN: jax.Array) -> jax.Array:
    """``m.T`` materialised as a row-major copy that XLA cannot fold back into the next dot.

    XLA:CPU runs a bfloat16 dot on AMX only when both operands are plain row-major; a dot it
    sees with a transposed operand (every dot of a backward pass) falls back to a path about 6x
    slower. The barrier sits on the flat reshape because a barrier on the 2-D transpose alone is
    seen through: the flat copy is what forces the transpose to happen in memory.
    """
    m, n = m_MxN.shape
    return jax.lax.optimization_barrier(jnp.transpose(m_MxN).reshape(-1)).reshape(n, m)


@jax.custom_vjp
def _matmul_low_precision(x_MxK: jax.Array, kernel_KxN: jax.Array) -> jax.Array:
    """``x @ kernel`` in x's (narrow) dtype with float32 accumulation, the kernel float32.

    The kernel is cast inside, so its gradient is accumulated and returned in float32 rather
    than rounded to the compute dtype first; the input's gradient comes back in its own dtype.
    """
    return jnp.dot(x_MxK, kernel_KxN.astype(x_MxK.dtype), preferred_element_type=jnp.float32)


def _matmul_low_precision_fwd(x_MxK, kernel_KxN):
    k_low = kernel_KxN.astype(x_MxK.dtype)
    return jnp.dot(x_MxK, k_low, preferred_element_type=jnp.float32), (x_MxK, k_low)


def _matmul_low_precision_bwd(residuals, dy_MxN):
    x_MxK, k_low_KxN = residuals
    dy = dy_MxN.astype(x_MxK.dtype)  # the output was rounded to this dtype downstream: lossless
    dx = jnp.dot(dy, physical_transpose(k_low_KxN), preferred_element_type=jnp.float32)
    dk = jnp.dot(physical_transpose(x_MxK), dy, preferred_element_type=jnp.float32)
    return dx.astype(x_MxK.dtype), dk


_matmul_low_precision.defvjp(_matmul_low_precision_fwd, _matmul_low_precision_bwd)


def dense(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, dtype: Dtype) -> jax.Array:
    """``x @ kernel + bias`` in ``dtype``, accumulated in float32 when ``dtype`` is narrower.

    float32 is the plain matmul. A narrower dtype goes through a custom VJP whose backward dots
    read physically transposed operands (``physical_transpose``) and whose kernel gradient stays
    float32; its values are those of the plain narrow matmul's gradients up to rounding.
    """
    if jnp.dtype(dtype) == jnp.float32:
        y = jnp.matmul(x.astype(dtype), kernel.astype(dtype), preferred_element_type=jnp.float32)
    else:
        x = x.astype(dtype)
        y = _matmul_low_precision(x.reshape(-1, x.shape[-1]), kernel).reshape(*x.shape[:-1], kernel.shape[-1])
    if bias is not None:
        y = y + bias.astype(jnp.float32).reshape((1,) * (y.ndim - 1) + (-1,))
    return y.astype(dtype)


class Linear(nn.Module):
    """torch.nn.Linear over the last axis; ``None`` initialisers mean torch's defaults."""

    features: int
    use_bias: bool = True
    kernel_init: Initializer | None = None
    bias_init: Initializer | None = None
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        fan_in = x.shape[-1]
        torch_default = symmetric_uniform(1.0 / math.sqrt(fan_in))
        kernel = self.param("kernel", self.kernel_init or torch_default, (fan_in, self.features), jnp.float32)
        bias = None
        if self.use_bias:
            bias = self.param("bias", self.bias_init or torch_default, (self.features,), jnp.float32)
        return dense(x, kernel, bias, self.dtype)


def feature_norm(kind: Literal["batch", "layer"], x: jax.Array, *, train: bool, name: str,
                 dtype: Dtype) -> jax.Array:
    """Normalise the channel (last) axis; call inside a compact method (the norm is its child).

    ``batch`` is torch's BatchNorm1d: statistics over every leading axis, so on (B, L, C)
    tokens it reduces over batch and tokens, as BatchNorm1d does on the permuted (B, C, L).
    Under ``jit`` with the batch sharded over devices the mean is a global reduction, so the
    statistics are those of the global batch without any ``axis_name``.
    """
    if kind == "batch":
        bn = nn.BatchNorm(momentum=BATCHNORM_MOMENTUM, epsilon=NORM_EPS, dtype=dtype, name=name)
        return bn(x, use_running_average=not train)
    if kind == "layer":
        return nn.LayerNorm(epsilon=NORM_EPS, dtype=dtype, name=name)(x)
    raise ValueError(f"model.fusion_norm: expected 'batch' or 'layer', got {kind!r}")


def polar_embedding(coords_BxNx2: jax.Array, num_freqs: int) -> jax.Array:
    """Polar/Fourier code of 2-D points: (B, N, 2) -> (B, N, 2 + 4F), computed in float32.

    Per point ``[r, theta, sin(2^i theta), cos(2^i theta), sin(2^i r), cos(2^i r)]`` with the
    four groups each listing i = 0..F-1 (the authors' PolarEmbedding, include_input=True).
    """
    xy = coords_BxNx2.astype(jnp.float32)
    x, y = xy[..., 0:1], xy[..., 1:2]
    r = jnp.sqrt(x * x + y * y)
    theta = jnp.arctan2(y, x)
    freqs = (2.0 ** jnp.arange(num_freqs, dtype=jnp.float32)).reshape((1,) * (xy.ndim - 1) + (-1,))
    return jnp.concatenate(
        [r, theta, jnp.sin(theta * freqs), jnp.cos(theta * freqs), jnp.sin(r * freqs), jnp.cos(r * freqs)],
        axis=-1,
    )


def sinusoidal_positions(length: int, dim: int) -> np.ndarray:
    """(length, dim) fixed encoding of ViNT (and the authors): sin on even, cos on odd channels."""
    pos = np.arange(length, dtype=np.float64)[:, None]
    div = np.exp(np.arange(0, dim, 2, dtype=np.float64) * (-math.log(10000.0) / dim))
    pe = np.zeros((length, dim), np.float64)
    pe[:, 0::2] = np.sin(pos * div)
    pe[:, 1::2] = np.cos(pos * div[: dim // 2])
    return pe.astype(np.float32)


class FusionMLP(nn.Module):
    """The authors' per-token fusion: Linear(A, ff*A) -> norm -> ReLU -> Linear(ff*A, A) -> norm."""

    ff_factor: int
    norm: Literal["batch", "layer"] = "batch"
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, tokens_BxLxA: jax.Array, *, train: bool) -> jax.Array:
        a = tokens_BxLxA.shape[-1]
        h = Linear(self.ff_factor * a, dtype=self.dtype, name="linear1")(tokens_BxLxA)
        h = nn.relu(feature_norm(self.norm, h, train=train, name="norm1", dtype=self.dtype))
        h = Linear(a, dtype=self.dtype, name="linear2")(h)
        return feature_norm(self.norm, h, train=train, name="norm2", dtype=self.dtype)


class MultiHeadAttention(nn.Module):
    """torch.nn.MultiheadAttention (dropout on the attention weights, no masks).

    ``context`` None is self-attention (one fused (A, 3A) projection); otherwise queries come
    from ``x`` and keys/values from ``context`` through the matching slices of the same
    ``in_proj``, exactly as torch splits its in_proj_weight for cross-attention.
    """

    num_heads: int
    dropout: float = 0.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x_BxLxA: jax.Array, context_BxSxA: jax.Array | None = None, *,
                 deterministic: bool) -> jax.Array:
        b, length, a = x_BxLxA.shape
        if a % self.num_heads:
            raise ValueError(f"model.attn_dim={a} must be a multiple of model.num_heads={self.num_heads}")
        xavier = symmetric_uniform(math.sqrt(6.0 / (a + 3 * a)))  # torch: xavier over the (3A, A) matrix
        kernel = self.param("in_proj_kernel", xavier, (a, 3 * a), jnp.float32)
        bias = self.param("in_proj_bias", nn.initializers.zeros, (3 * a,), jnp.float32)
        if context_BxSxA is None:
            q, k, v = jnp.split(dense(x_BxLxA, kernel, bias, self.dtype), 3, axis=-1)
        else:
            q = dense(x_BxLxA, kernel[:, :a], bias[:a], self.dtype)
            k, v = jnp.split(dense(context_BxSxA, kernel[:, a:], bias[a:], self.dtype), 2, axis=-1)
        dh = a // self.num_heads
        q = q.reshape(b, length, self.num_heads, dh)
        k = k.reshape(b, k.shape[1], self.num_heads, dh)
        v = v.reshape(b, v.shape[1], self.num_heads, dh)
        logits_BxHxLxS = jnp.einsum("blhd,bshd->bhls", q, k, preferred_element_type=jnp.float32)
        weights = jax.nn.softmax(logits_BxHxLxS / math.sqrt(dh), axis=-1)  # float32 softmax
        weights = nn.Dropout(self.dropout)(weights, deterministic=deterministic)
        out = jnp.einsum("bhls,bshd->blhd", weights.astype(self.dtype), v,
                         preferred_element_type=jnp.float32).astype(self.dtype)
        return Linear(a, bias_init=nn.initializers.zeros, dtype=self.dtype, name="out_proj")(
            out.reshape(b, length, a))


class EncoderLayer(nn.Module):
    """torch.nn.TransformerEncoderLayer(norm_first=True, activation="gelu"), dropout in torch's
    four places (attention weights, after attention, inside and after the feed-forward)."""

    num_heads: int
    ff_factor: int
    dropout: float = 0.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x_BxLxA: jax.Array, *, deterministic: bool) -> jax.Array:
        a = x_BxLxA.shape[-1]
        drop = nn.Dropout(self.dropout, deterministic=deterministic)  # each call draws a fresh mask
        h = nn.LayerNorm(epsilon=NORM_EPS, dtype=self.dtype, name="norm1")(x_BxLxA)
        h = MultiHeadAttention(self.num_heads, self.dropout, self.dtype, name="self_attn")(
            h, deterministic=deterministic)
        x = x_BxLxA + drop(h)
        h = nn.LayerNorm(epsilon=NORM_EPS, dtype=self.dtype, name="norm2")(x)
        h = nn.gelu(Linear(self.ff_factor * a, dtype=self.dtype, name="linear1")(h), approximate=False)
        h = Linear(a, dtype=self.dtype, name="linear2")(drop(h))
        return x + drop(h)


class TransformerEncoder(nn.Module):
    """A stack of pre-norm layers with no final norm (torch's TransformerEncoder, norm=None)."""

    num_layers: int
    num_heads: int
    ff_factor: int
    dropout: float = 0.0
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x_BxLxA: jax.Array, *, deterministic: bool) -> jax.Array:
        for i in range(self.num_layers):
            x_BxLxA = EncoderLayer(self.num_heads, self.ff_factor, self.dropout, self.dtype,
                                   name=f"layer_{i}")(x_BxLxA, deterministic=deterministic)
        return x_BxLxA


class FiLM(nn.Module):
    """Language-conditioned FiLM on a feature vector (this project's feature-level design).

    The authors condition a small CNN on the 224x224 current image; here the current frame is
    its cached CLS feature, already projected to A. One Linear turns the text into K pairs
    (gamma_k, beta_k) and each of K residual blocks computes

        h <- h + ReLU(norm(Linear_k(h)) * (1 + gamma_k) + beta_k)

    which keeps the authors' block shape (transform, norm, FiLM, ReLU, residual). The norm is
    parameter-free (FiLM supplies the affine, as in Perez et al.), and ``1 + gamma`` makes an
    uninformative text start near the identity modulation rather than near zero.
    """

    num_blocks: int
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, h_BxA: jax.Array, text_BxDt: jax.Array) -> jax.Array:
        """h (B, A), or (B, ..., A): every vector of a sample gets that sample's modulation."""
        b, a = h_BxA.shape[0], h_BxA.shape[-1]
        film = Linear(2 * self.num_blocks * a, dtype=self.dtype, name="generator")(text_BxDt)
        film_BxKx2xA = film.reshape(b, self.num_blocks, 2, *([1] * (h_BxA.ndim - 2)), a)
        for k in range(self.num_blocks):
            gamma, beta = film_BxKx2xA[:, k, 0], film_BxKx2xA[:, k, 1]
            u = Linear(a, dtype=self.dtype, name=f"block_{k}")(h_BxA)
            u = nn.LayerNorm(epsilon=NORM_EPS, use_scale=False, use_bias=False, dtype=self.dtype,
                             name=f"block_{k}_norm")(u)
            h_BxA = h_BxA + nn.relu(u * (1 + gamma) + beta)
        return h_BxA


class MLPDecoder(nn.Module):
    """Linear layers of widths ``dims`` with ReLU between them and none after the last."""

    dims: tuple[int, ...]
    dtype: Dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, width in enumerate(self.dims):
            x = Linear(width, dtype=self.dtype, name=f"linear_{i}")(x)
            if i < len(self.dims) - 1:
                x = nn.relu(x)
        return x
