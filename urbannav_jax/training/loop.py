"""The training program: ``train_and_evaluate`` runs the compiled step (``step.py``) over the
Grain pipeline, validates, checkpoints and scores. The checkpoint holds the state and the Grain
iterator, nothing else. Scoring lives in ``urbannav_jax.evaluation``.

A run directory is only written once the command is known to be accepted: the config check
against what the directory already holds comes first, ``config.yaml`` is written after the
checkpoint restored, and a finished run (final params + results) is reported, not retrained.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from pathlib import Path
from typing import Any

import jax
import numpy as np

from urbannav_jax.config import Config, profile_window
from urbannav_jax.data import extensions, pipeline
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.evaluation import scoring
from urbannav_jax.evaluation.predictions import policy_predictor
from urbannav_jax.models import policy
from urbannav_jax.training import (
    checkpointing,
    distributed,
    event_writers,
    optim,
    preemption,
    profiling,
    run_files,
)
from urbannav_jax.training.step import (  # noqa: F401 - the step's names, importable from here as before
    CPU_FUSIONS,
    NonFiniteLossError,
    TrainState,
    _norms,
    abstract_train_state,
    compile_train_step,
    create_train_state,
    init_train_state,
    prepare_batch,
    snapshot,
    step_compiler_options,
    train_step,
    update_and_param_norms,
)

# Metrics whose window value is the last step's (a state, a schedule), not the window mean.
LAST_VALUE_METRICS = ("lr", "param_norm", "update_norm")


# ----------------------------------------------------------------------------- the program


@dataclasses.dataclass
class Datasets:
    train: FeatureStore
    train_trajectories: np.ndarray
    val_trajectories: np.ndarray
    eval_stores: scoring.EvalStores
    extensions: list = dataclasses.field(default_factory=list)  # the projects' (data/extensions.py)


def open_datasets(cfg: Config) -> Datasets:
    root = Path(cfg.data.root) / cfg.data.dataset
    train = FeatureStore.open(root / cfg.data.train_split)
    train.check_integrity(cfg.data.verify)  # a store overwritten in place stops here, before any training
    train_traj, val_traj = pipeline.split_trajectories(
        train, val_fraction=cfg.data.val_fraction, seed=cfg.data.val_seed,
        max_train_trajectories=cfg.data.max_train_trajectories,
    )
    return Datasets(train, train_traj, val_traj, scoring.open_eval_stores(cfg),
                    extensions.stream_extensions(cfg, train))


def sampling_kwargs(cfg: Config, data: Datasets) -> dict:
    """``train_dataset``'s arguments that reweight or extend the training samples: the installed
    projects' stream extensions under this config (opened and checked with the data)."""
    return {"extensions": data.extensions}


def data_seed(cfg: Config) -> int:
    """Seed of the training data order: ``train.data_seed``, or ``train.seed`` when that is -1."""
    return cfg.train.seed if cfg.train.data_seed < 0 else cfg.train.data_seed


def total_steps(cfg: Config, num_train_goals: int) -> int:
    if cfg.train.steps > 0:
        return cfg.train.steps
    return max(1, math.ceil(cfg.train.epochs * num_train_goals / cfg.train.batch_size))


def one_off_setup():
    """Eager, once-per-run work (keys, init, restore) may move small host values implicitly; the
    step loop and evaluation may not (the tests run them under ``transfer_guard("disallow")``)."""
    return jax.transfer_guard("allow")


def run_path(cfg: Config) -> Path:
    return Path(cfg.train.run_dir) / cfg.train.name


def check_run_dir(cfg: Config) -> run_files.RunDir:
    """The run directory of ``cfg``, after checking that ``cfg`` may continue what it holds.

    Reads only; raises ``CheckpointMismatchError`` when the recorded config differs in a key
    that is not resumable, before anything is written or any data is touched.
    """
    run = run_files.RunDir(run_path(cfg))
    changed = run.config_changes(cfg)
    if changed:
        raise checkpointing.mismatch_error(run.path / run_files.CONFIG_FILE, "this run directory", changed, run.path)
    return run


def window_summary(records: list[dict]) -> dict[str, float]:
    """One log record for a window of steps: the mean of each metric, the last step's value of a
    state or schedule (``LAST_VALUE_METRICS``). The norms only the logged step has are its own."""
    return {k: records[-1][k] if k in LAST_VALUE_METRICS else float(np.mean([r[k] for r in records if k in r]))
            for k in records[-1]}


def _check_finite(records: list[dict], first_step: int) -> None:
    for i, rec in enumerate(records):
        bad = {k: v for k, v in rec.items() if not math.isfinite(v)}
        if bad:
            raise NonFiniteLossError(
                f"non-finite training metrics at step {first_step + i + 1}: {bad}. The run stopped before "
                "saving this state; the last checkpoint (if any) is intact. Lower optim.lr, set "
                "optim.grad_clip, or check the data."
            )


