"""NoMaD + CLIP (docs/REFERENCE.md, "Baselines").

NoMaD (robodhruv/visualnav-transformer, ``models/nomad/nomad_vint.py`` and ``nomad.py``): the
ViNT-style context encoder with goal masking (a masked goal token is a padding key for every
layer, and the tokens are then averaged over the unmasked ones) gives a global condition of
width E; a ``ConditionalUnet1D`` predicts the noise of a (P, 2) sequence of normalised step
displacements; a DDPM of ``num_diffusion_iters`` steps with the squared-cosine schedule samples
it; the deltas are unnormalised with the action statistics and summed up into waypoints.
Training: the goal is masked with probability ``goal_mask_prob`` per sample, a step t is drawn
uniformly, and the loss is the MSE between the predicted and the true noise.

Adapted here: the encoder is ``vint.ContextGoalEncoder`` (the EfficientNets replaced by
projections of our features, the goal image by the CLIP text feature). NoMaD's temporal-distance
head (``DenseNetwork``: E -> E/4 -> E/16 -> 1) is kept as the arrival head: its output is the
arrival logit, with no gradient from samples whose goal is masked (NoMaD's distance loss skips
them too). In train mode the model returns the predicted and the true noise for the diffusion
loss, and as its waypoints the one-step estimate x_0(x_t, eps) under ``stop_gradient`` (so the
waypoint terms are logged but train nothing); in eval mode it samples the full chain from a
noise drawn from ``model.baseline.sample_seed``, so evaluation is deterministic.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax.models import diffusion, layers, vint

# NoMaD's action_stats (data/data_config.yaml) in step units: forward dx in [-2.5, 5], lateral dy
# in [-4, 4]. Our waypoints are [x (lateral), z (forward)] in the camera frame, hence the swap.
DELTA_MIN = np.array([-4.0, -2.5], np.float32).reshape(1, 1, 2)
DELTA_MAX = np.array([4.0, 5.0], np.float32).reshape(1, 1, 2)


def normalize_deltas(deltas: jax.Array) -> jax.Array:
    return (deltas - DELTA_MIN) / (DELTA_MAX - DELTA_MIN) * 2.0 - 1.0


def unnormalize_deltas(ndeltas: jax.Array) -> jax.Array:
    return (ndeltas + 1.0) / 2.0 * (DELTA_MAX - DELTA_MIN) + DELTA_MIN


def waypoint_deltas(waypoints_BxPx2: jax.Array) -> jax.Array:
    """NoMaD's get_delta: displacements from the origin (the current pose) step by step."""
    return jnp.diff(waypoints_BxPx2, axis=1, prepend=jnp.zeros_like(waypoints_BxPx2[:, :1]))


class NoMaDOutputs(NamedTuple):
    waypoints: jax.Array  # (B, P, 2)
    arrival_logit: jax.Array  # (B,)
    noise_pred: jax.Array | None  # (B, P, 2), train mode only
    noise_target: jax.Array | None


