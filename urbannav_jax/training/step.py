"""The train state and the compiled train step: ``train_step(state, batch, key) -> (state, metrics)``
is a pure function, compiled once ahead of the loop with explicit shardings and a donated
state and batch (``compile_train_step``; one executable per program, shared by the runs of a
process). Per-step randomness is ``fold_in(key, step)``, so a resumed run needs no RNG
bookkeeping. ``loop.py`` runs it."""

from __future__ import annotations

import functools
import warnings
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from urbannav_jax.config import Config, ModelConfig
from urbannav_jax.data.batch import Batch
from urbannav_jax.errors import UserError
from urbannav_jax.models import policy
from urbannav_jax.training import (
    distributed,
    losses,
    optim,
)


class TrainState(NamedTuple):
    step: jax.Array  # int32 scalar: updates applied so far
    params: Any
    batch_stats: Any
    opt_state: Any


class NonFiniteLossError(UserError, RuntimeError):
    pass


# ----------------------------------------------------------------------------- pure functions


def prepare_batch(batch: Batch, *, text_blind: bool) -> Batch:
    """Model-side view of a batch: the text-blind control sees an all-zero instruction."""
    if text_blind:
        return batch._replace(text=jnp.zeros_like(batch.text))
    return batch


# Init as one compiled program, cached per (model config, batch shapes): run eagerly, Flax's init
# compiles each of its ~200 small ops apart, 9.3 s for the main job's model on a 2-core EPYC
# against 3.6-4.0 s jitted (bit-identical values), and a second model of the same config in the
# process (the main job's text-blind control) reuses the program.
_init_variables = jax.jit(policy.init, static_argnums=2)


def create_train_state(rng: jax.Array, example: Batch, model_cfg: ModelConfig, tx) -> TrainState:
    variables = _init_variables(rng, example, model_cfg)
    params = variables["params"]
    return TrainState(jnp.zeros((), jnp.int32), params, variables.get("batch_stats", {}), tx.init(params))


def abstract_train_state(example: Batch, model_cfg: ModelConfig, tx, mesh) -> TrainState:
    """Shapes, dtypes and shardings of the train state on ``mesh``, computed without allocating it."""
    shapes = jax.eval_shape(functools.partial(create_train_state, model_cfg=model_cfg, tx=tx),
                            jax.random.key(0), example)
    shardings = distributed.state_shardings(shapes, mesh)
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), shapes, shardings)


def init_train_state(key: jax.Array, example: Batch, model_cfg: ModelConfig, tx, mesh) -> TrainState:
    """The initial state, already in its layout on ``mesh`` (``distributed.state_shardings``).

    Replicated (``train.fsdp=1``): init (its variables jitted, see ``_init_variables``; the
    optimizer's zeros eager), then replicate. Sharded: init is jitted straight into the sharded layout
    (shapes first, then ``out_shardings``), so no device ever holds a full replicated copy.
    """
    if mesh.shape["fsdp"] == 1:
        return jax.device_put(create_train_state(key, example, model_cfg, tx), distributed.replicated(mesh))
    shardings = jax.tree.map(lambda a: a.sharding, abstract_train_state(example, model_cfg, tx, mesh))
    # The key travels as its raw bits: a host array is the same global value on every process.
    init = jax.jit(lambda bits, ex: create_train_state(jax.random.wrap_key_data(bits), ex, model_cfg, tx),
                   out_shardings=shardings)
    return init(np.asarray(jax.random.key_data(key)), example)


