"""ViNT + CLIP (docs/REFERENCE.md, "Baselines"), and the context encoder NoMaD shares with it.

ViNT (robodhruv/visualnav-transformer, ``models/vint/vint.py``) encodes each of the context's
frames with EfficientNet-B0 and the goal with a second EfficientNet over the current frame and
the goal image stacked (early fusion), compresses both to E, adds the sinusoidal positions to
the C + 1 tokens, runs a pre-norm Transformer encoder (GELU, feed-forward ff * E), flattens the
tokens and decodes them with Linear(L * E -> E) and Linear layers to 256, 128, 64, 32, ReLU
after every one. Heads: ``dist_predictor`` Linear(32 -> 1) and ``action_predictor``
Linear(32 -> P * 4) whose (dx, dy) are summed up over the horizon into waypoints and whose
(cos, sin) are normalised (``learn_angle``).

Adapted here: the frames are our precomputed visual features, so ``compress_obs_enc`` is a
Linear(D_v -> E) on them (the EfficientNet is the part replaced); the goal image is replaced by
the instruction's CLIP feature, fused with the current frame's feature as the goal encoder fused
the two images: ``compress_goal_enc(ReLU(goal_fusion([current obs, text])))``. The distance head
reads out the arrival logit (trained by the arrival BCE, not a temporal-distance MSE); the
(cos, sin) pair is the unit heading of each step in the waypoint frame (the heading loss).
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from urbannav_jax.models import layers

VINT_OUTPUT_LAYERS = (256, 128, 64, 32)  # MultiLayerDecoder(output_layers=[256, 128, 64, 32]) in vint.py


class MaskedEncoderLayer(nn.Module):
    """torch's TransformerEncoderLayer(norm_first=True, gelu) with ``src_key_padding_mask``: keys
    where ``masked_BxL`` is True get no attention. Parameter layout of ``layers.EncoderLayer``."""

    num_heads: int
    ff_factor: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_BxLxA: jax.Array, masked_BxL: jax.Array, *, deterministic: bool) -> jax.Array:
        a = x_BxLxA.shape[-1]
        drop = nn.Dropout(self.dropout, deterministic=deterministic)
        h = nn.LayerNorm(epsilon=layers.NORM_EPS, dtype=self.dtype, name="norm1")(x_BxLxA)
        h = _MaskedSelfAttention(self.num_heads, self.dropout, self.dtype, name="self_attn")(
            h, masked_BxL, deterministic=deterministic)
        x = x_BxLxA + drop(h)
        h = nn.LayerNorm(epsilon=layers.NORM_EPS, dtype=self.dtype, name="norm2")(x)
        h = nn.gelu(layers.Linear(self.ff_factor * a, dtype=self.dtype, name="linear1")(h), approximate=False)
        h = layers.Linear(a, dtype=self.dtype, name="linear2")(drop(h))
        return x + drop(h)


class _MaskedSelfAttention(nn.Module):
    num_heads: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_BxLxA: jax.Array, masked_BxL: jax.Array, *, deterministic: bool) -> jax.Array:
        b, length, a = x_BxLxA.shape
        xavier = layers.symmetric_uniform(math.sqrt(6.0 / (a + 3 * a)))
        kernel = self.param("in_proj_kernel", xavier, (a, 3 * a), jnp.float32)
        bias = self.param("in_proj_bias", nn.initializers.zeros, (3 * a,), jnp.float32)
        q, k, v = jnp.split(layers.dense(x_BxLxA, kernel, bias, self.dtype), 3, axis=-1)
        dh = a // self.num_heads
        q, k, v = (t.reshape(b, length, self.num_heads, dh) for t in (q, k, v))
        logits = jnp.einsum("blhd,bshd->bhls", q, k, preferred_element_type=jnp.float32) / math.sqrt(dh)
        logits = jnp.where(masked_BxL[:, None, None, :], -jnp.inf, logits)
        weights = nn.Dropout(self.dropout)(jax.nn.softmax(logits, axis=-1), deterministic=deterministic)
        out = jnp.einsum("bhls,bshd->blhd", weights.astype(self.dtype), v,
                         preferred_element_type=jnp.float32).astype(self.dtype)
        return layers.Linear(a, bias_init=nn.initializers.zeros, dtype=self.dtype, name="out_proj")(
            out.reshape(b, length, a))


class ContextGoalEncoder(nn.Module):
    """C observation tokens and the text-goal token -> (B, C + 1, E) encoded tokens (goal last).

    ``goal_masked_B`` (NoMaD's goal masking) hides the goal token from every query; None runs
    the unmasked encoder of ViNT (``layers.TransformerEncoder``)."""

    width: int
    num_layers: int
    num_heads: int
    ff_factor: int
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array, goal_masked_B: jax.Array | None = None, *,
                 deterministic: bool) -> jax.Array:
        e, dtype = self.width, self.dtype
        obs = layers.Linear(e, dtype=dtype, name="compress_obs_enc")(obs_BxCxDv)
        fused = layers.Linear(e, dtype=dtype, name="goal_fusion")(
            jnp.concatenate([obs_BxCxDv[:, -1], text_BxDt], axis=-1))
        goal = layers.Linear(e, dtype=dtype, name="compress_goal_enc")(nn.relu(fused))
        tokens = jnp.concatenate([obs, goal[:, None]], axis=1)
        b, length, _ = tokens.shape
        tokens = tokens + jnp.asarray(layers.sinusoidal_positions(length, e), dtype)[None]
        if goal_masked_B is None:
            return layers.TransformerEncoder(self.num_layers, self.num_heads, self.ff_factor, self.dropout, dtype,
                                             name="encoder")(tokens, deterministic=deterministic)
        masked_BxL = jnp.zeros((b, length), bool).at[:, -1].set(goal_masked_B)
        x = tokens
        for i in range(self.num_layers):
            x = MaskedEncoderLayer(self.num_heads, self.ff_factor, self.dropout, dtype, name=f"encoder_layer_{i}")(
                x, masked_BxL, deterministic=deterministic)
        return x


class ViNTPolicy(nn.Module):
    """-> (waypoints (B,P,2), unit headings (B,P,2) | None, arrival logit (B,))."""

    width: int
    num_layers: int
    num_heads: int
    ff_factor: int
    pred: int
    learn_angle: bool = True
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array, *, train: bool):
        dtype = self.dtype
        tokens = ContextGoalEncoder(self.width, self.num_layers, self.num_heads, self.ff_factor, self.dropout, dtype,
                                    name="encoder")(obs_BxCxDv.astype(dtype), text_BxDt.astype(dtype),
                                                    deterministic=not train)
        b = tokens.shape[0]
        z = tokens.reshape(b, -1)
        for i, w in enumerate((self.width, *VINT_OUTPUT_LAYERS)):
            z = nn.relu(layers.Linear(w, dtype=dtype, name=f"output_layer_{i}")(z))
        arrival = layers.Linear(1, dtype=dtype, name="dist_predictor")(z).astype(jnp.float32)[:, 0]
        params = 4 if self.learn_angle else 2
        action = layers.Linear(self.pred * params, dtype=dtype, name="action_predictor")(z)
        action = action.astype(jnp.float32).reshape(b, self.pred, params)
        waypoints = waypoints_from_deltas(action[..., :2])
        headings = None
        if self.learn_angle:
            angle = action[..., 2:]
            # F.normalize: v / max(|v|, 1e-12)
            headings = angle / jnp.maximum(jnp.sqrt(jnp.sum(angle * angle, axis=-1, keepdims=True)), 1e-12)
        return waypoints, headings, arrival


def waypoints_from_deltas(deltas_BxPx2: jax.Array) -> jax.Array:
    """ViNT's ``torch.cumsum(action[:, :, :2], dim=1)``: per-step displacements -> positions."""
    return jnp.cumsum(deltas_BxPx2, axis=1)
