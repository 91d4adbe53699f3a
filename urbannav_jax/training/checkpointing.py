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

import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

import grain
import jax
import orbax.checkpoint as ocp

from urbannav_jax import config as config_lib
from urbannav_jax.errors import UserError

T = TypeVar("T")
DAMAGED_DIR = "checkpoints-damaged"


class CheckpointMismatchError(UserError, RuntimeError):
    """A checkpoint (or run directory) that does not belong to the config being resumed."""


class NoRestorableCheckpointError(UserError, RuntimeError):
    """Every kept checkpoint of a run failed to restore."""


def config_changes(saved: dict, cfg: config_lib.Config) -> list[str]:
    """Dotted keys, other than the resumable ones, whose value differs between ``saved`` and ``cfg``."""
    resumable = config_lib.resumable_keys()
    now = {k: v for k, v, _ in config_lib.flat_items(cfg)}
    before = {k: v for k, v, _ in config_lib.flat_items(config_lib.from_dict(saved, "checkpoint"))}
    return sorted(k for k in now if k not in resumable and now[k] != before.get(k))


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

    def save(self, step: int, state: Any, iterator, cfg: config_lib.Config) -> None:
        if self._mngr.latest_step() == step:
            return
        self._mngr.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state),
                data=grain.checkpoint.CheckpointSave(iterator),
                meta=ocp.args.JsonSave({"step": step, "config": config_lib.to_dict(cfg)}),
            ),
        )

    def _restore_step(self, step: int, state: Any, iterator, cfg: config_lib.Config):
        saved = self._mngr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        changed = config_changes(saved["config"], cfg)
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
        self._mngr.close()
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
        self._mngr = self._open()

    def latest_step(self) -> int | None:
        return self._mngr.latest_step()

    def close(self) -> None:
        self._mngr.wait_until_finished()
        self._mngr.close()