def train_step(state: TrainState, batch: Batch, key: jax.Array, *,
               cfg: Config, tx, weights: dict[str, jax.Array] | None = None,
               text_blind: bool | None = None) -> tuple[TrainState, dict]:
    """One update. Metrics: the loss and its terms, the gradient's global norm, and ``lr``, the
    learning rate this update applied (``schedule(step)``). The update and param norms are
    ``update_and_param_norms``, which the loop takes on the steps it logs.

    ``weights`` ({term: scalar}, see ``losses.compute_losses``) replaces ``cfg.loss``'s term
    weights with traced values, so a loss-weight sweep vmaps this very step over them; None
    (a normal run) keeps them compile-time constants from ``cfg.loss``.

    ``text_blind`` (default ``cfg.train.text_blind``): False when the caller zeroes the batch's
    text itself, as the training loop does, so the text-blind control runs the policy's program.
    """
    rng = jax.random.fold_in(key, state.step)
    batch = prepare_batch(batch, text_blind=cfg.train.text_blind if text_blind is None else text_blind)

    def loss_fn(params):
        variables = {"params": params, "batch_stats": state.batch_stats}
        with jax.named_scope("forward"):  # the profile's scopes (training/profiling.py)
            out = policy.apply(variables, batch, cfg.model, train=True, rng=rng)
        with jax.named_scope("loss"):
            total, terms = losses.compute_losses(out, batch, cfg.loss, weights)
        return total, (terms, out.batch_stats)

    with jax.named_scope("backward"):
        (total, (terms, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    with jax.named_scope("optimizer"):
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
    metrics = {"loss": total, **terms, "grad_norm": optax.tree.norm(grads)}
    lr = optim.applied_learning_rate(opt_state)  # the new state records the rate it just used
    if lr is not None:
        metrics["lr"] = lr
    return TrainState(state.step + 1, params, batch_stats, opt_state), metrics


def compile_train_step(cfg: Config, tx, mesh, state: TrainState, example: Batch, key: jax.Array, *,
                       text_blind: bool | None = None):
    """``train_step`` lowered and compiled for these shapes, state and batch donated.

    The state keeps the layout it has (``state`` may be arrays or ``abstract_train_state``):
    replicated, or sharded over the mesh's ``fsdp`` axis; the batch is split over every device.
    ``text_blind``: as in ``train_step``. A program lowered to the same StableHLO as one compiled
    earlier in this process (a second run of the same config and shapes: the main job's text-blind
    control, another seed) reuses that executable: compiling is 4-5 s of the main job's model.
    """
    repl, data_sharding = distributed.replicated(mesh), distributed.batch_sharded(mesh)
    state_sharding = jax.tree.map(lambda a: a.sharding, state)
    step_fn = jax.jit(
        functools.partial(train_step, cfg=cfg, tx=tx, text_blind=text_blind),
        in_shardings=(state_sharding, data_sharding, repl),
        out_shardings=(state_sharding, repl),
        donate_argnums=(0, 1),
    )
    with warnings.catch_warnings():
        # The float16 feature buffers of a batch match no output; donating them still frees
        # them as soon as the step has read them, which is the point.
        warnings.filterwarnings("ignore", message="Some donated buffers were not usable")
        lowered = step_fn.lower(state, distributed.to_global(example, data_sharding), key)
        options = step_compiler_options(cfg)
        return _compile_once(lowered, options, mesh)


def update_and_param_norms(new_params, old_params) -> dict[str, jax.Array]:
    """The global norms of one update (new - old params) and of the new params."""
    return {"update_norm": optax.tree.norm(jax.tree.map(jnp.subtract, new_params, old_params)),
            "param_norm": optax.tree.norm(new_params)}


# Outside the step, on logged steps only: inside it, even behind a traced ``lax.cond`` that is
# false, they took the main model's step from 21-27 to 36-41 ms under XLA:CPU's default fusions
# (docs/performance.md). The old params are a copy taken before the step, which donates them.
_norms = jax.jit(update_and_param_norms)


# One program for the whole tree, elementwise on each process's own shards: no communication.
# A per-leaf ``jax.device_put(x, x.sharding, may_alias=False)`` ran a resharding program per leaf
# on a multi-process array, each with its own cross-process exchange, and two processes hung in
# them now and then (most runs of the two-process test on a fresh install).
_copy_tree = jax.jit(lambda tree: jax.tree.map(jnp.copy, tree))


def snapshot(tree):
    """A copy of ``tree`` in its own buffers, same shardings: it outlives a step that donates the original."""
    return _copy_tree(tree)


_COMPILED: dict[tuple, Any] = {}  # (StableHLO digest, options, devices) -> executable
_COMPILED_KEEP = 4  # the most recent few: a process that trains many configs keeps no more alive


def _compile_once(lowered, options: dict[str, str], mesh):
    import hashlib

    # The text names shardings, not devices: the same program on other devices is another executable.
    devices = (tuple(mesh.axis_names), tuple(int(d.id) for d in mesh.devices.flat))
    key = (hashlib.sha256(lowered.as_text().encode()).hexdigest(), tuple(sorted(options.items())), devices)
    if key not in _COMPILED:
        _COMPILED[key] = lowered.compile(compiler_options=options)
        while len(_COMPILED) > _COMPILED_KEEP:
            _COMPILED.pop(next(iter(_COMPILED)))
    return _COMPILED[key]


# ``train.cpu_fusions``: which ops XLA:CPU hands to YNNPACK (docs/performance.md).
CPU_FUSIONS = {"default": {}, "dots": {"xla_cpu_experimental_ynn_fusion_type": "LIBRARY_FUSION_TYPE_DOT"}}


def step_compiler_options(cfg: Config) -> dict[str, str]:
    """XLA options the train step is compiled with (none off the CPU)."""
    return dict(CPU_FUSIONS[cfg.train.cpu_fusions]) if jax.default_backend() == "cpu" else {}
