"""The training program: create_train_state / train_step / evaluate / train_and_evaluate.

``train_step(state, batch, key) -> (state, metrics)`` is a pure function, compiled once ahead
of the loop with explicit shardings and a donated state. Per-step randomness is
``fold_in(key, step)``, so a resumed run needs no RNG bookkeeping: the checkpoint holds the
state and the Grain iterator, nothing else.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from pathlib import Path
from typing import Any, Callable, Iterator, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from urbannav_jax import metrics as metrics_lib
from urbannav_jax.config import Config, ModelConfig
from urbannav_jax.data import pipeline
from urbannav_jax.data.batch import Batch
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.models import policy
from urbannav_jax.training import checkpointing, distributed, losses, optim, run_files


class TrainState(NamedTuple):
    step: jax.Array  # int32 scalar: updates applied so far
    params: Any
    batch_stats: Any
    opt_state: Any


class NonFiniteLossError(RuntimeError):
    pass


# ----------------------------------------------------------------------------- pure functions


def prepare_batch(batch: Batch, *, text_blind: bool) -> Batch:
    """Model-side view of a batch: the text-blind control sees an all-zero instruction."""
    if text_blind:
        return batch._replace(text=jnp.zeros_like(batch.text))
    return batch


def create_train_state(rng: jax.Array, example: Batch, model_cfg: ModelConfig, tx) -> TrainState:
    variables = policy.init(rng, example, model_cfg)
    params = variables["params"]
    return TrainState(jnp.zeros((), jnp.int32), params, variables.get("batch_stats", {}), tx.init(params))


def train_step(state: TrainState, batch: Batch, key: jax.Array, *, cfg: Config, tx) -> tuple[TrainState, dict]:
    rng = jax.random.fold_in(key, state.step)
    batch = prepare_batch(batch, text_blind=cfg.train.text_blind)

    def loss_fn(params):
        variables = {"params": params, "batch_stats": state.batch_stats}
        out = policy.apply(variables, batch, cfg.model, train=True, rng=rng)
        total, terms = losses.compute_losses(out, batch, cfg.loss)
        return total, (terms, out.batch_stats)

    (total, (terms, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    updates, opt_state = tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    metrics = {"loss": total, **terms, "grad_norm": optax.tree.norm(grads)}
    lr = optim.current_learning_rate(state.opt_state)
    if lr is not None:
        metrics["lr"] = lr
    return TrainState(state.step + 1, params, batch_stats, opt_state), metrics


def predict(variables: dict, batch: Batch, *, model_cfg: ModelConfig, text_blind: bool) -> dict:
    out = policy.apply(variables, prepare_batch(batch, text_blind=text_blind), model_cfg, train=False)
    return {"waypoints": out.waypoints, "arrival_logit": out.arrival_logit}


# ----------------------------------------------------------------------------- evaluation


Predictor = Callable[[Batch], dict]  # host Batch -> {"waypoints": (B,P,2), "arrival_logit": (B,) or absent}


def collect_predictions(predictor: Predictor, batches: Iterator[Batch]) -> dict[str, np.ndarray]:
    """Run a predictor over padded evaluation batches; return the real rows only."""
    parts: dict[str, list] = {"pred": [], "gt": [], "logit": [], "arrived": [], "step_scale": [], "index": []}
    has_logit = True
    for batch in batches:
        out = jax.device_get(predictor(batch))
        keep = np.asarray(batch.weight) > 0
        parts["pred"].append(np.asarray(out["waypoints"])[keep])
        parts["gt"].append(np.asarray(batch.waypoints)[keep])
        parts["arrived"].append(np.asarray(batch.arrived)[keep])
        parts["step_scale"].append(np.asarray(batch.step_scale)[keep])
        parts["index"].append(np.asarray(batch.index)[keep])
        if out.get("arrival_logit") is None:
            has_logit = False
        else:
            parts["logit"].append(np.asarray(out["arrival_logit"])[keep])
    result = {k: np.concatenate(v) for k, v in parts.items() if v and (k != "logit" or has_logit)}
    order = np.argsort(result["index"], kind="stable")  # eval-set order, whatever the batching
    return {k: v[order] for k, v in result.items()}


def score(preds: dict[str, np.ndarray], official_batch_size: int) -> dict[str, dict[str, float]]:
    """Exact metrics (steps and metres) and the authors' official per-batch metrics."""
    logits, labels = preds.get("logit"), preds["arrived"] if "logit" in preds else None
    scale = preds["step_scale"][:, None, None]
    out = {
        "exact": metrics_lib.trajectory_metrics(preds["pred"], preds["gt"], logits, labels, mode="exact"),
        "exact_metres": metrics_lib.trajectory_metrics(
            preds["pred"] * scale, preds["gt"] * scale, logits, labels, mode="exact"
        ),
    }
    if len(preds["pred"]) >= official_batch_size:
        out["official"] = metrics_lib.trajectory_metrics(
            preds["pred"], preds["gt"], logits, labels, mode="official", batch_size=official_batch_size
        )
    out["num_samples"] = int(len(preds["pred"]))
    return out