class _TrainLog:
    """Step metrics between log boundaries: averaged into metrics.jsonl, shown on the bar.

    ``check`` reads the pending metrics back and stops on a non-finite value; it runs at every
    log boundary and before every checkpoint, so a NaN state is never saved.
    """

    def __init__(self, run: run_files.RunDir, batch_size: int, bar, start: int):
        self.run, self.batch_size, self.bar = run, batch_size, bar
        self.pending: list[dict] = []  # device arrays: read back only at boundaries, never blocking a step
        self._records: list[dict] = []  # host floats of the pending steps already checked
        self._t, self._step = time.perf_counter(), start

    def check(self, step: int) -> None:
        fresh = [{k: float(v) for k, v in r.items()} for r in jax.device_get(self.pending)]
        self.pending = []
        _check_finite(fresh, step - len(fresh))
        self._records += fresh

    def flush(self, step: int) -> None:
        self.check(step)
        records, self._records = self._records, []
        if not records:
            return
        now = time.perf_counter()
        rate = (step - self._step) * self.batch_size / max(now - self._t, 1e-9)
        self._t, self._step = now, step
        self.run.log({"step": step, "split": "train", **window_summary(records), "samples_per_s": rate})
        self.bar.update(len(records))
        self.bar.set_postfix(loss=f"{records[-1]['loss']:.3f}", samples_s=f"{rate:,.0f}")


def _finished_results(run: run_files.RunDir, cfg: Config) -> dict:
    """A finished run's results, from ``results.json`` and the final params; checkpoints untouched.

    A changed scoring config (eval.*, data.eval_*) re-scores the final params."""
    results = run.results()
    saved = run.config

    def scored_by(c: Config) -> tuple:  # what the run's own scores depend on (baselines are scored apart)
        return dataclasses.replace(c.eval, baselines=()), c.data.eval_splits, c.data.eval_seed

    scoring_same = scored_by(saved) == scored_by(cfg)
    if not scoring_same or "splits" not in results:
        results["splits"] = scoring.evaluate_variables(run.load_variables(), cfg, distributed.make_mesh(),
                                                       scoring.open_eval_stores(cfg))
        run.write_config(cfg)
        run.write_results(results)
    print(f"{cfg.train.name}: already finished ({run.path}); reporting its saved results", flush=True)
    return results


def train_and_evaluate(cfg: Config, *, progress: bool | None = None) -> dict:
    """Train ``cfg`` into its run directory, evaluate on every eval split, return results.

    Stopped early by ``train.stop_after``, the result has ``stopped_at`` and no ``splits``.
    Stopped by a preemption notice (SIGTERM, or a first Ctrl-C) after the step in flight, it
    saves a checkpoint of that step and returns ``preempted_at`` (see ``preemption``).
    """
    distributed.initialize(cfg.dist)  # first: a multi-process job must join before JAX starts
    event_writers.check_log_to(cfg.train.log_to)
    run = check_run_dir(cfg)
    if run.finished:
        return _finished_results(run, cfg)
    t = _prepare(cfg, run, progress)
    end = min(t.steps, cfg.train.stop_after) if cfg.train.stop_after > 0 else t.steps
    stopped, notice = _run_steps(t, end)
    if stopped < end:
        run.close_event_writers()
        return _preempted(cfg, notice, stopped, t.steps, t.ckpt)
    if end < t.steps:
        print(f"{cfg.train.name}: stopped at step {end} of {t.steps} (train.stop_after={cfg.train.stop_after}); "
              "run the same command without train.stop_after (or with a larger one) to resume", flush=True)
        run.close_event_writers()
        return {"name": cfg.train.name, "stopped_at": end, "steps": t.steps}
    results: dict[str, Any] = {"name": cfg.train.name, "steps": t.steps, "train_goals": t.num_goals,
                               "resumed_from": t.start, "num_params": policy.count_params(t.state.params)}
    if t.val_set is not None:
        results["val"] = t.validate(t.steps)
    variables = {"params": t.state.params, "batch_stats": t.state.batch_stats}
    results["splits"] = scoring.evaluate_variables(variables, cfg, t.mesh, t.data.eval_stores)
    results["params_sha256"] = run.save_params(variables)
    run.write_results(results)
    run.close_event_writers()
    return results


