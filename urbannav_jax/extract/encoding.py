"""Encode the unfinished trajectories of a plan into its work directory.

Batches are cut from the plan's whole frame sequence, never from what is left to do, so a
resumed run feeds the device exactly the batches an uninterrupted one does and the finished
store is byte-identical (same manifest) when the batch size and devices are the same.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from urbannav_jax.encoders.frozen import dispatch_ahead
from urbannav_jax.extract.frames import FrameBatch, FrameDecoder, PlannedFrames, decoded_batches
from urbannav_jax.extract.options import ExtractError, ExtractOptions
from urbannav_jax.extract.plan import SplitJob
from urbannav_jax.extract.runner import Encoders
from urbannav_jax.official.layout import Kind, Problem, frame_name
from urbannav_jax.official.validate import ValidationError

if TYPE_CHECKING:
    import jax


class PlanEncoding:
    """One split's encoding: which trajectories are done, and the rows of those in flight."""

    def __init__(self, job: SplitJob, encoders: Encoders, options: ExtractOptions,
                 on_trajectory_done: Callable[[str], None] | None):
        self.job, self.plan, self.options = job, job.plan, options
        self.vision = encoders.vision
        self.frame_size = options.frame_size
        self.on_trajectory_done = on_trajectory_done
        self.done, self.failed = job.work.finished(self.plan, self.vision.dim)
        # A shard job encodes its members only, in the batches of the whole plan (shards.py).
        mine = range(len(self.plan.traj_ids)) if job.members is None else job.members
        ids = self.plan.traj_ids
        self.todo = {k for k in mine if ids[k] not in self.done and ids[k] not in self.failed}
        self.offsets = self.plan.offsets
        self._features: dict[int, np.ndarray] = {}  # trajectory -> (F, dim) float16, while in flight
        self._stored: dict[int, np.ndarray] = {}  # trajectory -> (F, S, S, 3) uint8, while in flight
        self._missing: dict[int, dict[int, str]] = {}  # trajectory -> {frame: why it has no feature}
        self._filled: dict[int, int] = {}

    def run(self) -> tuple[int, float, float]:
        """Encode; returns (frames encoded, seconds, frames/s after the first batch)."""
        b = self.vision.batch_size
        starts = [j * b for j in self.plan.batches_covering(sorted(self.todo), b)]
        if not starts:
            return 0, 0.0, float("nan")
        frames = PlannedFrames(self.options.data_dir, self.plan.traj_ids, self.offsets, self.plan.missing,
                               starts, self.plan.total_frames, b)
        from tqdm import tqdm

        bar = tqdm(total=len(frames), unit="frame", desc=f"encode {self.job.name}",
                   disable=not self.options.progress, dynamic_ncols=True, smoothing=0.05)
        decoder = FrameDecoder(self.vision.preprocess, self.frame_size)
        batches = decoded_batches(frames, decoder, self.vision.preprocess.crop, self.options.workers)
        t0 = time.perf_counter()
        t_first = None
        try:
            tagged = ((batch.pixels_BxHxWx3, (lo, batch)) for lo, batch in zip(starts, self._checked(batches, starts)))
            for out, (lo, batch) in dispatch_ahead(self.vision, tagged):  # the device runs while the next decodes
                self._collect(lo, batch, out)
                bar.update(batch.n)
                if t_first is None:
                    t_first = time.perf_counter()
        finally:
            batches.close()
            bar.close()
        seconds = time.perf_counter() - t0
        first = min(b, len(frames))
        n_frames = len(frames)
        steady = (n_frames - first) / (time.perf_counter() - t_first) if t_first and n_frames > first else float("nan")
        return n_frames, seconds, steady

    def _checked(self, batches, starts):
        """--strict: the first undecodable frame stops the run before its batch is encoded."""
        for lo, batch in zip(starts, batches):
            if self.options.strict and batch.failures:
                r = min(batch.failures)
                k, i = self._locate(lo + r)
                problem = Problem(Kind.UNREADABLE_IMAGE, self.plan.traj_ids[k], frame_name(i), "", batch.failures[r])
                raise ValidationError(problem, self.options.data_dir)
            yield batch

    def _locate(self, g: int) -> tuple[int, int]:
        k = int(np.searchsorted(self.offsets, g, side="right")) - 1
        return k, g - int(self.offsets[k])

    def _collect(self, lo: int, batch: FrameBatch, out: jax.Array) -> None:
        rows = np.asarray(out)  # (B, dim) float16; waits for this batch only
        hi = lo + batch.n
        k_first, _ = self._locate(lo)
        k_last, _ = self._locate(hi - 1)
        for k in range(k_first, k_last + 1):
            if k not in self.todo:
                continue  # a finished trajectory sharing the batch: its rows are already cached
            base, n = int(self.offsets[k]), int(self.plan.frame_counts[k])
            a, z = max(lo, base), min(hi, base + n)  # global frames of k in this batch
            feats = self._features.setdefault(k, np.empty((n, self.vision.dim), np.float16))
            feats[a - base: z - base] = rows[a - lo: z - lo]
            if batch.stored_NxSxSx3 is not None:
                stored = self._stored.setdefault(k, np.empty((n, *batch.stored_NxSxSx3.shape[1:]), np.uint8))
                stored[a - base: z - base] = batch.stored_NxSxSx3[a - lo: z - lo]
            for r, reason in batch.failures.items():
                if a <= lo + r < z:
                    self._missing.setdefault(k, {})[lo + r - base] = reason
            self._filled[k] = self._filled.get(k, 0) + (z - a)
            if self._filled[k] == n:
                self._finish(k)

    def _finish(self, k: int) -> None:
        traj_id = self.plan.traj_ids[k]
        feats, missing = self._features.pop(k), self._missing.pop(k, {})
        pixels = self._stored.pop(k, None)
        del self._filled[k]
        if missing and (not self.options.allow_missing_frames or len(missing) == len(feats)):
            problems = [Problem(Kind.UNREADABLE_IMAGE, traj_id, frame_name(i), "", reason)
                        for i, reason in sorted(missing.items())]
            self.job.work.write_failed(traj_id, problems)
            self.failed[traj_id] = problems
        else:
            valid = np.ones(len(feats), bool)
            valid[list(missing)] = False
            bad_rows = np.flatnonzero(valid & ~np.isfinite(feats).all(axis=1))
            if bad_rows.size:
                raise ExtractError(
                    f"{Path(self.options.data_dir) / traj_id / frame_name(int(bad_rows[0]))}: vision features "
                    f"not finite in float16 (|x| > 65504 or NaN) with encoder {self.vision.name}")
            feats[~valid] = np.nan  # the cache's mark of a frame without a feature
            self.job.work.write_trajectory(traj_id, feats, pixels)
            self.done.add(traj_id)
        self.todo.discard(k)
        if self.on_trajectory_done is not None:
            self.on_trajectory_done(traj_id)