@functools.cache
def _jitted_predict(model_cfg: ModelConfig, text_blind: bool, mesh) -> Callable:
    # One jitted function per (model config, mesh): validation every N steps and the final
    # evaluation of every split reuse one compilation.
    return jax.jit(
        functools.partial(predict, model_cfg=model_cfg, text_blind=text_blind),
        in_shardings=(distributed.replicated(mesh), distributed.batch_sharded(mesh)),
    )


def policy_predictor(variables: dict, cfg: Config, mesh) -> Predictor:
    fn = _jitted_predict(cfg.model, cfg.train.text_blind, mesh)
    data_sharding = distributed.batch_sharded(mesh)
    return lambda batch: fn(variables, distributed.to_global(batch, data_sharding))


# ----------------------------------------------------------------------------- the program


@dataclasses.dataclass
class Datasets:
    train: FeatureStore
    train_trajectories: np.ndarray
    val_trajectories: np.ndarray
    eval_stores: dict[str, tuple[FeatureStore, Path]]


def open_datasets(cfg: Config) -> Datasets:
    root = Path(cfg.data.root) / cfg.data.dataset
    train = FeatureStore.open(root / cfg.data.train_split)
    train_traj, val_traj = pipeline.split_trajectories(
        train, val_fraction=cfg.data.val_fraction, seed=cfg.data.val_seed,
        max_train_trajectories=cfg.data.max_train_trajectories,
    )
    evals = {s: (FeatureStore.open(root / s), root / s) for s in cfg.data.eval_splits}
    return Datasets(train, train_traj, val_traj, evals)


def total_steps(cfg: Config, num_train_goals: int) -> int:
    if cfg.train.steps > 0:
        return cfg.train.steps
    return max(1, math.ceil(cfg.train.epochs * num_train_goals / cfg.train.batch_size))


def _check_finite(records: list[dict], first_step: int) -> None:
    for i, rec in enumerate(records):
        if not math.isfinite(rec["loss"]):
            bad = {k: v for k, v in rec.items() if not math.isfinite(v)}
            raise NonFiniteLossError(
                f"non-finite loss at step {first_step + i + 1}: {bad}. The run stopped; the last "
                "checkpoint (if any) is intact. Lower optim.lr, set optim.grad_clip, or check the data."
            )


class _TrainLog:
    """Step metrics between log boundaries: averaged into metrics.jsonl, shown on the bar."""

    def __init__(self, run: run_files.RunDir, batch_size: int, bar, start: int):
        self.run, self.batch_size, self.bar = run, batch_size, bar
        self.pending: list[dict] = []
        self._t, self._step = time.perf_counter(), start

    def flush(self, step: int) -> None:
        records = [{k: float(v) for k, v in r.items()} for r in jax.device_get(self.pending)]
        self.pending = []
        _check_finite(records, step - len(records))
        now = time.perf_counter()
        rate = (step - self._step) * self.batch_size / max(now - self._t, 1e-9)
        self._t, self._step = now, step
        mean = {k: float(np.mean([r[k] for r in records])) for k in records[0]}
        self.run.log({"step": step, "split": "train", **mean, "samples_per_s": rate})
        self.bar.update(len(records))
        self.bar.set_postfix(loss=f"{records[-1]['loss']:.3f}", samples_s=f"{rate:,.0f}")


