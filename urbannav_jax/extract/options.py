"""What one extraction run depends on, what it returns, and its error."""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

from urbannav_jax.data.store import FeatureStore
from urbannav_jax.errors import UserError
from urbannav_jax.official.layout import DEFAULT_POSE_STRIDE
from urbannav_jax.official.splits import load_split
from urbannav_jax.official.validate import ValidationReport

_SPLIT_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")


class ExtractError(UserError, RuntimeError):
    """Bad input to the extraction or a work directory it cannot resume."""


class Shard(NamedTuple):
    """Job ``index`` of ``count`` (0 <= index < count): ``--shard I/N`` (``shards.parse_shard``)."""

    index: int
    count: int

    def __str__(self) -> str:
        return f"{self.index}/{self.count}"


@dataclass(frozen=True)
class ExtractOptions:
    """Everything one extraction run depends on; the CLI fills it from its flags."""

    data_dir: Path  # one folder per trajectory
    splits: Mapping[str, Path]  # store name -> split file (pickle or text), in run order
    text_encoder: Path  # CLIP checkpoint directory (with its tokenizer)
    vision_encoder: Path  # DINOv2 checkpoint directory
    out: Path  # stores go to <out>/<split>/
    crop: tuple[int, int] = (350, 630)  # centre crop (h, w) after the resize (docs/REFERENCE.md, 'Architecture')
    resize: tuple[int, int] | None = (360, 640)  # frames not of this size are resized first
    pool_grid: tuple[int, int] | None = None  # also store the patch tokens pooled to this grid
    batch_size: int = 64  # frames per device batch (rounded up to a multiple of the devices)
    text_batch_size: int = 256
    dtype: str = "float32"  # encoder compute dtype: "float32" or "bfloat16"
    strict: bool = False  # stop at the first problem instead of skipping the trajectory
    workers: int = 4  # threads decoding frames (and checking trajectories)
    restart: bool = False  # discard unfinished work and rebuild existing stores
    allow_missing_frames: bool = False  # keep trajectories with undecodable frames (frame_valid=0)
    image_check: str = "header"  # validation's image check: "header", "decode" or "none"
    pose_stride: int = DEFAULT_POSE_STRIDE
    progress: bool = True
    frame_size: int | None = None  # also store each frame's pixels, S x S (the authors' view, frames.py)
    # Extract only this job's share into <out>/<split>.part-I-of-N/ (shards.py); None: the whole
    # split, or this process's share when several JAX processes run.
    shard: Shard | None = None


@dataclass(frozen=True)
class SplitResult:
    store: FeatureStore | None  # None after a shard job: its part is at ``part`` (merge.py joins the parts)
    report: ValidationReport | None  # good = in the store; bad = every one skipped (None: no report file)
    frames_encoded: int  # by this run (0 when the store already existed)
    encode_seconds: float
    steady_frames_per_s: float  # after the first batch, which includes compilation (nan if < 2 batches)
    resumed_trajectories: int  # found finished in the work directory
    part: Path | None = None  # a shard job's finished part

    @property
    def frames_per_s(self) -> float:
        return self.frames_encoded / self.encode_seconds if self.encode_seconds > 0 else float("nan")


def check_inputs(options: ExtractOptions) -> None:
    """Fail before any work: missing folders, bad split files or names, impossible settings."""
    if not Path(options.data_dir).is_dir():
        raise ExtractError(f"--data {options.data_dir}: not a directory")
    if not options.splits:
        raise ExtractError("no --split NAME=FILE given")
    for name, f in options.splits.items():
        if not _SPLIT_NAME_RE.fullmatch(name):
            raise ExtractError(f"--split {name}=...: a split name is a folder name (letters, digits, '_', '-', '.')")
        if not Path(f).is_file():
            raise ExtractError(f"--split {name}={f}: no such file")
        load_split(f)  # a broken split file fails now, not after hours of encoding
    for flag, d in (("--text-encoder", options.text_encoder), ("--vision-encoder", options.vision_encoder)):
        if not Path(d).is_dir():
            raise ExtractError(f"{flag} {d}: not a checkpoint directory")
    if options.dtype not in ("float32", "bfloat16"):
        raise ExtractError(f"--dtype: expected float32 or bfloat16, got {options.dtype!r}")
    if options.batch_size < 1 or options.text_batch_size < 1 or options.workers < 1:
        raise ExtractError("--batch-size, --text-batch-size and --workers must be >= 1")
    if options.crop is None:
        raise ExtractError("--crop: a centre crop (h, w) is required (every batch has one frame size)")
    if options.shard is not None and not 0 <= options.shard.index < options.shard.count:
        raise ExtractError(f"--shard {options.shard.index}/{options.shard.count}: expected I/N with 0 <= I < N")
    if options.frame_size is not None and options.frame_size < 1:
        raise ExtractError(f"--frames: expected a positive pixel size (e.g. 224), got {options.frame_size}")
