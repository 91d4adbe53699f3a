"""Which trajectories a shard job extracts, where its part lives, and what the part records.

``--shard I/N`` (0-based, as ``jax.process_index()``/``jax.process_count()``): every job
validates the whole split and so computes the same plan without talking to the others; job I
encodes the I-th of N contiguous runs of the plan's trajectories, balanced by frame count, into
``<out>/<split>.part-I-of-N/`` (a work directory, resumable as ``<out>/.<split>.extract/`` is).
Contiguous runs keep the merge a concatenation in split order, and the device batches are cut
from the whole plan's frame sequence (as a resume's are), so a merged store is byte-identical to
a single job's; only the batch straddling two runs is encoded by both neighbours.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np

from urbannav_jax import atomic
from urbannav_jax.extract.options import ExtractError, Shard

PART_SCHEMA = "urbannav-extract-part/1"
SHARD_FILE = "shard.json"  # written with the part: which shard, its trajectories, the assembly options
COMPLETE_FILE = "complete.json"  # written last, once every trajectory of the part is encoded or failed
MERGED_FILE = "merged.json"  # written by the merge once the store it went into is published
_PART_RE = re.compile(r"(?P<split>.+)\.part-(?P<index>\d+)-of-(?P<count>\d+)")


def parse_shard(text: str) -> Shard:
    """``"I/N"`` -> ``Shard(I, N)``; anything else is a one-line ExtractError."""
    i, sep, n = text.partition("/")
    try:
        shard = Shard(int(i), int(n)) if sep else None
    except ValueError:
        shard = None
    if shard is None or not 0 <= shard.index < shard.count:
        raise ExtractError(f"--shard {text}: expected I/N with 0 <= I < N (0-based, e.g. 0/4 .. 3/4), got {text!r}")
    return shard


def runtime_shard() -> Shard | None:
    """The shard of this JAX process when several run (``jax.distributed``), else None."""
    import jax

    count = jax.process_count()
    return Shard(jax.process_index(), count) if count > 1 else None


def assign(frame_counts: np.ndarray, count: int) -> np.ndarray:
    """(T,) the shard of each trajectory: the one holding its middle frame when the plan's frame
    sequence is cut into ``count`` equal runs. Non-decreasing, so every shard is contiguous."""
    counts = np.asarray(frame_counts, np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int64)
    total = max(int(counts.sum()), 1)
    return np.minimum((2 * starts + counts) * count // (2 * total), count - 1).astype(np.int64)


def members(frame_counts: np.ndarray, shard: Shard) -> list[int]:
    """Plan indices of the trajectories shard ``shard`` extracts, in split order."""
    return [int(k) for k in np.flatnonzero(assign(frame_counts, shard.count) == shard.index)]


def part_path(out: Path, split: str, shard: Shard) -> Path:
    return Path(out) / f"{split}.part-{shard.index}-of-{shard.count}"


def part_report_path(out: Path, split: str, shard: Shard) -> Path:
    """The shard's validation report, beside its part (the merged store's report is ``<split>.report.json``)."""
    return Path(out) / f"{split}.part-{shard.index}-of-{shard.count}.report.json"


def find_parts(out: Path) -> dict[str, dict[Shard, Path]]:
    """Every part directory under ``out``: split -> shard -> path."""
    found: dict[str, dict[Shard, Path]] = {}
    for p in sorted(Path(out).iterdir()) if Path(out).is_dir() else ():
        m = _PART_RE.fullmatch(p.name)
        if m and p.is_dir():
            found.setdefault(m["split"], {})[Shard(int(m["index"]), int(m["count"]))] = p
    return found


class PartRecord(NamedTuple):
    """``shard.json``: what a part holds and the options the merge must assemble it with."""

    shard: Shard
    traj_ids: tuple[str, ...]  # this part's trajectories, in split order
    # Options of the shard command that only the assembly uses (not in the work parameters): the
    # merge assembles with them, so it builds what a single job given the same command would.
    strict: bool
    text_batch_size: int
    batch_size: int  # frames per device batch (rounded to the devices): equal in every part for identical features

    def write(self, part: Path) -> None:
        atomic.write_text(Path(part) / SHARD_FILE, json.dumps(
            {"schema": PART_SCHEMA, "index": self.shard.index, "count": self.shard.count,
             "trajectories": list(self.traj_ids), "strict": self.strict, "text_batch_size": self.text_batch_size,
             "batch_size": self.batch_size}, indent=1))

    @classmethod
    def read(cls, part: Path) -> PartRecord:
        f = Path(part) / SHARD_FILE
        try:
            d = json.loads(f.read_text())
            if d.get("schema") != PART_SCHEMA:
                raise ValueError(f"schema {d.get('schema')!r}, expected {PART_SCHEMA!r}")
            return cls(Shard(int(d["index"]), int(d["count"])), tuple(str(t) for t in d["trajectories"]),
                       bool(d["strict"]), int(d["text_batch_size"]), int(d["batch_size"]))
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError) as e:
            raise ExtractError(f"{f}: not a part written by this extractor ({e})") from None


def mark_complete(part: Path, d_v: int, done: Sequence[str], failed: Sequence[str]) -> None:
    atomic.write_text(Path(part) / COMPLETE_FILE,
                      json.dumps({"schema": PART_SCHEMA, "d_v": int(d_v), "done": list(done), "failed": list(failed)}))


def read_complete(part: Path) -> dict | None:
    """``complete.json`` of a finished part, None while the part is unfinished."""
    f = Path(part) / COMPLETE_FILE
    if not f.is_file():
        return None
    try:
        d = json.loads(f.read_text())
        return {"d_v": int(d["d_v"]), "done": list(d["done"]), "failed": list(d["failed"])}
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise ExtractError(f"{f}: unreadable ({e}); rerun the part's --shard command to finish it again") from None


def mark_merged(part: Path, store: Path) -> None:
    atomic.write_text(Path(part) / MERGED_FILE, json.dumps({"schema": PART_SCHEMA, "store": str(store)}))


def is_merged(part: Path) -> bool:
    """Whether the merge already published the store this part went into (a part extracted again
    with --restart starts without the mark, so its next merge rebuilds the store)."""
    return (Path(part) / MERGED_FILE).is_file()
