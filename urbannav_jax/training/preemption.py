"""A preemption notice (SIGTERM) as a flag the step loop reads between steps.

A cluster that reclaims a machine sends SIGTERM and, a grace period later, SIGKILL. The handler
only records the signal; the loop looks at ``notice.requested`` (a plain Python bool, so the
check costs no host-device sync) after each step, finishes that step, writes a checkpoint,
waits for the asynchronous save and returns a result marked preempted; the train command then
exits 0 and the same command resumes bit-identically.

SIGINT (Ctrl-C) is handled the same way the first time, so an interactive stop also leaves a
checkpoint of the step it reached; a second SIGINT restores Python's default and raises
``KeyboardInterrupt`` at once, for a user who does not want to wait for the save.

The handlers exist only inside ``notice()``; outside it (and in threads other than the main
one, where Python cannot install handlers) signals keep their previous behaviour.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from dataclasses import dataclass

SIGNALS: tuple[signal.Signals, ...] = (signal.SIGTERM, signal.SIGINT)


@dataclass
class PreemptionNotice:
    """Which signal asked the run to stop, if any; set by the handler, read by the loop."""

    signum: int | None = None

    @property
    def requested(self) -> bool:
        return self.signum is not None

    @property
    def signal_name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else ""


@contextlib.contextmanager
def notice(signals: tuple[signal.Signals, ...] = SIGNALS) -> Iterator[PreemptionNotice]:
    """Install flag-setting handlers for ``signals``; restore the previous handlers on exit."""
    flag = PreemptionNotice()
    if threading.current_thread() is not threading.main_thread():
        yield flag  # signal.signal works only in the main thread: no notice can arrive here
        return

    def handle(signum, frame):
        if signum == signal.SIGINT and flag.requested:  # the second Ctrl-C: stop now, no checkpoint
            signal.signal(signal.SIGINT, signal.default_int_handler)
            raise KeyboardInterrupt
        flag.signum = flag.signum if flag.requested else signum

    previous = {s: signal.signal(s, handle) for s in signals}
    try:
        yield flag
    finally:
        for s, h in previous.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)  # None: a handler installed from C