@dataclasses.dataclass
class _Training:
    """One run between its setup and its results: what the step loop reads, and the state it advances."""

    cfg: Config
    run: run_files.RunDir
    data: Datasets
    mesh: Any
    steps: int
    num_goals: int
    start: int
    state: TrainState
    iterator: Any
    step_key: jax.Array
    compiled: Any
    ckpt: checkpointing.Checkpointer
    log: _TrainLog
    val_set: Any
    best: checkpointing.BestCheckpoint

    def validate(self, step: int) -> dict:
        res = _evaluate(self.state, self.cfg, self.mesh, self.data.train, self.val_set)
        self.run.log({"step": step, "split": "val", **scoring.headline(res)})
        self.best.offer(step, res, {"params": self.state.params, "batch_stats": self.state.batch_stats})
        return res


def _prepare(cfg: Config, run: run_files.RunDir, progress: bool | None) -> _Training:
    """Data, mesh, optimizer, the initial or restored state, the compiled step and the logs."""
    data = open_datasets(cfg)
    mesh = distributed.make_mesh(fsdp=cfg.train.fsdp)
    local_batch = distributed.check_batch_size(cfg.train.batch_size, mesh)
    train_ds = pipeline.train_dataset(
        data.train, cfg.sampler, seed=data_seed(cfg), batch_size=local_batch,
        trajectories=data.train_trajectories,
        process_index=jax.process_index(), process_count=jax.process_count(),
        num_workers=cfg.data.num_workers, **scoring.pixel_kwargs(cfg, data.train), **sampling_kwargs(cfg, data),
    )
    num_goals = pipeline.num_usable_goals(data.train, cfg.sampler, data.train_trajectories)
    steps = total_steps(cfg, num_goals)
    tx = optim.make_optimizer(cfg.optim, steps)
    iterator = iter(train_ds)
    example = pipeline.example_batch(data.train, cfg.sampler, local_batch, **scoring.pixel_kwargs(cfg, data.train))
    ckpt = checkpointing.Checkpointer(run.path / "checkpoints", max_to_keep=cfg.train.keep_checkpoints)
    try:
        with one_off_setup():
            init_key, step_key = jax.random.split(jax.random.key(cfg.train.seed))
            state = init_train_state(init_key, example, cfg.model, tx, mesh)
            state, iterator = resume_or_init(ckpt, state, iterator, cfg)
    except BaseException:
        ckpt.close()
        raise
    start = int(jax.device_get(state.step))
    run.write_config(cfg)  # the command is accepted: record what runs
    # The steps past the restored checkpoint run again: their records from the killed run go.
    logged = ckpt.log_bytes(start) if start else 0
    if logged is not None:
        run.rewind_log(logged)
    if distributed.is_primary():
        run.event_writers = event_writers.open_event_writers(cfg.train.log_to, run.path, purge_step=start + 1,
                                                             config=dataclasses.asdict(cfg))
    # The text-blind control's batches get their zero instruction on the host (``_run_steps``), so
    # that it runs (and reuses) the policy's very program.
    compiled = compile_train_step(cfg, tx, mesh, state, example, step_key, text_blind=False)
    show = (cfg.train.progress if progress is None else progress) and distributed.is_primary()
    log = _TrainLog(run, cfg.train.batch_size, run_files.progress_bar(
        total=steps, initial=start, enabled=show, desc=cfg.train.name), start)
    val_set = pipeline.build_eval_set(
        data.train, cfg.sampler, seed=cfg.data.eval_seed, trajectories=data.val_trajectories
    ) if len(data.val_trajectories) else None
    return _Training(cfg, run, data, mesh, steps, num_goals, start, state, iterator, step_key, compiled, ckpt,
                     log, val_set, _best_checkpoint(run, cfg, val_set))


