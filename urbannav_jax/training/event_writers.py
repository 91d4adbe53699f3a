"""Where a run's records go besides ``metrics.jsonl``: TensorBoard or Weights & Biases (``train.log_to``).

``metrics.jsonl`` is the run's own record (resume cuts it back, tools read it) and is always
written. ``train.log_to=tensorboard`` also writes every record as scalars into
``<run>/tensorboard/`` through tensorboardX (the ``tensorboard`` extra; it needs no TensorFlow),
so ``tensorboard --logdir runs/`` shows every run, a sweep's members included. ``auto`` (the
default) does so when tensorboardX is installed, ``jsonl`` never.

``train.log_to=wandb`` logs the same scalars to Weights & Biases (the ``wandb`` extra) in
**offline** mode unless ``WANDB_MODE`` says otherwise: the run lands in ``<run>/wandb/`` and
``wandb sync`` uploads it later, so training never waits on a network or an account. The W&B run
id is the run directory's, so a resumed run continues the same W&B run; its steps past the
restored checkpoint were logged once already, and W&B keeps the first.

A record ``{"step": 100, "split": "train", "loss": 0.4, ...}`` becomes the scalars
``train/loss`` ... at step 100; non-numeric values are skipped.
"""

from __future__ import annotations

import importlib.util
import math
import os
import uuid
from pathlib import Path
from typing import Any, Protocol

from urbannav_jax.errors import UserError

EVENTS_DIR = "tensorboard"


class EventWriter(Protocol):
    def write(self, record: dict[str, Any]) -> None: ...

    def close(self) -> None: ...


class LogToError(UserError, ValueError):
    """``train.log_to`` asks for a writer whose package is not installed."""


def tensorboard_available() -> bool:
    return importlib.util.find_spec("tensorboardX") is not None


def check_log_to(log_to: str) -> None:
    """Before any work: an explicit ``tensorboard`` needs tensorboardX, ``wandb`` wandb."""
    if log_to == "tensorboard" and not tensorboard_available():
        raise LogToError("train.log_to=tensorboard: tensorboardX is not installed "
                         "(pip install 'urbannav-jax[tensorboard]'), or set train.log_to=jsonl")
    if log_to == "wandb" and importlib.util.find_spec("wandb") is None:
        raise LogToError("train.log_to=wandb: wandb is not installed (pip install 'urbannav-jax[wandb]'), "
                         "or set train.log_to=jsonl")


def scalars(record: dict[str, Any]) -> dict[str, float]:
    """A record's finite numbers as ``split/key`` scalars (the step and the split are not scalars)."""
    split = record.get("split", "train")
    return {f"{split}/{k}": float(v) for k, v in record.items()
            if k not in ("step", "split") and not isinstance(v, bool) and isinstance(v, (int, float))
            and math.isfinite(v)}


class TensorBoardWriter:
    """Scalars of each record into ``directory`` (tensorboardX event files)."""

    def __init__(self, directory: Path, purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        # purge_step: a resumed run hides the events its killed predecessor wrote past the
        # restored checkpoint, as the metrics log is cut back (run_files.RunDir.rewind_log).
        # tensorboardX names a file events.out.tfevents.<second>.<host>: two writers opened in the
        # same second (a sweep member's training, then its scoring) would write one file, the second
        # truncating the first. A unique suffix keeps each writer's events.
        self._writer = SummaryWriter(logdir=str(directory), purge_step=purge_step, flush_secs=30,
                                     filename_suffix=f".{os.getpid()}.{uuid.uuid4().hex[:8]}")

    def write(self, record: dict[str, Any]) -> None:
        step = record.get("step")
        if not isinstance(step, int):
            return
        for tag, value in scalars(record).items():
            self._writer.add_scalar(tag, value, step)
        self._writer.flush()  # records come every log_every steps: a crash loses none of them

    def close(self) -> None:
        self._writer.close()


class WandbWriter:
    """Scalars of each record to a W&B run kept in ``<run>/wandb/`` (offline unless WANDB_MODE is set)."""

    def __init__(self, run_path: Path, config: dict[str, Any] | None = None):
        import hashlib
        import os

        import wandb

        run_path = Path(run_path)
        run_id = hashlib.sha256(str(run_path.resolve()).encode()).hexdigest()[:16]
        self._run = wandb.init(project=os.environ.get("WANDB_PROJECT", "urbannav-jax"), name=run_path.name,
                               id=run_id, resume="allow", dir=str(run_path), config=config,
                               mode=os.environ.get("WANDB_MODE", "offline"), reinit="create_new")

    def write(self, record: dict[str, Any]) -> None:
        step = record.get("step")
        values = scalars(record)
        if isinstance(step, int) and values:
            self._run.log(values, step=step)

    def close(self) -> None:
        self._run.finish()


def open_event_writers(log_to: str, run_path: Path, purge_step: int | None = None,
                       config: dict[str, Any] | None = None) -> list[EventWriter]:
    check_log_to(log_to)
    if log_to == "wandb":
        return [WandbWriter(run_path, config)]
    if log_to == "tensorboard" or (log_to == "auto" and tensorboard_available()):
        return [TensorBoardWriter(run_path / EVENTS_DIR, purge_step)]
    return []
