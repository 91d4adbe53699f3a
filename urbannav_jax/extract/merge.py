"""``urbannav merge-stores``: the finished parts of a sharded extraction -> one store per split.

    urbannav merge-stores --out data/urbannav [--split train ...] [--keep-parts]
        [--text-encoder DIR] [--data DIR] [--workers 8] [--no-progress]

The parts (``<out>/<split>.part-I-of-N/``, ``shards.py``) hold the visual features; the merge
is the assembly a single job ends with (``assemble.py``): poses and labels read from the dataset,
the parts' features in split order, the unique instructions encoded once by the text encoder the
parts record (checked by its hash). So the store, manifest hashes included, is byte-identical to a
single job's given the same command. Every part of every split is checked before anything is
written: all N present and finished, one run (equal parameters, plan and assembly options), each
trajectory in exactly one part. ``StoreWriter`` publishes the store by a rename once it is
complete; the parts are then removed, only after the new store's hashes verify (``--keep-parts``
leaves them). A rerun after that finds the store and only finishes removing what is left.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from urbannav_jax.data.store import MANIFEST, FeatureStore
from urbannav_jax.errors import ArgumentParser
from urbannav_jax.extract import shards
from urbannav_jax.extract.assemble import StoreEncoders, assemble
from urbannav_jax.extract.options import ExtractError, ExtractOptions
from urbannav_jax.extract.plan import SplitJob, differences
from urbannav_jax.extract.runner import directory_sha256
from urbannav_jax.extract.shards import PartRecord, Shard, members
from urbannav_jax.extract.workdir import Plan, WorkDir
from urbannav_jax.official.layout import Problem
from urbannav_jax.official.validate import ValidationReport

if TYPE_CHECKING:
    from urbannav_jax.encoders import TextEncoder


@dataclass(frozen=True)
class MergeOptions:
    out: Path  # the --out of the shard jobs
    splits: tuple[str, ...] = ()  # empty: every split with parts under ``out``
    text_encoder: Path | None = None  # default: the path the parts record (its hash must match)
    data_dir: Path | None = None  # default: the dataset the parts record
    workers: int = 4
    keep_parts: bool = False
    progress: bool = True


class _Part(NamedTuple):
    shard: Shard
    work: WorkDir
    params: dict
    plan: Plan
    report: ValidationReport
    record: PartRecord
    d_v: int
    done: set[str]  # trajectories whose feature files are there and whole
    failed: dict[str, list[Problem]]  # of this part, skipped while encoding


class _SplitMerge(NamedTuple):
    name: str
    parts: list[_Part]
    merged: bool  # the store exists, merged from these parts: only removing them is left


class PartsCache:
    """The finished trajectories of all parts, each read from the part that holds it."""

    def __init__(self, parts: Sequence[_Part]):
        self._owner = {t: p.work for p in parts for t in p.record.traj_ids}

    def load_features(self, traj_id: str) -> np.ndarray:
        return self._owner[traj_id].load_features(traj_id)

    def load_frames(self, traj_id: str) -> np.ndarray | None:
        return self._owner[traj_id].load_frames(traj_id)


def merge_parts(options: MergeOptions, *, log: Callable[[str], None] = print) -> dict[str, FeatureStore]:
    """Merge every requested split (see the module docstring); returns split -> merged store."""
    out = Path(options.out)
    found = shards.find_parts(out)
    names = list(options.splits) or sorted(found)
    if not names:
        raise ExtractError(f"--out {out}: no parts (<split>.part-I-of-N/) to merge")
    plans = [_check_split(out, name, found.get(name, {})) for name in names]  # everything before any work
    stores: dict[str, FeatureStore] = {}
    text_encoders: dict[tuple, _LoadedText] = {}
    for split in plans:
        store_path = out / split.name
        if not split.merged:
            _assemble(out, split, options, text_encoders, log)
            for p in split.parts:
                shards.mark_merged(p.work.path, store_path)
        else:
            log(f"{split.name}: {store_path} is already merged")
        store = FeatureStore.open(store_path)
        if split.parts and not options.keep_parts:
            store.verify()  # the parts go only once the store they became is known good
            for p in split.parts:
                # Renamed first: a removal cut short leaves no half part for the next merge to trip on.
                trash = p.work.path.with_name(f".{p.work.path.name}.removed")
                shutil.rmtree(trash, ignore_errors=True)
                os.replace(p.work.path, trash)
                shutil.rmtree(trash)
                report = shards.part_report_path(out, split.name, p.shard)
                report.unlink(missing_ok=True)
                report.with_suffix(".txt").unlink(missing_ok=True)
            log(f"{split.name}: removed the {len(split.parts)} parts")
        stores[split.name] = store
    return stores


def _check_split(out: Path, name: str, found: dict[Shard, Path]) -> _SplitMerge:
    store_path = out / name
    if not found:
        if (store_path / MANIFEST).is_file():
            return _SplitMerge(name, [], True)
        raise ExtractError(f"{out}: no parts of split {name!r} ({name}.part-I-of-N/) and no store {store_path}")
    counts = sorted({s.count for s in found})
    if len(counts) > 1:
        raise ExtractError(f"{out}: parts of split {name!r} from runs of {' and '.join(map(str, counts))} shards "
                           f"({', '.join(p.name for p in found.values())}); keep the parts of one run")
    n = counts[0]
    for i in range(n):
        if Shard(i, n) not in found:
            raise ExtractError(f"{out / f'{name}.part-{i}-of-{n}'}: missing (part {i} of {n}); run the extraction "
                               f"with --shard {i}/{n}")
    parts = [_read_part(found[Shard(i, n)], Shard(i, n)) for i in range(n)]
    first = parts[0]
    for p in parts[1:]:
        diff = differences(first.params, p.params)
        if diff:
            raise ExtractError(f"{p.work.path}: extracted with other parameters than {first.work.path.name} "
                               f"({'; '.join(diff)}); merge the parts of one run")
        if p.plan.to_json() != first.plan.to_json():
            raise ExtractError(f"{p.work.path}: another plan than {first.work.path.name} (the dataset or split "
                               "file changed between the shard runs); rerun all parts with --restart")
        ours, theirs = p.record, first.record
        if (ours.strict, ours.text_batch_size, ours.batch_size) != (theirs.strict, theirs.text_batch_size,
                                                                    theirs.batch_size):
            raise ExtractError(f"{p.work.path}: run with other --strict/--text-batch-size/--batch-size (or devices) "
                               f"than {first.work.path.name} ({ours.strict}/{ours.text_batch_size}/"
                               f"{ours.batch_size}, not {theirs.strict}/{theirs.text_batch_size}/{theirs.batch_size})"
                               "; merge the parts of one run")
        if p.d_v != first.d_v:
            raise ExtractError(f"{p.work.path}: {p.d_v}-d features, {first.work.path.name} has {first.d_v}")
    _check_coverage(name, parts)
    for p in parts:
        for t in p.record.traj_ids:
            if t not in p.done and t not in p.failed:
                raise ExtractError(f"{p.work.path} (part {p.shard.index} of {p.shard.count}): trajectory {t} has no "
                                   f"features (deleted or damaged); rerun its command with --shard {p.shard} to "
                                   "encode it again")
    exists = (store_path / MANIFEST).is_file()
    if exists:
        built = FeatureStore.open(store_path).manifest.get("source", {}).get("extraction")
        if built != first.params:
            diff = differences(built, first.params) if isinstance(built, dict) else ["not built by this extractor"]
            raise ExtractError(f"{store_path} exists, built with other parameters ({'; '.join(diff)}); move it "
                               "away to merge these parts")
    # A store with these parameters but a part not marked merged (extracted again with --restart) is rebuilt.
    return _SplitMerge(name, parts, exists and all(shards.is_merged(p.work.path) for p in parts))


def _read_part(path: Path, shard: Shard) -> _Part:
    where = f"{path} (part {shard.index} of {shard.count})"
    complete = shards.read_complete(path)
    if complete is None:
        raise ExtractError(f"{where}: not finished; rerun its command with --shard {shard}")
    params, plan, report = WorkDir(path).load()
    work = WorkDir(path, params.get("frame_size"))
    record = PartRecord.read(path)
    if record.shard != shard:
        raise ExtractError(f"{path}/shard.json: records shard {record.shard}, its folder name says {shard}")
    done, failed = work.finished(plan, complete["d_v"], repair=False)  # checking changes no part
    mine = set(record.traj_ids)
    return _Part(shard, work, params, plan, report, record, complete["d_v"], done & mine,
                 {t: ps for t, ps in failed.items() if t in mine})


def _check_coverage(name: str, parts: Sequence[_Part]) -> None:
    """Each planned trajectory in exactly one part, the part its share of the plan puts it in."""
    owner: dict[str, int] = {}
    for p in parts:
        for t in p.record.traj_ids:
            if t in owner:
                raise ExtractError(f"split {name}: trajectory {t} is in parts {owner[t]} and {p.shard.index} "
                                   f"of {p.shard.count} (overlapping parts)")
            owner[t] = p.shard.index
    plan = parts[0].plan
    for t in plan.traj_ids:
        if t not in owner:
            raise ExtractError(f"split {name}: trajectory {t} is in no part (missing trajectories)")
    for p in parts:
        want = tuple(plan.traj_ids[k] for k in members(plan.frame_counts, p.shard))
        if p.record.traj_ids != want:
            raise ExtractError(f"{p.work.path}: holds other trajectories than part {p.shard.index} of "
                               f"{p.shard.count}'s share of the plan; rerun its command with --shard {p.shard}")


def _assemble(out: Path, split: _SplitMerge, options: MergeOptions, text_encoders: dict,
              log: Callable[[str], None]) -> None:
    first = split.parts[0]
    params, record = first.params, first.record
    data_dir = Path(options.data_dir or params["dataset"])
    if not data_dir.is_dir():
        raise ExtractError(f"--data {data_dir}: not a directory (the dataset the parts were extracted from)")
    text = _text_encoder(options, params, record.text_batch_size, text_encoders)
    eopts = ExtractOptions(
        data_dir=data_dir, splits={split.name: Path(params["split_file"])}, text_encoder=Path(text.directory),
        vision_encoder=Path(params["vision_encoder"]["path"]), out=out, strict=record.strict,
        workers=options.workers, allow_missing_frames=params["allow_missing_frames"],
        image_check=params["image_check"], pose_stride=params["pose_stride"], progress=options.progress,
        frame_size=params.get("frame_size"), dtype=params["dtype"], text_batch_size=record.text_batch_size)
    job = SplitJob(split.name, Path(params["split_file"]), out / split.name, out / f"{split.name}.report.json",
                   first.work, params, first.plan, first.report)
    failed = {t: ps for p in split.parts for t, ps in p.failed.items()}
    encoders = StoreEncoders(params["vision_encoder"]["name"], first.d_v, text.encoder)
    store, report = assemble(job, encoders, eopts, failed, cache=PartsCache(split.parts))
    report.write(job.report_path)
    c = store.counts
    log(f"{split.name}: merged {len(split.parts)} parts into {job.store_path} ({c['trajectories']} trajectories, "
        f"{c['frames']} frames, {c['instructions']} unique instructions, {c['targets']} targets); "
        f"{len(report.bad)} of {len(report.good) + len(report.bad)} trajectories skipped (see {job.report_path})")


class _LoadedText(NamedTuple):
    directory: Path
    encoder: TextEncoder


def _text_encoder(options: MergeOptions, params: dict, batch_size: int, cache: dict) -> _LoadedText:
    """The parts' text encoder (or ``--text-encoder``), refused unless its files hash as recorded."""
    recorded = params["text_encoder"]
    directory = Path(options.text_encoder or recorded["path"])
    key = (str(directory), params["dtype"], batch_size)
    if key not in cache:
        if not directory.is_dir():
            raise ExtractError(f"--text-encoder {directory}: not a checkpoint directory")
        if directory_sha256(directory) != recorded["sha256"]:
            raise ExtractError(f"--text-encoder {directory}: not the checkpoint the parts were extracted with "
                               f"(its files hash differently from {recorded['path']}'s)")
        from urbannav_jax.encoders import load_text_encoder

        cache[key] = _LoadedText(directory, load_text_encoder(directory, params["dtype"], batch_size=batch_size))
    return cache[key]


