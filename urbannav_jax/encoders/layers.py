"""Linen building blocks shared by the CLIP text tower and DINOv2.

Parameter names follow the Hugging Face modules (``q_proj``, ``fc1``, ...) so the checkpoint
mapping in each encoder reads as a plain rename plus a transpose. Dense kernels are (in, out),
the transpose of torch's ``nn.Linear.weight``.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax.models.layers import Linear


def _quick_gelu(x: jax.Array) -> jax.Array:
    return x * jax.nn.sigmoid(1.702 * x)


# transformers' ACT2FN names -> the same function. "gelu" is the exact erf form in both.
ACTIVATIONS: dict[str, Callable[[jax.Array], jax.Array]] = {
    "gelu": partial(jax.nn.gelu, approximate=False),
    "quick_gelu": _quick_gelu,
    "gelu_new": partial(jax.nn.gelu, approximate=True),
    "gelu_pytorch_tanh": partial(jax.nn.gelu, approximate=True),
    "gelu_fast": partial(jax.nn.gelu, approximate=True),
    "relu": jax.nn.relu,
    "silu": jax.nn.silu,
    "swish": jax.nn.silu,
}


def dense(features: int, dtype: jnp.dtype, name: str, use_bias: bool = True) -> nn.Module:
    """A dense layer computing in ``dtype``, low-precision dots accumulating in float32.

    The policy's ``Linear`` (one dense implementation for the project); its params are
    ``kernel`` (in, out) and ``bias``, the names ``nn.Dense`` and the checkpoint mapping use.
    Its initialiser is never used here: encoder weights always come from a checkpoint.
    """
    return Linear(features, use_bias=use_bias, dtype=dtype, name=name)


def layer_norm(eps: float, dtype: jnp.dtype, name: str) -> nn.LayerNorm:
    # Two-pass variance, as torch computes it: the one-pass form loses digits on the residual
    # stream, whose mean is far from zero in deep towers.
    return nn.LayerNorm(epsilon=eps, dtype=dtype, use_fast_variance=False, name=name)


class SelfAttention(nn.Module):
    """Multi-head self-attention with separate q/k/v projections, as in HF CLIP and DINOv2."""

    num_heads: int
    qkv_bias: bool = True
    causal: bool = False
    dtype: jnp.dtype = jnp.float32
    out_name: str = "o_proj"

    @nn.compact
    def __call__(self, x_BxTxD: jax.Array) -> jax.Array:
        b, t, d = x_BxTxD.shape
        head_dim = d // self.num_heads
        split = lambda y: y.reshape(b, t, self.num_heads, head_dim)
        q, k, v = (
            split(dense(d, self.dtype, n, use_bias=self.qkv_bias)(x_BxTxD))
            for n in ("q_proj", "k_proj", "v_proj")
        )
        # jax.nn.dot_product_attention keeps the logits and softmax in float32 for bf16 inputs
        # and may pick a fused kernel on GPU.
        o_BxTxNxH = jax.nn.dot_product_attention(q, k, v, is_causal=self.causal)
        return dense(d, self.dtype, self.out_name)(o_BxTxNxH.reshape(b, t, d))


class MLP(nn.Module):
    hidden: int
    activation: str
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        h = ACTIVATIONS[self.activation](dense(self.hidden, self.dtype, "fc1")(x))
        return dense(x.shape[-1], self.dtype, "fc2")(h)


def linear(weight_OxI: np.ndarray, bias_O: np.ndarray | None = None) -> dict:
    """A torch ``nn.Linear`` (weight (out, in)) as Linen Dense params (kernel (in, out))."""
    params = {"kernel": weight_OxI.T}
    if bias_O is not None:
        params["bias"] = bias_O
    return params


def norm(weight_D: np.ndarray, bias_D: np.ndarray) -> dict:
    """A torch ``nn.LayerNorm`` as Linen LayerNorm params."""
    return {"scale": weight_D, "bias": bias_D}
