"""A ``jax.profiler`` trace of a window of training steps (``train.profile=START:STOP``).

The trace goes to ``<run>/profile/plugins/profile/<timestamp>/``, the layout xprof and
TensorBoard's profile plugin read (``pip install 'urbannav-jax[profile]'``, then
``xprof --logdir <run>/profile`` or ``tensorboard --logdir <run>/profile``). Inside the
compiled step the ops carry the named scopes ``forward``, ``loss``, ``backward`` (XLA names the
transposed forward ops ``transpose(jvp(forward))``) and ``optimizer``; on the host the loop
marks ``data wait`` (the next batch from the Grain iterator and its transfer) and ``step``
(dispatching the compiled step) for every step in the window.

Tracing costs host time, so only the window is traced: the steps before it run unobserved,
and the trace stops after the window's last step has finished on the device (its state is
waited for), so the last step is whole in the trace.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax


class StepProfiler:
    """Starts a trace before step ``start`` (0-based: ``start`` steps are done) and stops it
    once step ``stop`` is done. ``window=None``: every call is a no-op."""

    def __init__(self, window: tuple[int, int] | None, directory: Path, enabled: bool = True):
        self.window, self.directory = (window if enabled else None), Path(directory)
        self.active = False

    def before_step(self, step: int) -> None:
        """Called with the number of steps done before the one about to run."""
        if self.window is None or self.active:
            return
        start, stop = self.window
        if start <= step < stop:  # a run resumed inside the window traces the rest of it
            self.directory.mkdir(parents=True, exist_ok=True)
            jax.profiler.start_trace(str(self.directory))
            self.active = True

    def after_step(self, done: int, state: Any) -> None:
        if self.active and done >= self.window[1]:
            self.stop(state)

    def stop(self, state: Any = None) -> None:
        if not self.active:
            return
        if state is not None:
            jax.block_until_ready(state)
        jax.profiler.stop_trace()
        self.active = False
        print(f"profile of steps {self.window[0] + 1}..{self.window[1]} written to {self.directory} "
              f"(open with: xprof --logdir {self.directory})", flush=True)


def annotate(name: str):
    """A host-side span in the trace (free when no trace is being taken)."""
    return jax.profiler.TraceAnnotation(name)
