"""Where a run's records go besides ``metrics.jsonl``: TensorBoard event files (``train.log_to``).

``metrics.jsonl`` is the run's own record (resume cuts it back, tools read it) and is always
written. ``train.log_to=tensorboard`` also writes every record as scalars into
``<run>/tensorboard/`` through tensorboardX (the ``tensorboard`` extra; it needs no TensorFlow),
so ``tensorboard --logdir runs/`` shows every run, a sweep's members included. ``auto`` (the
default) does so when tensorboardX is installed, ``jsonl`` never.

A record ``{"step": 100, "split": "train", "loss": 0.4, ...}`` becomes the scalars
``train/loss`` ... at step 100; non-numeric values are skipped.
"""

from __future__ import annotations

import importlib.util
import math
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
    """Before any work: an explicit ``tensorboard`` needs tensorboardX."""
    if log_to == "tensorboard" and not tensorboard_available():
        raise LogToError("train.log_to=tensorboard: tensorboardX is not installed "
                         "(pip install 'urbannav-jax[tensorboard]'), or set train.log_to=jsonl")


class TensorBoardWriter:
    """Scalars of each record into ``directory`` (tensorboardX event files)."""

    def __init__(self, directory: Path, purge_step: int | None = None):
        from tensorboardX import SummaryWriter

        # purge_step: a resumed run hides the events its killed predecessor wrote past the
        # restored checkpoint, as the metrics log is cut back (run_files.RunDir.rewind_log).
        self._writer = SummaryWriter(logdir=str(directory), purge_step=purge_step, flush_secs=30)

    def write(self, record: dict[str, Any]) -> None:
        step, split = record.get("step"), record.get("split", "train")
        if not isinstance(step, int):
            return
        for key, value in record.items():
            if key in ("step", "split") or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            if math.isfinite(value):
                self._writer.add_scalar(f"{split}/{key}", float(value), step)
        self._writer.flush()  # records come every log_every steps: a crash loses none of them

    def close(self) -> None:
        self._writer.close()


def open_event_writers(log_to: str, run_path: Path, purge_step: int | None = None) -> list[EventWriter]:
    check_log_to(log_to)
    if log_to == "tensorboard" or (log_to == "auto" and tensorboard_available()):
        return [TensorBoardWriter(run_path / EVENTS_DIR, purge_step)]
    return []