class NoMaDPolicy(nn.Module):
    width: int
    num_layers: int
    num_heads: int
    ff_factor: int
    pred: int
    unet_dims: tuple[int, ...] = (64, 128, 256)
    step_embed_dim: int = 256
    kernel_size: int = 3
    diffusion_steps: int = 10
    goal_mask_prob: float = 0.5
    dropout: float = 0.0
    dtype: Any = jnp.float32

    def setup(self) -> None:
        self.vision_encoder = vint.ContextGoalEncoder(self.width, self.num_layers, self.num_heads, self.ff_factor,
                                                      self.dropout, self.dtype)
        self.noise_pred_net = diffusion.ConditionalUnet1D(2, tuple(self.unet_dims), self.step_embed_dim,
                                                          self.kernel_size)
        e = self.width
        self.dist_pred_net = [layers.Linear(e // 4, dtype=self.dtype), layers.Linear(e // 16, dtype=self.dtype),
                              layers.Linear(1, dtype=self.dtype)]
        # The horizon P, kept as a buffer (no parameter of the U-Net depends on it).
        self.action_horizon = self.variable("batch_stats", "action_horizon", jnp.zeros, (self.pred,), jnp.float32)

    def _condition(self, obs: jax.Array, text: jax.Array, goal_masked_B: jax.Array, train: bool) -> jax.Array:
        tokens = self.vision_encoder(obs.astype(self.dtype), text.astype(self.dtype), goal_masked_B,
                                     deterministic=not train)
        keep = 1.0 - jnp.zeros(tokens.shape[:2], jnp.float32).at[:, -1].set(goal_masked_B.astype(jnp.float32))
        # NoMaD scales the kept tokens by L / (L - 1) and takes a plain mean: the mean over kept tokens.
        return jnp.sum(tokens.astype(jnp.float32) * keep[..., None], axis=1) / jnp.sum(keep, axis=1, keepdims=True)

    def _arrival(self, cond_BxE: jax.Array) -> jax.Array:
        h = nn.relu(self.dist_pred_net[0](cond_BxE))
        h = nn.relu(self.dist_pred_net[1](h))
        return self.dist_pred_net[2](h).astype(jnp.float32)[:, 0]

    def encode(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Goal-conditioned (unmasked) global condition (B, E) and arrival logit (B,)."""
        cond = self._condition(obs_BxCxDv, text_BxDt, jnp.zeros((obs_BxCxDv.shape[0],), bool), train=False)
        return cond, self._arrival(cond)

    def denoise(self, x_BxPx2: jax.Array, t_B: jax.Array, cond_BxE: jax.Array) -> jax.Array:
        return self.noise_pred_net(x_BxPx2, t_B, cond_BxE)

    def init_all(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array) -> jax.Array:
        """What ``init`` runs: every submodule once (one U-Net call, not the whole chain)."""
        cond, arrival = self.encode(obs_BxCxDv, text_BxDt)
        b, p = obs_BxCxDv.shape[0], self.action_horizon.value.shape[0]
        return self.denoise(jnp.zeros((b, p, 2), jnp.float32), jnp.zeros((b,), jnp.int32), cond), arrival

    def __call__(self, obs_BxCxDv: jax.Array, text_BxDt: jax.Array, waypoints_BxPx2: jax.Array) -> NoMaDOutputs:
        """Training: goal masking, a random step per sample, the noise pair for the loss."""
        schedule = diffusion.squaredcos_schedule(self.diffusion_steps)
        b = obs_BxCxDv.shape[0]
        mask_key, t_key, noise_key = jax.random.split(self.make_rng("diffusion"), 3)
        goal_masked = jax.random.uniform(mask_key, (b,)) < self.goal_mask_prob
        cond = self._condition(obs_BxCxDv, text_BxDt, goal_masked, train=True)
        arrival = self._arrival(cond)
        arrival = jnp.where(goal_masked, jax.lax.stop_gradient(arrival), arrival)
        x0 = normalize_deltas(waypoint_deltas(waypoints_BxPx2.astype(jnp.float32)))
        noise = jax.random.normal(noise_key, x0.shape, jnp.float32)
        t_B = jax.random.randint(t_key, (b,), 0, self.diffusion_steps)
        x_t = diffusion.add_noise(schedule, x0, noise, t_B)
        eps = self.noise_pred_net(x_t, t_B, cond)
        estimate = jnp.cumsum(unnormalize_deltas(diffusion.predicted_x0(schedule, x_t, eps, t_B)), axis=1)
        return NoMaDOutputs(jax.lax.stop_gradient(estimate), arrival, eps, noise)


def sample(module: NoMaDPolicy, variables: dict[str, Any], obs_BxCxDv: jax.Array, text_BxDt: jax.Array,
           key: jax.Array) -> NoMaDOutputs:
    """Evaluation: the reverse chain T-1 .. 0 from N(0, I) noise drawn from ``key`` (a
    ``fori_loop``, so one U-Net is compiled), then unnormalised deltas summed into waypoints."""
    schedule = diffusion.squaredcos_schedule(module.diffusion_steps)
    cond, arrival = module.apply(variables, obs_BxCxDv, text_BxDt, method=NoMaDPolicy.encode)
    b, p = obs_BxCxDv.shape[0], variables["batch_stats"]["action_horizon"].shape[0]
    init_key, step_key = jax.random.split(key)

    def step(i, x):
        t = module.diffusion_steps - 1 - i
        eps = module.apply(variables, x, jnp.full((b,), t, jnp.int32), cond, method=NoMaDPolicy.denoise)
        return diffusion.ddpm_step(schedule, eps, t, x, jax.random.normal(jax.random.fold_in(step_key, t), x.shape))

    x = jax.lax.fori_loop(0, module.diffusion_steps, step, jax.random.normal(init_key, (b, p, 2), jnp.float32))
    return NoMaDOutputs(jnp.cumsum(unnormalize_deltas(x), axis=1), arrival, None, None)
