"""Orbax checkpoints that hold the train state AND the Grain iterator state.

Restoring both gives an exact resume: the same batches in the same order, and (because step
randomness is ``fold_in(key, step)``) the same dropout masks, so a resumed run's final params
are bit-identical to an uninterrupted one. Saves are asynchronous; ``close`` waits for them, so
a run never exits with a half-written checkpoint.

A checkpoint that does not restore (truncated by a full disk, a killed copy) is not the end of a
run: ``restore_newest_intact`` tries the kept steps newest-first, warns about each one that fails
and resumes from the newest that restores. Damaged steps are never deleted; the trainer moves
them aside (``checkpoints-damaged/``) so the run can write those steps again.
"""

from __future__ import annotations

import json
import math
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import grain
import jax
import orbax.checkpoint as ocp
from safetensors.numpy import load_file, save_file

from urbannav_jax import atomic, run_files
from urbannav_jax import config as config_lib
from urbannav_jax.errors import UserError

T = TypeVar("T")
DAMAGED_DIR = "checkpoints-damaged"


class CheckpointMismatchError(UserError, RuntimeError):
    """A checkpoint (or run directory) that does not belong to the config being resumed."""


class NoRestorableCheckpointError(UserError, RuntimeError):
    """Every kept checkpoint of a run failed to restore."""


def mismatch_error(where: Path | str, what: str, changed: list[str], run_path: Path | str) -> CheckpointMismatchError:
    return CheckpointMismatchError(
        f"{where}: {what} was written by a run with another config (differs in {', '.join(changed)}). "
        f"Use a new train.name, or delete {run_path} to start over."
    )


# ----------------------------------------------------------------------------- fallback


class Restored(NamedTuple):
    step: int
    value: Any
    damaged: tuple[int, ...]  # newer steps that failed to restore, newest first


def _reason(error: BaseException) -> str:
    text = str(error).strip().splitlines()
    return f"{type(error).__name__}: {text[0][:200]}" if text else type(error).__name__


def restore_newest_intact(steps: Sequence[int], restore: Callable[[int], T], *, where: str | Path,
                          fatal: tuple[type[BaseException], ...] = (CheckpointMismatchError,)) -> Restored | None:
    """``restore(step)`` for each step newest-first until one succeeds; None when there are no steps.

    A step that raises is reported with a warning naming it and skipped (never deleted); errors
    in ``fatal`` (a checkpoint of another run) propagate at once. If every step fails, the error
    names each step and why.
    """
    failures: list[tuple[int, str]] = []
    for step in sorted(steps, reverse=True):
        try:
            value = restore(step)
        except fatal:
            raise
        except Exception as e:  # noqa: BLE001 - any failure of one step means: try the previous one
            failures.append((step, _reason(e)))
            warnings.warn(f"{where}: checkpoint step {step} does not restore ({_reason(e)}); "
                          "trying the previous kept step", stacklevel=2)
            continue
        if failures:
            warnings.warn(f"{where}: resuming from checkpoint step {step}; damaged step(s) "
                          f"{', '.join(str(s) for s, _ in failures)} skipped", stacklevel=2)
        return Restored(step, value, tuple(s for s, _ in failures))
    if failures:
        detail = "; ".join(f"step {s}: {r}" for s, r in failures)
        raise NoRestorableCheckpointError(
            f"{where}: no kept checkpoint restores ({detail}). Delete the directory to train from scratch."
        )
    return None


# ----------------------------------------------------------------------------- the checkpointer


