"""What a split needs: nothing (its store is finished), a resume, or validation and a fresh plan."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax import __version__
from urbannav_jax.data.store import MANIFEST, FeatureStore
from urbannav_jax.extract.options import ExtractError, ExtractOptions
from urbannav_jax.extract.parallel import ordered_threaded_map
from urbannav_jax.extract.runner import Encoders
from urbannav_jax.extract.shards import PartRecord, Shard, members, part_path, part_report_path
from urbannav_jax.extract.workdir import Plan, WorkDir
from urbannav_jax.official.layout import Kind, scan_frames
from urbannav_jax.official.splits import load_split
from urbannav_jax.official.validate import ValidationReport, validate_dataset

WORK_SCHEMA = "urbannav-extract-work/1"
EXTRACTOR = "urbannav_jax.extract"


@dataclass
class SplitJob:
    name: str
    split_file: Path
    store_path: Path
    report_path: Path
    work: WorkDir
    params: dict
    plan: Plan | None = None  # None: the store exists with these parameters, nothing to do
    report: ValidationReport | None = None
    resumed: bool = False
    shard: Shard | None = None  # a shard job: ``work`` is its part, ``members`` its trajectories
    members: tuple[int, ...] | None = None  # plan indices this job encodes; None: all


def run_params(options: ExtractOptions, split: str, split_file: Path, encoders: Encoders) -> dict:
    """What a split's features depend on; a work directory resumes only when these are equal."""
    pre = encoders.vision.preprocess
    params = {
        "schema": WORK_SCHEMA, "extractor": EXTRACTOR, "urbannav_jax_version": __version__,
        "dataset": str(Path(options.data_dir).resolve()), "split": split,
        "split_file": str(split_file.resolve()),
        "split_file_sha256": hashlib.sha256(split_file.read_bytes()).hexdigest(),
        **encoders.identity,
        "preprocess": {"resize": None if pre.resize is None else list(pre.resize),
                       "crop": None if pre.crop is None else list(pre.crop),
                       "mean": list(pre.mean), "std": list(pre.std)},
        "pool_grid": None if options.pool_grid is None else list(options.pool_grid),
        "dtype": options.dtype, "pose_stride": options.pose_stride, "image_check": options.image_check,
        "allow_missing_frames": options.allow_missing_frames,
    }
    if options.frame_size is not None:  # absent otherwise: stores without pixels keep their identity
        params["frame_size"] = options.frame_size
    return json.loads(json.dumps(params))  # as it reads back from params.json and the manifest


def differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def prepare(options: ExtractOptions, name: str, split_file: Path, encoders: Encoders) -> SplitJob:
    """Decide what a split needs; validates (and writes the report and work directory) only for a fresh plan."""
    out, shard = Path(options.out), options.shard
    job = SplitJob(name, split_file, out / name,
                   out / f"{name}.report.json" if shard is None else part_report_path(out, name, shard),
                   WorkDir(out / f".{name}.extract" if shard is None else part_path(out, name, shard),
                           options.frame_size),
                   run_params(options, name, split_file, encoders), shard=shard)
    if options.restart:
        job.work.remove()
    if job.work.exists():  # before the store: a resumed --restart run replaces the store it finds
        saved, plan, report = job.work.load()
        diff = differences(saved, job.params)
        if diff:
            raise ExtractError(f"{job.work.path}: an unfinished extraction with other parameters "
                               f"({'; '.join(diff)}); rerun with the original ones to resume it, or pass "
                               "--restart to discard it")
        job.plan, job.report, job.resumed = plan, report, True
        _assign_shard(job, options, encoders)
        return job
    if not options.restart and (job.store_path / MANIFEST).is_file():
        built = FeatureStore.open(job.store_path).manifest.get("source", {}).get("extraction")
        if built == job.params:
            return job
        diff = differences(built, job.params) if isinstance(built, dict) else ["not built by this extractor"]
        raise ExtractError(f"{job.store_path} exists, built with other parameters ({'; '.join(diff)}); "
                           "pass --restart to rebuild it")
    job.plan, job.report = _validate(options, job)
    job.report.write(job.report_path)
    if not job.plan.traj_ids:
        raise ExtractError(f"split {name}: no usable trajectory (see {job.report_path.with_suffix('.txt')})")
    job.work.create(job.params, job.plan, job.report)
    _assign_shard(job, options, encoders)
    return job


def _assign_shard(job: SplitJob, options: ExtractOptions, encoders: Encoders) -> None:
    """A shard job's share of the plan; its ``shard.json`` is written (again) on every run."""
    if job.shard is None:
        return
    job.members = tuple(members(job.plan.frame_counts, job.shard))
    PartRecord(job.shard, tuple(job.plan.traj_ids[k] for k in job.members), options.strict,
               options.text_batch_size, encoders.vision.batch_size).write(job.work.path)


def _validate(options: ExtractOptions, job: SplitJob) -> tuple[Plan, ValidationReport]:
    report = validate_dataset(options.data_dir, job.split_file, strict=options.strict,
                              check_images=options.image_check, pose_stride=options.pose_stride,
                              workers=options.workers, progress=options.progress)
    missing: dict[str, dict[int, str]] = {}
    if options.allow_missing_frames:
        report, missing = _keep_unreadable_frames(report, load_split(job.split_file))
    count = lambda t: len(scan_frames(Path(options.data_dir) / t, t)[0])
    counts = np.asarray(list(ordered_threaded_map(report.good, count, workers=options.workers,
                                                  buffer=4 * options.workers)), np.int64).reshape(-1)
    return Plan(tuple(report.good), counts, missing), report


def _keep_unreadable_frames(report: ValidationReport, split_ids: Sequence[str]
                            ) -> tuple[ValidationReport, dict[str, dict[int, str]]]:
    """--allow-missing-frames: a trajectory whose only errors are unreadable images (not all of
    its frames) stays good; those frames get no feature (frame_valid = 0), the errors become
    warnings. Returns the report and ``{traj_id: {frame: why}}``."""
    rescued = {}
    for t, ps in report.bad.items():
        if all(p.kind == Kind.UNREADABLE_IMAGE for p in ps):
            frames = {int(Path(p.file).stem): p.message for p in ps}
            if len(frames) < len(scan_frames(Path(report.root) / t, t)[0]):
                rescued[t] = frames
    if not rescued:
        return report, {}
    keep = set(report.good) | set(rescued)
    good = list(dict.fromkeys(t for t in split_ids if t in keep))  # split order, duplicates once
    warnings = report.warnings + [dataclasses.replace(p, severity="warning", message=p.message + "; no feature")
                                  for t in good if t in rescued for p in report.bad[t]]
    bad = {t: ps for t, ps in report.bad.items() if t not in rescued}
    return dataclasses.replace(report, good=good, bad=bad, warnings=warnings), rescued
