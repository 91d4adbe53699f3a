"""``python -m urbannav_jax.extract`` / ``urbannav extract``: flags -> ``ExtractOptions`` -> ``extract``."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from urbannav_jax.errors import ArgumentParser
from urbannav_jax.extract.options import ExtractOptions
from urbannav_jax.extract.pipeline import extract
from urbannav_jax.extract.shards import parse_shard


def _size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected H,W (two integers), got {text!r}") from None
    if h < 1 or w < 1:
        raise argparse.ArgumentTypeError(f"expected positive H,W, got {text!r}")
    return h, w


def _optional_size(text: str) -> tuple[int, int] | None:
    return None if text.lower() == "none" else _size(text)


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _split_arg(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=FILE (e.g. train=splits/train.pkl), got {text!r}")
    return name, Path(path)


def build_parser(prog: str = "urbannav extract") -> argparse.ArgumentParser:
    p = ArgumentParser(prog=prog, description="Encode an official-layout UrbanNav dataset into feature "
                       "stores <out>/<split>/ (resumable: rerun the same command after an interruption).")
    p.add_argument("--data", required=True, type=Path, help="dataset folder, one sub-folder per trajectory")
    p.add_argument("--split", required=True, action="append", type=_split_arg, metavar="NAME=FILE",
                   help="a split file (pickle or text) and the store name it becomes; repeatable")
    p.add_argument("--text-encoder", required=True, type=Path, help="CLIP checkpoint directory (with tokenizer)")
    p.add_argument("--vision-encoder", required=True, type=Path, help="DINOv2 checkpoint directory")
    p.add_argument("--out", required=True, type=Path, help="stores go to OUT/<split>/")
    p.add_argument("--crop", type=_size, default=(350, 630), metavar="H,W", help="centre crop (default 350,630)")
    p.add_argument("--resize", type=_optional_size, default=(360, 640), metavar="H,W|none",
                   help="resize frames of another size to this first (default 360,640, the source size)")
    p.add_argument("--pool-grid", type=_optional_size, default=None, metavar="H,W",
                   help="also store the patch tokens average-pooled to this grid (default: CLS only)")
    p.add_argument("--frames", type=_positive_int, default=None, metavar="S", dest="frame_size",
                   help="also store every frame's pixels as the authors' current frame: their centre crop "
                        "squashed to SxS uint8 RGB (e.g. 224, for the film_image model)")
    p.add_argument("--batch-size", type=int, default=64, help="frames per batch over all devices (default 64)")
    p.add_argument("--text-batch-size", type=int, default=256)
    p.add_argument("--dtype", choices=("float32", "bfloat16"), default="float32", help="encoder compute dtype")
    p.add_argument("--strict", action="store_true", help="stop at the first problem instead of skipping")
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1),
                   help="threads decoding frames and checking trajectories")
    p.add_argument("--images", choices=("header", "decode", "none"), default="header",
                   help="validation's image check (default header; undecodable frames are caught while encoding)")
    p.add_argument("--allow-missing-frames", action="store_true",
                   help="keep trajectories with undecodable frames; those frames get frame_valid=0")
    p.add_argument("--restart", action="store_true", help="discard unfinished work and rebuild existing stores")
    p.add_argument("--shard", default=None, metavar="I/N",
                   help="extract only job I's share of every split (0-based: 0 <= I < N, like jax.process_index(); "
                        "e.g. --shard $SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT with --array=0-(N-1)) into "
                        "OUT/<split>.part-I-of-N/; then `urbannav merge-stores --out OUT` joins the parts")
    p.add_argument("--distributed", action="store_true",
                   help="call jax.distributed.initialize() first (SLURM, Open MPI or TPU detect the rest): each "
                        "process then extracts its own shard, process_index/process_count, unless --shard is given")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def options_from_args(argv: Sequence[str] | None, parser: argparse.ArgumentParser) -> ExtractOptions:
    args = parser.parse_args(argv)
    return _options(args, parser)


def _options(args: argparse.Namespace, parser: argparse.ArgumentParser) -> ExtractOptions:
    splits: dict[str, Path] = {}
    for name, path in args.split:
        if name in splits:
            parser.error(f"--split {name}: given twice")
        splits[name] = path
    return ExtractOptions(
        data_dir=args.data, splits=splits, text_encoder=args.text_encoder, vision_encoder=args.vision_encoder,
        out=args.out, crop=args.crop, resize=args.resize, pool_grid=args.pool_grid, batch_size=args.batch_size,
        text_batch_size=args.text_batch_size, dtype=args.dtype, strict=args.strict, workers=args.workers,
        restart=args.restart, allow_missing_frames=args.allow_missing_frames, image_check=args.images,
        progress=not args.no_progress, frame_size=args.frame_size,
        shard=None if args.shard is None else parse_shard(args.shard))


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (``python -m urbannav_jax.extract``, ``urbannav extract``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    options = _options(args, parser)
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    if args.distributed:
        import jax

        jax.distributed.initialize()
    try:
        extract(options)  # user errors reach errors.run_command: one line, exit 2, --debug for the traceback
    except KeyboardInterrupt:
        print("\ninterrupted: finished trajectories are kept; rerun the same command to resume", file=sys.stderr)
        return 130
    return 0