class Checkpointer:
    def __init__(self, directory: Path, max_to_keep: int = 2):
        # Orbax reads and writes step folders relative to this path only, so a moved run resumes.
        self.directory = Path(directory).absolute()
        self._max_to_keep = max_to_keep
        self._mngr = self._open()

    def _open(self) -> ocp.CheckpointManager:
        return ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=self._max_to_keep, create=True)
        )

    def save(self, step: int, state: Any, iterator, cfg: config_lib.Config, log_bytes: int | None = None) -> None:
        """``log_bytes``: the size of the run's metrics log when this step is saved, which a resume
        from this step cuts the log back to (the records after it are written again)."""
        if self._mngr.latest_step() == step:
            return
        meta = {"step": step, "config": config_lib.to_dict(cfg)}
        if log_bytes is not None:
            meta["log_bytes"] = log_bytes
        self._mngr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=grain.checkpoint.CheckpointSave(iterator),
                meta=ocp.args.JsonSave(meta),
            ),
        )

    def log_bytes(self, step: int) -> int | None:
        """The metrics log's size recorded with the checkpoint at ``step`` (None: not recorded)."""
        saved = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        return saved.get("log_bytes")

    def _restore_step(self, step: int, state: Any, iterator, cfg: config_lib.Config):
        saved = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        changed = run_files.config_changes(saved["config"], cfg)
        if changed:
            raise mismatch_error(self.directory, f"the checkpoint at step {step}", changed, self.directory.parent)
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=getattr(a, "sharding", None)), state
        )
        restored = self._mngr.restore(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardRestore(abstract),
                data=grain.checkpoint.CheckpointRestore(iterator),
            ),
        )
        new_state = type(state)(*restored["state"]) if isinstance(state, tuple) else restored["state"]
        return new_state, restored["data"]

    def restore_latest(self, state: Any, iterator, cfg: config_lib.Config):
        """(state, iterator) from the newest checkpoint that restores, or the inputs unchanged if none.

        A checkpoint written under another config is an error, not a silent mix of two runs.
        Damaged newer steps are moved to ``<run>/checkpoints-damaged/`` (kept for inspection) so
        the resumed run can save those steps again.
        """
        found = restore_newest_intact(self._mngr.all_steps(), lambda s: self._restore_step(s, state, iterator, cfg),
                                      where=self.directory)
        if found is None:
            return state, iterator
        if found.damaged:
            self._set_aside(found.damaged)
        return found.value

    def _set_aside(self, steps: tuple[int, ...]) -> None:
        from urbannav_jax import distributed

        self._mngr.close()
        if not distributed.is_primary():  # one process renames on the shared storage, the rest wait
            distributed.barrier("checkpoints-set-aside")
            self._mngr = self._open()
            return
        target = self.directory.parent / DAMAGED_DIR
        target.mkdir(exist_ok=True)
        for step in steps:
            src, dst = self.directory / str(step), target / str(step)
            n = 0
            while dst.exists():
                n += 1
                dst = target / f"{step}.{n}"
            src.rename(dst)
            warnings.warn(f"{src}: damaged checkpoint moved to {dst} (not deleted)", stacklevel=3)
        distributed.barrier("checkpoints-set-aside")
        self._mngr = self._open()

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()


# ----------------------------------------------------------------------------- the best checkpoint

BEST_DIR = "best"
BEST_RECORD = "best.json"
# Validation metrics (docs/REFERENCE.md, "Metrics") -> whether a lower value is better.
LOWER_IS_BETTER = {"AOE": True, "MAOE": True, "ADE": True, "MADE": True, "WF": True, "arrival_acc": False}


class BestRecord(NamedTuple):
    step: int
    metric: str  # a key of LOWER_IS_BETTER, scored ("exact" mode) on the validation split
    value: float
    params_sha256: str  # digest of best/params.safetensors (run_files.params_digest)


def read_best(run_path: Path | str) -> BestRecord | None:
    """The recorded best of a run (``<run>/best/best.json``), or None if it never kept one."""
    path = Path(run_path) / BEST_DIR / BEST_RECORD
    if not path.is_file():
        return None
    return BestRecord(**json.loads(path.read_text(encoding="utf-8")))


class BestCheckpoint:
    """``<run>/best/``: the params of the best validation so far and ``best.json`` describing them.

    Not an orbax checkpoint: the best params are a deliverable (exported, fine-tuned from), not
    a resume point, so they are stored like a finished run's (``params.safetensors``, the
    "/"-joined variables) and ``init_from=<run>/best`` or the exporter can read them the same way.
    Atomic: the params file is replaced first, then ``best.json`` (the commit) records its
    step, value and digest. A run killed between the two leaves a params file newer than the
    record; that cannot outlive the resume, because the step whose validation wrote it comes
    after the newest checkpoint (validation precedes the checkpoint of its step) and replays
    bit-identically, with the same value, which beats the recorded one and rewrites both.
    The recorded value persists the comparison across resumes: only a strictly better value
    replaces it. A record of another metric (``train.best_metric`` changed) restarts the race.
    """

    def __init__(self, run_path: Path, metric: str, *, writer: bool = True):
        self.metric, self.writer = metric, writer
        self.directory = Path(run_path) / BEST_DIR
        self.best = read_best(run_path) if metric else None
        if self.best is not None and self.best.metric != metric:
            warnings.warn(f"{self.directory / BEST_RECORD}: records the best {self.best.metric}; "
                          f"train.best_metric={metric} starts a new comparison", stacklevel=2)
            self.best = None

    def better(self, value: float) -> bool:
        if not self.metric or not math.isfinite(value):
            return False
        if self.best is None:
            return True
        return value < self.best.value if LOWER_IS_BETTER[self.metric] else value > self.best.value

    def offer(self, step: int, val_result: dict, variables: dict) -> bool:
        """Keep ``variables`` if this validation (``scoring.score`` output) beats the best so far."""
        if not self.metric:
            return False
        value = float(val_result["exact"][self.metric])
        if not self.better(value):
            return False
        flat = run_files.flatten_variables(variables)
        record = BestRecord(step, self.metric, value, run_files.params_digest(flat))
        if self.writer:
            with atomic.replacing(self.directory / run_files.PARAMS_FILE) as tmp:
                save_file(flat, str(tmp), metadata={"sha256": record.params_sha256})
            atomic.write_text(self.directory / BEST_RECORD, json.dumps(record._asdict(), indent=2))
        self.best = record
        return True


