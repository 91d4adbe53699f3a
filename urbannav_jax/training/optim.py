"""AdamW and its learning-rate schedule.

``optim.schedule="cosine"`` (default): linear warmup, then one cosine over the run's real number
of steps. ``"authors_cosine"``: the authors' ``CosineAnnealingLR(T_max=epochs)`` stepped once per
batch (docs/REFERENCE.md, 'Training recipe'), so over a long run the learning rate oscillates: it falls
to 0 at step T_max and is back at the peak at 2 * T_max. Torch computes it recursively (the
chainable form); for eta_min = 0 that recursion equals the closed form
``0.5 * lr * (1 + cos(pi * t / T_max))`` at every step t, which is what is used here. It is kept
to reproduce their training, not because it is a good schedule.
"""

from __future__ import annotations

import jax.numpy as jnp
import optax

from urbannav_jax.config import OptimConfig
from urbannav_jax.errors import UserError


class ScheduleError(UserError, ValueError):
    """An optimizer config whose schedule cannot be built."""


def authors_cosine_schedule(lr: float, t_max: int) -> optax.Schedule:
    """``lr`` at update t (0-based) of the authors' per-batch CosineAnnealingLR(T_max=t_max, eta_min=0)."""
    if t_max < 1:
        raise ScheduleError(f"optim.authors_t_max={t_max}: expected a positive T_max")

    def schedule(count):
        # Reduce to one period in integers first: float32 pi * t / T_max drifts at large t.
        phase = jnp.mod(jnp.asarray(count, jnp.int32), 2 * t_max).astype(jnp.float32)
        return 0.5 * lr * (1.0 + jnp.cos(jnp.pi * phase / t_max))

    return schedule


def learning_rate_schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
    """The learning rate of update ``t`` (0-based: the first update uses ``schedule(0)``)."""
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}")
    if cfg.schedule == "authors_cosine":
        if cfg.warmup_steps > 0:
            raise ScheduleError(f"optim.warmup_steps={cfg.warmup_steps}: the authors_cosine schedule has no "
                                "warmup; set optim.warmup_steps=0 or optim.schedule=cosine")
        return authors_cosine_schedule(cfg.lr, cfg.authors_t_max)
    warmup = min(cfg.warmup_steps, total_steps - 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0 if warmup > 0 else cfg.lr,
        peak_value=cfg.lr,
        warmup_steps=warmup,
        decay_steps=total_steps,
        end_value=cfg.lr * cfg.end_lr_factor,
    )


def make_optimizer(cfg: OptimConfig, total_steps: int) -> optax.GradientTransformation:
    """torch.optim.AdamW semantics: decoupled weight decay on every parameter."""
    adamw = optax.inject_hyperparams(optax.adamw)(
        learning_rate=learning_rate_schedule(cfg, total_steps),
        b1=cfg.b1,
        b2=cfg.b2,
        eps=1e-8,
        weight_decay=cfg.weight_decay,
    )
    if cfg.grad_clip > 0:
        return optax.chain(optax.clip_by_global_norm(cfg.grad_clip), adamw)
    return adamw


def applied_learning_rate(opt_state):
    """The learning rate the update that produced ``opt_state`` applied: ``schedule(step)`` for the
    state after update ``step`` (``inject_hyperparams`` records the value it used). None if absent."""
    # A chain's state is a tuple of states; inject_hyperparams' own state is a NamedTuple too.
    states = (opt_state,) if hasattr(opt_state, "hyperparams") else opt_state
    for s in states:
        hp = getattr(s, "hyperparams", None)
        if hp is not None:
            return hp["learning_rate"]
    return None