def _run_steps(t: _Training, end: int) -> tuple[int, preemption.PreemptionNotice]:
    """Steps ``t.start + 1 .. end``, logging, validating and checkpointing on their schedules;
    returns the step reached (``end``, or the one a preemption notice stopped after) and the notice.
    The last step reached is always checkpointed."""
    cfg, train = t.cfg, t.cfg.train
    data_sharding = distributed.batch_sharded(t.mesh)

    def reported(done: int) -> bool:  # a step whose metrics are logged or checked before a save
        return (done % train.log_every == 0 or done == end
                or bool(train.checkpoint_every and done % train.checkpoint_every == 0))

    stopped = end
    profiler = profiling.StepProfiler(profile_window(cfg), t.run.path / "profile", enabled=distributed.is_primary())
    try:
        with preemption.notice() as notice:
            for step in range(t.start, end):
                done = step + 1
                profiler.before_step(step)
                with profiling.annotate("data wait"):
                    host = next(t.iterator)
                    if train.text_blind:
                        host = host._replace(text=np.zeros_like(host.text))
                    batch = distributed.to_global(host, data_sharding)
                with profiling.annotate("step"):
                    before = snapshot(t.state.params) if reported(done) else None
                    t.state, m = t.compiled(t.state, batch, t.step_key)
                    if before is not None:
                        m = {**m, **_norms(t.state.params, before)}
                profiler.after_step(done, t.state)
                t.log.pending.append(m)
                if done % train.log_every == 0 or done == end:
                    t.log.flush(done)
                if t.val_set is not None and train.eval_every and done % train.eval_every == 0 and done < t.steps:
                    t.validate(done)
                if train.checkpoint_every and done % train.checkpoint_every == 0 and done < t.steps:
                    t.log.check(done)
                    t.ckpt.save(done, t.state, t.iterator, cfg, t.run.log_bytes())
                if _stop_for_notice(notice, done, train.log_every):
                    stopped = done
                    t.log.flush(done)  # the partial log window too: the resumed run will not replay it
                    break
            t.log.check(stopped)
            t.ckpt.save(stopped, t.state, t.iterator, cfg, t.run.log_bytes())
    finally:
        profiler.stop()  # a window cut short (stop_after, preemption, an error) still writes its trace
        t.log.bar.close()
        t.ckpt.close()  # waits for a save in flight, so an error never leaves half a checkpoint
    return stopped, notice


def _evaluate(state: TrainState, cfg: Config, mesh, store: FeatureStore, eval_set) -> dict:
    variables = {"params": state.params, "batch_stats": state.batch_stats}
    return scoring.score_eval_set(policy_predictor(variables, cfg, mesh), store, eval_set, cfg, across_processes=True)


# ----------------------------------------------------------------------------- resume, preemption, best


def resume_or_init(ckpt: checkpointing.Checkpointer, state: TrainState, iterator, cfg: Config):
    """Where a run starts, in this order (the one place the precedence is decided):

    1. this run's own newest intact checkpoint (state and data iterator; a damaged newest one
       falls back to the previous with a warning, a checkpoint of another config is an error);
    2. else ``train.init_from``: that finished run's final params and BatchNorm statistics
       (``params.safetensors``, or its ``best/`` folder's) with the optimizer state, the step
       and the data iterator fresh, as ``checkpointing.init_from_params`` checks;
    3. else the fresh ``state`` (from scratch).

    So a preempted fine-tuning run resumes from its own checkpoint and never re-applies
    ``init_from``; ``init_from`` is not a resumable key (the params a run started from are part of
    what it trains), so changing it on an existing run is a ``CheckpointMismatchError``.
    """
    state, iterator = ckpt.restore_latest(state, iterator, cfg)
    if ckpt.latest_step() is not None or not cfg.train.init_from:
        return state, iterator
    state, digest = checkpointing.init_from_params(state, cfg.train.init_from)
    print(f"{cfg.train.name}: fine-tuning from {checkpointing.init_source(cfg.train.init_from)} "
          f"(params sha256 {digest[:12]}); optimizer and data order fresh", flush=True)
    return state, iterator


def _best_checkpoint(run: run_files.RunDir, cfg: Config, val_set) -> checkpointing.BestCheckpoint:
    metric = cfg.train.best_metric
    if metric and val_set is None:
        warnings.warn(f"train.best_metric={metric}: no validation trajectories in {cfg.data.train_split} "
                      "(data.val_fraction too small for this store); no best/ checkpoint is kept", stacklevel=2)
        metric = ""
    return checkpointing.BestCheckpoint(run.path, metric, writer=distributed.is_primary())


def _stop_for_notice(notice: preemption.PreemptionNotice, done: int, every: int) -> bool:
    """Whether the loop stops after step ``done`` for a preemption notice.

    One process: as soon as the handler set the flag (a Python bool: reading it syncs nothing).
    Several: every process must stop after the same step, or the next collective hangs on the
    ones that went on, and a notice may reach one host only; so the processes compare their
    flags every ``every`` steps (the log boundary, an all-gather of one bool) and all stop when
    any was told to. A notice then waits at most ``every`` steps.
    """
    if jax.process_count() == 1:
        return notice.requested
    return done % every == 0 and distributed.any_process(notice.requested)


def _preempted(cfg: Config, notice: preemption.PreemptionNotice, step: int, steps: int,
               ckpt: checkpointing.Checkpointer) -> dict:
    where = ckpt.directory / str(step)
    what = notice.signal_name or "a preemption notice on another process"
    print(f"{cfg.train.name}: {what} received: stopped at step {step} of {steps}, checkpoint saved "
          f"at step {step} in {where}; run the same command to resume", flush=True)
    return {"name": cfg.train.name, "preempted_at": step, "steps": steps, "checkpoint": str(where)}
