"""Atomic file writes: a reader sees the old file or the new one, never half of either.

The one way this project writes a file that someone may read or resume from: write a hidden
temporary file beside the target, flush it to disk, then ``os.replace`` it over the target.
``replacing`` is the same for writers that want a path (safetensors, ``np.savez``), and
``replacing_dir`` the same for a whole output directory (a bundle, a replay, a run made by import),
and ``check_replaceable_dir`` the rule a command checks before it replaces one.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from pathlib import Path


def _umask() -> int:
    # os.umask can only be read by setting it; done once, at import, before any thread writes
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


# mkstemp / mkdtemp create 0600 files and 0700 folders; what this module writes gets the modes an
# ordinary open() or mkdir() would give under the process's umask (a bundle copied to a robot's
# user, review pages served by a web server, a run shared with a group).
_UMASK = _umask()
FILE_MODE, DIR_MODE = 0o666 & ~_UMASK, 0o777 & ~_UMASK


@contextlib.contextmanager
def replacing(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; when the block succeeds it replaces ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:  # whatever wrote it, its bytes are on disk before the rename
            os.fsync(f.fileno())
        os.chmod(tmp, FILE_MODE)
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    with replacing(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


@contextlib.contextmanager
def replacing_dir(path: str | os.PathLike) -> Iterator[Path]:
    """Yield an empty staging directory beside ``path``; when the block succeeds it takes
    ``path``'s place (an existing ``path`` moves aside first and is removed after the rename).

    On an exception the staging directory is removed and ``path`` is left as it was: a command
    that fails midway never leaves a directory mixing its output with an earlier one's. Callers
    check first that ``path`` is theirs to replace.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield staging
        os.chmod(staging, DIR_MODE)
        old = None
        if path.exists():
            old = path.with_name(f".{path.name}.old-{os.getpid()}")
            os.rename(path, old)
        try:
            os.rename(staging, path)
        except OSError:
            if old is not None:
                os.rename(old, path)
            raise
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)


def check_replaceable_dir(path: str | os.PathLike, is_ours: Callable[[Path], bool], *, what: str, option: str,
                          error: Callable[[str], Exception]) -> None:
    """Raise ``error(one line)`` unless ``path`` is new, an empty directory, or one that ``is_ours``
    says this command wrote earlier (a bundle, a replay, a review): only those may be replaced whole.
    Checked before any work, so a refused command has written nothing."""
    path = Path(path)
    if not path.exists():
        return
    if not path.is_dir():
        raise error(f"{option} {path}: is a file; expected an output directory")
    if any(path.iterdir()) and not is_ours(path):
        raise error(f"{option} {path}: exists, is not empty and is not {what}; refusing to replace it "
                    f"(remove it or choose another {option})")
