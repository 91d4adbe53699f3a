"""NoMaD's diffusion action head (docs/REFERENCE.md, "Baselines"): the 1-D conditional U-Net of
Diffusion Policy and a DDPM with the squared-cosine schedule, epsilon prediction and clipping.

The U-Net follows ``ConditionalUnet1D`` (real-stanford/diffusion_policy, the class NoMaD
imports) block for block: a sinusoidal diffusion-step embedding through Linear-Mish-Linear,
concatenated with the global condition; down levels of two conditional residual blocks and a
stride-2 conv (none on the last level); two mid blocks; up levels that concatenate the skip of
the matching down level, two blocks and a transposed conv; a final Conv1dBlock and a 1x1 conv.
Each residual block is Conv1dBlock (conv, GroupNorm, Mish), plus a per-channel term from the
condition (Mish, Linear: a bias, or scale and bias with ``predict_scale``, FiLM), a second
Conv1dBlock and a 1x1-conv (or identity) skip. Sequences are (B, T, C) here, channels last;
torch's are (B, C, T). Kernels are stored (k, in, out): ``torch_weight.permute(2, 1, 0)`` for a
Conv1d, ``permute(2, 0, 1)`` for a ConvTranspose1d, and both use torch's default init.

The schedule and the sampler are those of diffusers' ``DDPMScheduler`` as NoMaD builds it
(``beta_schedule='squaredcos_cap_v2'``, ``clip_sample=True``, ``prediction_type='epsilon'``,
variance ``fixed_small``), with inference over every training step (T, T-1, .., 0).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax.models import layers

MAX_BETA = 0.999  # diffusers' cap on every beta of the squared-cosine schedule
COSINE_OFFSET = 0.008  # Nichol & Dhariwal's s
GROUP_NORM_EPS = 1e-5
MIN_VARIANCE = 1e-20  # diffusers clamps the posterior variance here before the square root


def mish(x: jax.Array) -> jax.Array:
    return x * jnp.tanh(jax.nn.softplus(x))


# ----------------------------------------------------------------------------- schedule


class Schedule(NamedTuple):
    """DDPM constants for T steps, float32 numpy (compile-time constants)."""

    betas: np.ndarray  # (T,)
    alphas_cumprod: np.ndarray  # (T,)


def squaredcos_schedule(num_steps: int) -> Schedule:
    """``squaredcos_cap_v2``: beta_i = min(1 - abar((i+1)/T) / abar(i/T), 0.999) with
    abar(t) = cos((t + s) / (1 + s) * pi / 2)^2, computed in float64 as diffusers does."""
    if num_steps < 1:
        raise ValueError(f"model.baseline.diffusion_steps: expected >= 1, got {num_steps}")

    def abar(t: np.ndarray) -> np.ndarray:
        return np.cos((t + COSINE_OFFSET) / (1 + COSINE_OFFSET) * math.pi / 2) ** 2

    i = np.arange(num_steps, dtype=np.float64)
    betas = np.minimum(1 - abar((i + 1) / num_steps) / abar(i / num_steps), MAX_BETA).astype(np.float32)
    # diffusers holds the betas as float32 and takes the cumulative product of 1 - beta in float32
    alphas_cumprod = np.cumprod(1.0 - betas, dtype=np.float32)
    return Schedule(betas, alphas_cumprod)


def add_noise(schedule: Schedule, x0: jax.Array, noise: jax.Array, t_B: jax.Array) -> jax.Array:
    """q(x_t | x_0) = sqrt(abar_t) x_0 + sqrt(1 - abar_t) eps, per sample step t_B (B,) int."""
    abar = jnp.asarray(schedule.alphas_cumprod)[t_B].reshape((-1,) + (1,) * (x0.ndim - 1))
    return jnp.sqrt(abar) * x0 + jnp.sqrt(1.0 - abar) * noise


def predicted_x0(schedule: Schedule, x_t: jax.Array, eps: jax.Array, t_B: jax.Array) -> jax.Array:
    """The x_0 an epsilon prediction implies, clipped to [-1, 1] (clip_sample)."""
    abar = jnp.asarray(schedule.alphas_cumprod)[t_B].reshape((-1,) + (1,) * (x_t.ndim - 1))
    return jnp.clip((x_t - jnp.sqrt(1.0 - abar) * eps) / jnp.sqrt(abar), -1.0, 1.0)


def ddpm_step(schedule: Schedule, eps: jax.Array, t: jax.Array | int, x_t: jax.Array, noise: jax.Array) -> jax.Array:
    """One reverse step x_t -> x_{t-1} (diffusers DDPMScheduler.step, epsilon, fixed_small). ``t``
    is one step for the whole batch (a Python int or a traced scalar, so a ``fori_loop`` can run
    the chain); ``noise`` is not added at t = 0."""
    ac = jnp.asarray(schedule.alphas_cumprod)
    t = jnp.asarray(t, jnp.int32)
    abar_t = ac[t]
    abar_prev = jnp.where(t > 0, ac[jnp.maximum(t - 1, 0)], 1.0)
    alpha_t = abar_t / abar_prev
    beta_t = 1.0 - alpha_t
    x0 = jnp.clip((x_t - jnp.sqrt(1.0 - abar_t) * eps) / jnp.sqrt(abar_t), -1.0, 1.0)
    mean = (jnp.sqrt(abar_prev) * beta_t / (1.0 - abar_t)) * x0 + \
        (jnp.sqrt(alpha_t) * (1.0 - abar_prev) / (1.0 - abar_t)) * x_t
    variance = jnp.maximum((1.0 - abar_prev) / (1.0 - abar_t) * beta_t, MIN_VARIANCE)
    return mean + jnp.where(t > 0, jnp.sqrt(variance), 0.0) * noise


# ----------------------------------------------------------------------------- U-Net blocks


class Conv1d(nn.Module):
    """torch.nn.Conv1d on (B, T, C) with 'same'-style symmetric padding and torch's init."""

    features: int
    kernel_size: int
    stride: int = 1
    padding: int = 0

    @nn.compact
    def __call__(self, x_BxTxC: jax.Array) -> jax.Array:
        c = x_BxTxC.shape[-1]
        bound = 1.0 / math.sqrt(c * self.kernel_size)
        kernel = self.param("kernel", layers.symmetric_uniform(bound), (self.kernel_size, c, self.features))
        bias = self.param("bias", layers.symmetric_uniform(bound), (self.features,))
        y = jax.lax.conv_general_dilated(x_BxTxC, kernel, (self.stride,), [(self.padding, self.padding)],
                                         dimension_numbers=("NWC", "WIO", "NWC"))
        return y + bias.reshape(1, 1, -1)


