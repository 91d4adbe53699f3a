"""Huge pages for the host allocator of a training process (Linux, glibc 2.35 and later).

XLA:CPU allocates a step's large buffers (activations, their gradients, a convolution's
patches) afresh on every execution. glibc serves any allocation over 32 MiB with its own
``mmap`` and returns it to the kernel on free, so the next step touches fresh pages again:
one page fault per 4 KiB. For the film_image policy at the authors' dims that is gigabytes a
step (its first GroupNorm's input alone is 103 MB at batch 16), and a single elementwise pass
over 103 MB took 48 ms fresh against 4 ms in place, 25,000 faults a call.
``glibc.malloc.hugetlb=1`` makes glibc ask for transparent huge pages on those mappings (the
kernel's ``madvise`` mode, the usual default): 2 MiB a fault, the same pass 9 ms, the
film_image step's forward and backward at batch 16 2.6-2.8 s -> 1.6-1.7 s (docs/performance.md).
The main job's small tensors are unaffected.

glibc reads its tunables only when a process starts, so the training commands re-execute
themselves once with the tunable added. ``URBANNAV_SYSTEM_MALLOC=1`` keeps the allocator as
it is (the benchmarks use it to time both). Stdlib only: this runs before numpy or jax load.
"""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

TUNABLE = "glibc.malloc.hugetlb=1"
OPT_OUT = "URBANNAV_SYSTEM_MALLOC"
THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def huge_pages_supported() -> bool:
    """Linux with glibc >= 2.35 (where the tunable exists) and transparent huge pages not off."""
    if sys.platform != "linux":
        return False
    lib, version = platform.libc_ver()
    try:
        major, minor = (int(v) for v in version.split(".")[:2])
    except ValueError:
        return False
    if lib != "glibc" or (major, minor) < (2, 35):
        return False
    try:
        return "[never]" not in THP_MODE.read_text()
    except OSError:
        return False


def environment_with_huge_pages(environ: dict[str, str]) -> dict[str, str] | None:
    """``environ`` with the tunable added, or None when it is there already or opted out."""
    tunables = environ.get("GLIBC_TUNABLES", "")
    if environ.get(OPT_OUT, "") not in ("", "0") or "glibc.malloc.hugetlb=" in tunables:
        return None
    return {**environ, "GLIBC_TUNABLES": f"{tunables}:{TUNABLE}" if tunables else TUNABLE}


def reexec_with_huge_pages() -> None:
    """Replace this process by itself under the tunable (once; a no-op where unsupported).

    Call it first thing in a command's process entry, before anything is read or written:
    the new process starts the same command line from the beginning."""
    env = environment_with_huge_pages(dict(os.environ))
    if env is None or not huge_pages_supported() or not getattr(sys, "orig_argv", None):
        return
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *sys.orig_argv[1:]], env)
