"""One extraction run over every split: prepare all, then encode and assemble each in turn."""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable
from pathlib import Path

from urbannav_jax.data.store import FeatureStore
from urbannav_jax.extract.assemble import StoreEncoders, assemble
from urbannav_jax.extract.encoding import PlanEncoding
from urbannav_jax.extract.options import ExtractOptions, SplitResult, check_inputs
from urbannav_jax.extract.plan import SplitJob, prepare
from urbannav_jax.extract.runner import Encoders, check_encoders_match, load_encoders
from urbannav_jax.extract.shards import mark_complete, runtime_shard
from urbannav_jax.extract.workdir import report_from_dict


def extract(options: ExtractOptions, *, encoders: Encoders | None = None,
            on_trajectory_done: Callable[[str], None] | None = None,
            log: Callable[[str], None] = print) -> dict[str, SplitResult]:
    """Extract every split of ``options``; see the package docstring.

    Every split is validated (or its work directory checked) before any frame is encoded, so a
    strict-mode failure or a parameter mismatch stops the run early. ``encoders`` defaults to
    ``load_encoders(options)`` (pass one to reuse compiled encoders across calls).
    ``on_trajectory_done(traj_id)`` is called after each trajectory's features are saved.

    With ``options.shard`` (or, without it, when several JAX processes run: this process's
    index and count) only that share of each split is encoded, into its part (``shards.py``);
    ``merge.merge_parts`` joins the finished parts into the stores.
    """
    check_inputs(options)
    if encoders is None:
        encoders = load_encoders(options)
    check_encoders_match(options, encoders)
    processes = options.shard is None and runtime_shard() is not None
    if processes:
        options = dataclasses.replace(options, shard=runtime_shard())
    v, t = encoders.vision, encoders.text
    log(f"encoders: visual {v.name} ({v.dim}-d, {len(v.devices)} device(s), batch {v.batch_size}), "
        f"text {t.name} ({t.dim}-d)" + (f"; frames {options.frame_size}x{options.frame_size}"
                                        if options.frame_size else "")
        + (f"; shard {options.shard} (0-based)" if options.shard is not None else ""))
    Path(options.out).mkdir(parents=True, exist_ok=True)
    jobs = [prepare(options, name, Path(f), encoders) for name, f in options.splits.items()]
    for job in jobs:
        if job.plan is not None and not job.resumed:
            _log_validation(job, log)
    results = {job.name: _run_split(job, encoders, options, on_trajectory_done, log) for job in jobs}
    if processes:
        _merge_when_all_are_done(options, log)
    return results


def _merge_when_all_are_done(options: ExtractOptions, log: Callable[[str], None]) -> None:
    """Several JAX processes, one part each: process 0 merges once every process has finished its
    part; the others wait until the stores exist. (Independent --shard jobs cannot see each other
    finish: they leave the merge to ``urbannav merge-stores``.)"""
    import jax
    from jax.experimental import multihost_utils

    from urbannav_jax.extract.merge import MergeOptions, merge_parts

    multihost_utils.sync_global_devices("urbannav_jax.extract: every part finished")
    try:
        if jax.process_index() == 0:
            merge_parts(MergeOptions(Path(options.out), tuple(options.splits), workers=options.workers,
                                     progress=options.progress), log=log)
    finally:  # a failed merge fails process 0; the others still get past the barrier
        multihost_utils.sync_global_devices("urbannav_jax.extract: stores merged")


def _log_validation(job: SplitJob, log: Callable[[str], None]) -> None:
    r = job.report
    log(f"{job.name}: {r.n_requested} trajectories requested, {len(r.good)} good, {len(r.bad)} skipped "
        f"(report: {job.report_path}, summary: {job.report_path.with_suffix('.txt')})")
    for problems in itertools.islice(r.bad.values(), 3):
        log(f"  skipped {problems[0]}")
    if len(r.bad) > 3:
        log(f"  ... and {len(r.bad) - 3} more")


def _run_split(job: SplitJob, encoders: Encoders, options: ExtractOptions,
               on_trajectory_done: Callable[[str], None] | None, log: Callable[[str], None]) -> SplitResult:
    if job.plan is None:
        store = FeatureStore.open(job.store_path)
        log(f"{job.name}: {job.store_path} already extracted with these parameters (--restart rebuilds it)")
        report = report_from_dict(json.loads(job.report_path.read_text())) if job.report_path.is_file() else None
        return SplitResult(store, report, 0, 0.0, float("nan"), store.num_trajectories)
    v = encoders.vision
    encoding = PlanEncoding(job, encoders, options, on_trajectory_done)
    resumed = len(encoding.done) + len(encoding.failed)
    if job.resumed:
        log(f"{job.name}: resuming {job.work.path}: {resumed} of {len(job.plan.traj_ids)} trajectories finished")
    frames, seconds, steady = encoding.run()
    if frames:
        log(f"{job.name}: encoded {frames} frames in {seconds:.1f} s ({frames / seconds:.1f} frames/s; "
            f"{steady:.1f} frames/s after the first batch, which compiles) on {len(v.devices)} device(s), "
            f"batch {v.batch_size}")
    if job.shard is not None:
        return _finish_part(job, encoding, (frames, seconds, steady), resumed, log)
    store, report = assemble(job, StoreEncoders.of(encoders), options, encoding.failed)
    report.write(job.report_path)
    job.work.remove()
    c = store.counts
    log(f"{job.name}: wrote {job.store_path} ({c['trajectories']} trajectories, {c['frames']} frames, "
        f"{c['instructions']} unique instructions, {c['targets']} targets); {len(report.bad)} of "
        f"{len(report.good) + len(report.bad)} trajectories skipped (see {job.report_path})")
    return SplitResult(store, report, frames, seconds, steady, resumed)


def _finish_part(job: SplitJob, encoding: PlanEncoding, timing: tuple[int, float, float], resumed: int,
                 log: Callable[[str], None]) -> SplitResult:
    """A shard job's end: its part is marked complete; the store is made by the merge."""
    mine = [job.plan.traj_ids[k] for k in job.members]
    done = [t for t in mine if t in encoding.done]
    failed = [t for t in mine if t in encoding.failed]
    mark_complete(job.work.path, encoding.vision.dim, done, failed)
    n = job.shard.count
    log(f"{job.name}: part {job.shard.index} of {n} (0-based) finished in {job.work.path}: {len(done)} "
        f"trajectories encoded, {len(failed)} skipped while encoding; when all {n} parts are finished, run "
        f"urbannav merge-stores --out {job.work.path.parent}")
    return SplitResult(None, job.report, *timing, resumed, part=job.work.path)