class ConvTranspose1d(nn.Module):
    """torch.nn.ConvTranspose1d(C, C, 4, 2, 1): doubles T. Written as the input-dilated
    convolution with the flipped kernel and padding k - 1 - p, which is what torch computes."""

    features: int
    kernel_size: int = 4
    stride: int = 2
    padding: int = 1

    @nn.compact
    def __call__(self, x_BxTxC: jax.Array) -> jax.Array:
        c = x_BxTxC.shape[-1]
        bound = 1.0 / math.sqrt(self.features * self.kernel_size)  # torch's fan_in of (in, out, k) is out * k
        kernel = self.param("kernel", layers.symmetric_uniform(bound), (self.kernel_size, c, self.features))
        bias = self.param("bias", layers.symmetric_uniform(bound), (self.features,))
        pad = self.kernel_size - 1 - self.padding
        y = jax.lax.conv_general_dilated(x_BxTxC, kernel[::-1], (1,), [(pad, pad)], lhs_dilation=(self.stride,),
                                         dimension_numbers=("NWC", "WIO", "NWC"))
        return y + bias.reshape(1, 1, -1)


class Conv1dBlock(nn.Module):
    """Conv1d(kernel, padding k // 2) -> GroupNorm(n_groups) -> Mish."""

    features: int
    kernel_size: int
    n_groups: int = 8

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = Conv1d(self.features, self.kernel_size, padding=self.kernel_size // 2, name="conv")(x)
        x = nn.GroupNorm(num_groups=self.n_groups, epsilon=GROUP_NORM_EPS, name="norm")(x)
        return mish(x)


class ConditionalResidualBlock1D(nn.Module):
    features: int
    kernel_size: int
    n_groups: int = 8
    predict_scale: bool = False

    @nn.compact
    def __call__(self, x_BxTxC: jax.Array, cond_BxK: jax.Array) -> jax.Array:
        out = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block0")(x_BxTxC)
        width = 2 * self.features if self.predict_scale else self.features
        embed = layers.Linear(width, name="cond_encoder")(mish(cond_BxK))[:, None, :]
        if self.predict_scale:
            out = embed[..., :self.features] * out + embed[..., self.features:]
        else:
            out = out + embed
        out = Conv1dBlock(self.features, self.kernel_size, self.n_groups, name="block1")(out)
        skip = x_BxTxC
        if x_BxTxC.shape[-1] != self.features:
            skip = Conv1d(self.features, 1, name="residual_conv")(x_BxTxC)
        return out + skip


def sinusoidal_step_embedding(t_B: jax.Array, dim: int) -> jax.Array:
    """Diffusion Policy's SinusoidalPosEmb: [sin(t w_i), cos(t w_i)], w_i = 10000^(-i / (dim/2 - 1))."""
    half = dim // 2
    freqs = jnp.exp(jnp.arange(half, dtype=jnp.float32) * -(math.log(10000.0) / (half - 1)))
    arg = t_B.astype(jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


class ConditionalUnet1D(nn.Module):
    """eps(x_t, t | global_cond): (B, T, input_dim) -> (B, T, input_dim). T must be divisible by
    2^(len(down_dims) - 1) (each down level but the last halves it; the up levels double it)."""

    input_dim: int
    down_dims: tuple[int, ...] = (256, 512, 1024)
    step_embed_dim: int = 256
    kernel_size: int = 3
    n_groups: int = 8
    predict_scale: bool = False

    @nn.compact
    def __call__(self, x_BxTxD: jax.Array, t_B: jax.Array, global_cond_BxG: jax.Array) -> jax.Array:
        levels = len(self.down_dims)
        if x_BxTxD.shape[1] % 2 ** (levels - 1):
            raise ValueError(f"model.baseline.unet_dims: {levels} levels halve the horizon {levels - 1} times, so it "
                             f"must be a multiple of {2 ** (levels - 1)}; got horizon {x_BxTxD.shape[1]}")
        dsed = self.step_embed_dim
        step = sinusoidal_step_embedding(t_B, dsed)
        step = layers.Linear(4 * dsed, name="step_encoder_0")(step)
        step = layers.Linear(dsed, name="step_encoder_1")(mish(step))
        cond = jnp.concatenate([step, global_cond_BxG.astype(jnp.float32)], axis=-1)
        block = lambda width, name: ConditionalResidualBlock1D(  # noqa: E731
            width, self.kernel_size, self.n_groups, self.predict_scale, name=name)

        x, skips = x_BxTxD, []
        for i, width in enumerate(self.down_dims):
            x = block(width, f"down_{i}_0")(x, cond)
            x = block(width, f"down_{i}_1")(x, cond)
            skips.append(x)
            if i < levels - 1:
                x = Conv1d(width, 3, stride=2, padding=1, name=f"down_{i}_downsample")(x)
        x = block(self.down_dims[-1], "mid_0")(x, cond)
        x = block(self.down_dims[-1], "mid_1")(x, cond)
        # Up levels pair with the down levels from the deepest but one; as in the original every
        # up level upsamples, and the first level's skip is never read.
        for j, width in enumerate(reversed(self.down_dims[:-1])):
            x = jnp.concatenate([x, skips.pop()], axis=-1)
            x = block(width, f"up_{j}_0")(x, cond)
            x = block(width, f"up_{j}_1")(x, cond)
            x = ConvTranspose1d(width, name=f"up_{j}_upsample")(x)
        x = Conv1dBlock(self.down_dims[0], self.kernel_size, name="final_block")(x)
        return Conv1d(self.input_dim, 1, name="final_conv")(x)
