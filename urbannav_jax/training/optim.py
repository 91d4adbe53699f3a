"""AdamW with linear warmup and cosine decay over the run's real number of steps.

The authors step a CosineAnnealingLR whose period is the epoch count once per batch, so their
learning rate oscillates every 200 steps (SPEC 7). That is a bug, not a design: here the cosine
spans exactly ``total_steps``.
"""

from __future__ import annotations

import optax

from urbannav_jax.config import OptimConfig


def learning_rate_schedule(cfg: OptimConfig, total_steps: int) -> optax.Schedule:
    if total_steps <= 0:
        raise ValueError(f"total_steps must be positive, got {total_steps}")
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


def current_learning_rate(opt_state) -> float | None:
    """The injected learning rate of the last update, for logging (None if not found)."""
    states = opt_state if isinstance(opt_state, tuple) else (opt_state,)
    for s in states:
        hp = getattr(s, "hyperparams", None)
        if hp is not None:
            return hp["learning_rate"]
    return None