def train_and_evaluate(cfg: Config, *, progress: bool | None = None) -> dict:
    """Train ``cfg`` into its run directory, evaluate on every eval split, return results."""
    run = run_files.RunDir.create(Path(cfg.train.run_dir) / cfg.train.name, cfg)
    data = open_datasets(cfg)
    mesh = distributed.make_mesh()
    local_batch = distributed.check_batch_size(cfg.train.batch_size, mesh)
    repl, data_sharding = distributed.replicated(mesh), distributed.batch_sharded(mesh)

    train_ds = pipeline.train_dataset(
        data.train, cfg.sampler, seed=cfg.train.seed, batch_size=local_batch,
        trajectories=data.train_trajectories,
        process_index=jax.process_index(), process_count=jax.process_count(),
    )
    num_goals = pipeline.num_usable_goals(data.train, cfg.sampler, data.train_trajectories)
    steps = total_steps(cfg, num_goals)
    tx = optim.make_optimizer(cfg.optim, steps)
    key = jax.random.key(cfg.train.seed)
    init_key, step_key = jax.random.split(key)

    iterator = iter(train_ds)
    example = pipeline.example_batch(data.train, cfg.sampler, local_batch)
    # Eager init, then replicate: jitting init costs seconds of compile for a one-off computation.
    state = jax.device_put(create_train_state(init_key, example, cfg.model, tx), repl)
    ckpt = checkpointing.Checkpointer(run.path / "checkpoints")
    state, iterator = ckpt.restore_latest(state, iterator, cfg)
    start = int(jax.device_get(state.step))

    step_fn = jax.jit(
        functools.partial(train_step, cfg=cfg, tx=tx),
        in_shardings=(repl, data_sharding, repl),
        out_shardings=(repl, repl),
        donate_argnums=(0,),
    )
    compiled = step_fn.lower(state, distributed.to_global(example, data_sharding), step_key).compile()

    show = cfg.train.progress if progress is None else progress
    log = _TrainLog(run, cfg.train.batch_size, run_files.progress_bar(
        total=steps, initial=start, enabled=show, desc=cfg.train.name), start)
    val_set = pipeline.build_eval_set(
        data.train, cfg.sampler, seed=cfg.data.eval_seed, trajectories=data.val_trajectories
    ) if len(data.val_trajectories) else None

    end = min(steps, cfg.train.stop_after) if cfg.train.stop_after > 0 else steps
    for step in range(start, end):
        batch = distributed.to_global(next(iterator), data_sharding)
        state, m = compiled(state, batch, step_key)
        log.pending.append(m)  # device arrays: read back only at log boundaries, the loop never blocks
        done = step + 1
        if done % cfg.train.log_every == 0 or done == end:
            log.flush(done)
        if val_set is not None and cfg.train.eval_every and done % cfg.train.eval_every == 0 and done < steps:
            run.log({"step": done, "split": "val", **_flat_exact(_evaluate(state, cfg, mesh, data.train, val_set))})
        if cfg.train.checkpoint_every and done % cfg.train.checkpoint_every == 0 and done < steps:
            ckpt.save(done, state, iterator, cfg)
    log.bar.close()
    ckpt.save(end, state, iterator, cfg)
    ckpt.close()
    if end < steps:
        print(f"stopped at step {end} of {steps} (train.stop_after); run again to resume", flush=True)
        return {"name": cfg.train.name, "stopped_at": end, "steps": steps}

    variables = {"params": state.params, "batch_stats": state.batch_stats}
    results: dict[str, Any] = {"name": cfg.train.name, "steps": steps, "train_goals": num_goals,
                               "resumed_from": start, "num_params": policy.count_params(state.params)}
    if val_set is not None:
        results["val"] = _evaluate(state, cfg, mesh, data.train, val_set)
        run.log({"step": steps, "split": "val", **_flat_exact(results["val"])})
    results["splits"] = evaluate_variables(variables, cfg, mesh, data.eval_stores)
    results["params_sha256"] = run.save_params(variables)
    run.write_results(results)
    return results


def _evaluate(state: TrainState, cfg: Config, mesh, store: FeatureStore, eval_set) -> dict:
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    batches = pipeline.eval_batches(store, eval_set, cfg.sampler, cfg.eval.batch_size)
    return score(collect_predictions(policy_predictor(variables, cfg, mesh), batches), cfg.eval.official_batch_size)


def _flat_exact(res: dict) -> dict:
    return {k: v for k, v in res["exact"].items() if k in ("AOE", "MAOE", "ADE", "MADE", "arrival_acc", "WF")}


def evaluate_variables(variables: dict, cfg: Config, mesh, eval_stores: dict[str, tuple[FeatureStore, Path]]) -> dict:
    predictor = policy_predictor(variables, cfg, mesh)
    return {split: evaluate_predictor(predictor, store, store_dir, cfg) for split, (store, store_dir) in eval_stores.items()}


def evaluate_predictor(predictor: Predictor, store: FeatureStore, store_dir: Path, cfg: Config) -> dict:
    eval_set = pipeline.ensure_eval_set(store, store_dir, cfg.sampler, seed=cfg.data.eval_seed,
                                        samples_per_goal=cfg.eval.samples_per_goal)
    batches = pipeline.eval_batches(store, eval_set, cfg.sampler, cfg.eval.batch_size)
    return score(collect_predictions(predictor, batches), cfg.eval.official_batch_size)