# ----------------------------------------------------------------------------- init_from


class InitFromError(UserError, ValueError):
    """``train.init_from`` names no params, or params this config's model cannot take."""


def init_source(init_from: str) -> Path:
    """The params file ``train.init_from`` names: ``<dir>/params.safetensors`` of a finished run
    (or of its ``best/`` folder). An unfinished run is an error rather than a silent pick of one
    of its checkpoints: a checkpoint also holds an optimizer state of the other run's config."""
    where = f"train.init_from={init_from}"
    path = Path(init_from)
    if not path.is_dir():
        raise InitFromError(f"{where}: no such directory (expected a finished run directory or its best/ folder)")
    file = path / run_files.PARAMS_FILE
    if not file.is_file():
        hint = " (the run has not finished: finish it, or use its best/ folder)" if (path / "checkpoints").is_dir() \
            else ""
        raise InitFromError(f"{where}: no {run_files.PARAMS_FILE}{hint}")
    return file


def _named_leaves(tree: Any, prefix: str) -> tuple[list[str], list[Any], Any]:
    leaves, treedef = jax.tree_util.tree_flatten_with_path(tree)
    names = [prefix + "/".join(str(getattr(k, "key", getattr(k, "idx", k))) for k in path) for path, _ in leaves]
    return names, [leaf for _, leaf in leaves], treedef


def init_from_params(state: Any, init_from: str) -> tuple[Any, str]:
    """``state`` with its params and BatchNorm statistics replaced by those ``init_from`` names.

    The step and the optimizer state stay as given (fresh), and the data iterator is the caller's
    (fresh): fine-tuning starts its own schedule at step 0. Every array must have this config's
    shape (a dtype differing is cast: the model's precision is this config's); the first param
    that does not fit is named in a one-line error. Returns (new state, the source file's digest).
    """
    file = init_source(init_from)
    try:
        flat = load_file(str(file))
    except Exception as e:  # noqa: BLE001 - safetensors' message names neither the file nor the fix
        raise InitFromError(f"train.init_from={init_from}: {file} is not a readable safetensors file ({e})") from None
    digest, replaced = run_files.params_digest(flat), {}
    for part in ("params", "batch_stats"):
        names, leaves, treedef = _named_leaves(getattr(state, part), f"{part}/")
        new = []
        for name, leaf in zip(names, leaves, strict=True):
            if name not in flat:
                raise InitFromError(f"train.init_from={init_from}: {file} has no {name} (shape {tuple(leaf.shape)} "
                                    "in this config): another model")
            if tuple(flat[name].shape) != tuple(leaf.shape):
                raise InitFromError(f"train.init_from={init_from}: {name} has shape {tuple(flat[name].shape)} there "
                                    f"but {tuple(leaf.shape)} in this config")
            new.append(jax.device_put(flat[name].astype(leaf.dtype), getattr(leaf, "sharding", None)))
        replaced[part] = jax.tree_util.tree_unflatten(treedef, new)
        flat = {k: v for k, v in flat.items() if k not in set(names)}
    if flat:
        extra = sorted(flat)[0]
        raise InitFromError(f"train.init_from={init_from}: {extra} (shape {tuple(flat[extra].shape)}) there has "
                            "no place in this config's model: another model")
    return state._replace(**replaced), digest