def build_parser(prog: str = "urbannav merge-stores") -> argparse.ArgumentParser:
    p = ArgumentParser(prog=prog, description="Join the finished parts of a sharded extraction "
                       "(<out>/<split>.part-I-of-N/, from `extract --shard I/N`) into one store per "
                       "split, <out>/<split>/, identical to what one job would have written.")
    p.add_argument("--out", required=True, type=Path, help="the --out of the shard jobs")
    p.add_argument("--split", action="append", default=[], metavar="NAME",
                   help="merge only this split (repeatable; default: every split with parts)")
    p.add_argument("--text-encoder", type=Path, default=None,
                   help="CLIP checkpoint directory (default: the one the parts record; its files must hash the same)")
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: the one the parts record)")
    p.add_argument("--workers", type=int, default=min(8, os.cpu_count() or 1), help="threads reading trajectories")
    p.add_argument("--keep-parts", action="store_true", help="leave the parts in place after the merge")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``urbannav merge-stores``; returns the exit status (input errors are ExtractError)."""
    args = build_parser().parse_args(argv)
    if args.workers < 1:
        raise ExtractError(f"--workers {args.workers}: expected a positive integer")
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    options = MergeOptions(out=args.out, splits=tuple(dict.fromkeys(args.split)), text_encoder=args.text_encoder,
                           data_dir=args.data, workers=args.workers, keep_parts=args.keep_parts,
                           progress=not args.no_progress)
    try:
        merge_parts(options)
    except KeyboardInterrupt:
        print("\ninterrupted: the parts are untouched; rerun the same command", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main)
