"""Split files: lists of trajectory ids, as pickles (the official release) or plain text.

The official splits are pickled Python lists of str. Pickles downloaded from the internet can
run arbitrary code when loaded with :func:`pickle.load`, so they are read with an unpickler that
refuses every global (no class, no function can be named): a list or tuple of str needs none.
A text split holds one id per line (blank lines ignored). The format is detected from the
content, not the file name.
"""

from __future__ import annotations

import io
import os
import pickle
from collections.abc import Iterable
from pathlib import Path
from typing import Literal

from urbannav_jax import atomic
from urbannav_jax.errors import UserError
from urbannav_jax.official.layout import is_valid_traj_id

_PICKLE_PROTO_OPCODE = 0x80  # every pickle of protocol >= 2 starts with PROTO


class SplitFileError(UserError, ValueError):
    """A split file that is not a list of trajectory ids."""


class _NoGlobalsUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str):  # noqa: D102 - refusing is the point
        raise pickle.UnpicklingError(
            f"refusing global {module}.{name}: a split holds only a list of str")

    def persistent_load(self, pid):
        raise pickle.UnpicklingError("refusing persistent id: a split holds only a list of str")


def load_split(path: str | os.PathLike[str]) -> list[str]:
    """Trajectory ids of a split file (pickle or text), in file order.

    Raises :class:`SplitFileError` naming the file for anything that is not a list of valid
    ids (an id must be a safe folder name, see ``layout.is_valid_traj_id``).
    """
    path = Path(path)
    if not path.is_file():
        raise SplitFileError(f"{path}: no such split file" + (" (a folder)" if path.is_dir() else ""))
    data = path.read_bytes()
    if not data:
        raise SplitFileError(f"{path}: empty file, expected a pickled list of ids or one id a line")
    if data[0] == _PICKLE_PROTO_OPCODE:
        ids, pickle_error = _unpickle(data)
        if ids is None:
            raise SplitFileError(f"{path}: {pickle_error}")
        return _checked(ids, path)
    ids, text_error = _parse_text(data)
    if ids is None:  # protocol 0 and 1 pickles have no PROTO opcode
        ids, pickle_error = _unpickle(data)
    if ids is None:
        raise SplitFileError(f"{path}: neither a text list of ids ({text_error}) "
                             f"nor a pickled list of ids ({pickle_error})")
    return _checked(ids, path)


def _unpickle(data: bytes) -> tuple[list | None, str]:
    try:
        value = _NoGlobalsUnpickler(io.BytesIO(data)).load()
    except Exception as e:  # any malformed pickle: report it, never crash with an opaque error
        return None, f"not a loadable pickle of a list of str: {e}"
    if not isinstance(value, (list, tuple)):
        return None, f"the pickle holds {type(value).__name__}, expected a list of str"
    return list(value), ""


def _parse_text(data: bytes) -> tuple[list[str] | None, str]:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        return None, f"not UTF-8 text at byte {e.start}"
    ids = []
    for line_no, line in enumerate(text.splitlines(), start=1):
        item = line.strip()
        if not item:
            continue
        if not is_valid_traj_id(item):
            return None, f"line {line_no}: {item[:40]!r} is not a valid trajectory id"
        ids.append(item)
    return ids, ""


def _checked(ids: list, path: Path) -> list[str]:
    for i, item in enumerate(ids):
        if not isinstance(item, str):
            raise SplitFileError(f"{path}: item {i} is {type(item).__name__}, expected str")
        if not is_valid_traj_id(item):
            raise SplitFileError(
                f"{path}: item {i} {item[:40]!r} is not a valid trajectory id "
                "(letters, digits, '_', '-', '.'; no separators, no leading '.')")
    return ids


def save_split(path: str | os.PathLike[str], ids: Iterable[str], *,
               format: Literal["pickle", "text"] | None = None) -> Path:
    """Write a split atomically; ``format`` defaults from the suffix (.pkl/.pickle = pickle)."""
    path = Path(path)
    ids = _checked(list(ids), path)
    if format is None:
        format = "pickle" if path.suffix in (".pkl", ".pickle") else "text"
    if format == "pickle":
        payload = pickle.dumps(ids, protocol=4)  # what the official files use
    elif format == "text":
        payload = "".join(f"{i}\n" for i in ids).encode("utf-8")
    else:
        raise ValueError(f"format: expected 'pickle' or 'text', got {format!r}")
    atomic.write_bytes(path, payload)
    return path
