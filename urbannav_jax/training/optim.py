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

import jax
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
    """torch.optim.AdamW semantics (decoupled weight decay on every parameter), after a global-norm
    clip when ``cfg.grad_clip > 0``, as one fused transformation (``fused_adamw``)."""
    return fused_adamw(learning_rate_schedule(cfg, total_steps), b1=cfg.b1, b2=cfg.b2, eps=1e-8,
                       weight_decay=cfg.weight_decay, clip_norm=cfg.grad_clip)


def reference_adamw(learning_rate: optax.Schedule, *, b1: float, b2: float, eps: float, weight_decay: float,
                    clip_norm: float = 0.0) -> optax.GradientTransformation:
    """The optax composition ``fused_adamw`` reproduces: its state layout, and its arithmetic."""
    adamw = optax.inject_hyperparams(optax.adamw)(learning_rate=learning_rate, b1=b1, b2=b2, eps=eps,
                                                  weight_decay=weight_decay)
    return optax.chain(optax.clip_by_global_norm(clip_norm), adamw) if clip_norm > 0 else adamw


def fused_adamw(learning_rate: optax.Schedule, *, b1: float, b2: float, eps: float, weight_decay: float,
                clip_norm: float = 0.0) -> optax.GradientTransformation:
    """``reference_adamw`` with its update written as one elementwise function per parameter.

    Why own these lines: composed, optax's ``clip_by_global_norm`` then ``adamw`` materialise the
    clipped gradients between transformations, and XLA:CPU schedules the chain badly when the
    cores are contended: over the official dims' 63M float32 parameters it took 131-190 ms an
    update against 71 ms here, and the small config's step 49 against 27.5 ms (on a quiet machine
    the two were even; docs/performance.md). XLA:CPU still compiles this
    into three loop fusions per parameter (new mu, new nu, new params: ten array passes where
    AdamW needs seven), as it emits no multi-output loop fusion.

    The state is ``reference_adamw``'s own (``init`` is its init), so checkpoints written with either
    restore into the other and ``applied_learning_rate`` reads both. The arithmetic is optax's,
    operation for operation (float32 hyperparameters, the same bias corrections and order), so
    without clipping the result is bit-identical; with clipping the gradient is scaled by
    ``min(1, clip / norm)`` instead of ``select(norm < clip, g, g / norm * clip)``, which agrees
    with optax to a rounding.
    """
    reference = reference_adamw(learning_rate, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay,
                                clip_norm=clip_norm)

    def update(grads, state, params=None):
        if params is None:
            raise ValueError("fused_adamw needs the params (decoupled weight decay)")
        inject = state[1] if clip_norm > 0 else state
        adam = inject.inner_state[0]
        lr_state = inject.hyperparams_states["learning_rate"]
        hp = {**inject.hyperparams, "learning_rate": jnp.asarray(learning_rate(lr_state.count), jnp.float32)}
        count = optax.safe_increment(adam.count)
        beta1, beta2, epsilon, decay = hp["b1"], hp["b2"], hp["eps"], hp["weight_decay"]
        step_size = -hp["learning_rate"]
        correction1, correction2 = 1 - beta1 ** count, 1 - beta2 ** count
        factor = jnp.minimum(1.0, clip_norm / optax.tree.norm(grads)) if clip_norm > 0 else None  # norm 0: 1

        def leaf(g, m, v, p):
            if factor is not None:
                g = g * factor.astype(g.dtype)
            m = (1 - beta1) * g + beta1 * m  # optax.tree.update_moment
            v = (1 - beta2) * g ** 2 + beta2 * v  # optax.tree.update_moment_per_elem_norm, order 2
            u = (m / correction1.astype(m.dtype)) / (jnp.sqrt(v / correction2.astype(v.dtype) + hp["eps_root"])
                                                     + epsilon)
            u = step_size * (u + decay * p)
            return u, m, v

        out = jax.tree.map(leaf, grads, adam.mu, adam.nu, params)
        pick = lambda i: jax.tree.map(lambda _, o: o[i], grads, out)  # noqa: E731
        updates, mu, nu = pick(0), pick(1), pick(2)
        inner = (adam._replace(count=count, mu=mu, nu=nu), *inject.inner_state[1:])
        inject = inject._replace(count=optax.safe_increment(inject.count), hyperparams=hp,
                                 hyperparams_states={**inject.hyperparams_states,
                                                     "learning_rate": lr_state._replace(
                                                         count=optax.safe_increment(lr_state.count))},
                                 inner_state=inner)
        return updates, ((state[0], inject) if clip_norm > 0 else inject)

    return optax.GradientTransformation(reference.init, update)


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
