"""LeLaN (docs/REFERENCE.md, "Baselines"), its velocity head replaced by waypoints.

LeLaN (NHirose/learning-language-navigation, ``models/lelan/lelan_comp.py`` ``LeLaN_clip_FiLM``
and ``lelan.py`` ``DenseNetwork_lelan``) reads the current frame only: a FiLM network on the
image (a conv stem, K residual blocks of C channels whose normalised output is scaled and
shifted by (gamma_k, beta_k) from one Linear on the CLIP text feature, then strided convs to a
4096-d map), ``compress_goal_enc`` Linear(4096 -> E), one token plus its sinusoidal position
through a pre-norm Transformer encoder, the mean over tokens, and a head E -> E/4 -> E/16 ->
2 * horizon with a sigmoid that scales to linear and angular velocities. BatchNorm is swapped
for GroupNorm of 16 channels a group (``replace_bn_with_gn``).

Adapted here: the image CNN is replaced by a projection of the current frame's precomputed
feature to C channels (``obs_proj``, standing in for the stem); the FiLM residual blocks run on
that vector (their 1x1 and 3x3 convs become Linear layers, and the two coordinate channels a
1x1 map cannot use are dropped); ``compress_goal_enc`` maps C -> E (the strided convs are the
other replaced part). The sigmoid velocity layer becomes a Linear(E/16 -> 2P) of waypoints;
a Linear(E/16 -> 1) arrival logit is this project's addition (LeLaN has no arrival output).
"""

from __future__ import annotations

from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

from urbannav_jax.models import layers

GROUP_CHANNELS = 16  # replace_bn_with_gn: features_per_group=16


class FiLMResidualBlock(nn.Module):
    """LeLaN's ResidualBlock on a vector: h = ReLU(conv1 h); out = ReLU(scale * GN(conv2 h) + shift) + h."""

    channels: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_BxC: jax.Array, scale_BxC: jax.Array, shift_BxC: jax.Array) -> jax.Array:
        h = nn.relu(layers.Linear(self.channels, dtype=self.dtype, name="conv1")(x_BxC))
        u = layers.Linear(self.channels, dtype=self.dtype, name="conv2")(h)
        u = nn.GroupNorm(num_groups=self.channels // GROUP_CHANNELS, epsilon=layers.NORM_EPS, dtype=self.dtype,
                         name="norm2")(u)
        # LeLaN passes (beta, gamma) into FiLMTransform(x, gamma, beta): the generator's first
        # half of each pair scales, the second shifts.
        return nn.relu(scale_BxC * u + shift_BxC) + h


class LeLaNPolicy(nn.Module):
    """-> (waypoints (B,P,2), arrival logit (B,))."""

    width: int
    num_layers: int
    num_heads: int
    ff_factor: int
    pred: int
    channels: int = 128
    num_blocks: int = 8
    dropout: float = 0.0
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array, *, train: bool):
        dtype, c, k = self.dtype, self.channels, self.num_blocks
        b = obs_BxCxDv.shape[0]
        x = layers.Linear(c, dtype=dtype, name="obs_proj")(obs_BxCxDv[:, -1].astype(dtype))
        film = layers.Linear(2 * k * c, dtype=dtype, name="film_param_generator")(text_BxDt.astype(dtype))
        film = film.reshape(b, k, 2, c)
        for i in range(k):
            x = FiLMResidualBlock(c, dtype, name=f"residual_block_{i}")(x, film[:, i, 0], film[:, i, 1])
        token = layers.Linear(self.width, dtype=dtype, name="compress_goal_enc")(x)[:, None]
        token = token + jnp.asarray(layers.sinusoidal_positions(1, self.width), dtype)[None]
        tokens = layers.TransformerEncoder(self.num_layers, self.num_heads, self.ff_factor, self.dropout, dtype,
                                           name="sa_encoder")(token, deterministic=not train)
        z = jnp.mean(tokens, axis=1)
        z = nn.relu(layers.Linear(self.width // 4, dtype=dtype, name="head_0")(z))
        z = nn.relu(layers.Linear(self.width // 16, dtype=dtype, name="head_1")(z))
        waypoints = layers.Linear(2 * self.pred, dtype=dtype, name="waypoint_head")(z)
        arrival = layers.Linear(1, dtype=dtype, name="arrival_head")(z)
        return (waypoints.astype(jnp.float32).reshape(b, self.pred, 2), arrival.astype(jnp.float32)[:, 0])


def horizon(params: dict[str, Any]) -> jax.Array:
    return params["waypoint_head"]["kernel"].shape[-1] // 2
