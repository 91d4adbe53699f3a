"""A split's finished work directory -> its feature store, in split order, and the final report.

Poses, labels, the cached features (and pixels under ``--frames``) stream into a
``StoreWriter``; identical instruction strings are encoded once, by the text encoder, at
``finish()``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from contextlib import closing
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol

import numpy as np

from urbannav_jax import __version__
from urbannav_jax.data.store import FeatureStore, StoreError, Target
from urbannav_jax.data.store_writer import StoreWriter
from urbannav_jax.extract.options import ExtractError, ExtractOptions
from urbannav_jax.extract.parallel import ordered_threaded_map
from urbannav_jax.extract.plan import EXTRACTOR, SplitJob
from urbannav_jax.extract.runner import Encoders
from urbannav_jax.official.layout import Kind, LayoutError, Problem, frame_name, read_trajectory
from urbannav_jax.official.validate import ValidationError, ValidationReport

if TYPE_CHECKING:
    from urbannav_jax.encoders import TextEncoder

# A trajectory the store writer refuses (e.g. a zero quaternion, which validation does not check).
REJECTED_BY_STORE = "rejected_by_store"


class StoreEncoders(NamedTuple):
    """What assembling a store needs of the encoders: the visual features' name and width, and the
    text encoder (a merge of parts loads no vision encoder)."""

    visual_name: str
    d_v: int
    text: TextEncoder

    @classmethod
    def of(cls, encoders: Encoders) -> StoreEncoders:
        return cls(encoders.vision.name, encoders.vision.dim, encoders.text)


class TrajectoryCache(Protocol):
    """Where finished trajectories' features are: a ``WorkDir``, or the parts of a sharded run."""

    def load_features(self, traj_id: str) -> np.ndarray: ...

    def load_frames(self, traj_id: str) -> np.ndarray | None: ...


def assemble(job: SplitJob, encoders: StoreEncoders, options: ExtractOptions, failed: dict[str, list[Problem]],
             cache: TrajectoryCache | None = None) -> tuple[FeatureStore, ValidationReport]:
    """Stream the finished trajectories (from ``cache``, default ``job.work``) into the store, in
    split order; returns the final report."""
    text, cache = encoders.text, job.work if cache is None else cache
    report = job.report
    rejected: dict[str, list[Problem]] = {}
    missing: list[Problem] = []  # frames found undecodable while encoding (validation's are reported)
    source = {"extractor": EXTRACTOR, "urbannav_jax_version": __version__, "dataset": job.params["dataset"],
              "split": job.name, "split_file": job.params["split_file"], "crop": job.params["preprocess"]["crop"],
              "resize": job.params["preprocess"]["resize"], "dtype": options.dtype, "report": job.report_path.name,
              "extraction": job.params}
    ids = [t for t in job.plan.traj_ids if t not in failed]
    bar = _TextProgress(options.progress, job.name)
    read = _catching(lambda t: read_trajectory(options.data_dir, t, pose_stride=options.pose_stride))
    reading = ordered_threaded_map(ids, read, workers=options.workers, buffer=4 * options.workers)
    with StoreWriter(job.store_path, d_v=encoders.d_v, d_t=text.dim, pose_stride=options.pose_stride,
                     encoders={"visual": encoders.visual_name, "text": text.name}, source=source,
                     overwrite=True) as writer, closing(reading) as trajectories:
        for traj_id, tr in zip(ids, trajectories):
            if isinstance(tr, LayoutError):
                raise ExtractError(f"{tr} (the dataset changed since validation; pass --restart)")
            feats = cache.load_features(traj_id)
            if len(feats) != tr.n_frames:
                raise ExtractError(f"{tr.directory}: {tr.n_frames} frames, {len(feats)} when it was planned "
                                   "(the dataset changed since validation; pass --restart)")
            valid = ~np.isnan(feats).any(axis=1)
            known = job.plan.missing.get(traj_id, {})
            missing += [Problem(Kind.UNREADABLE_IMAGE, traj_id, frame_name(int(i)), "",
                                "not decodable or smaller than the crop (found while encoding); no feature",
                                "warning") for i in np.flatnonzero(~valid) if int(i) not in known]
            try:
                writer.add_trajectory(traj_id, tr.poses, np.where(valid[:, None], feats, 0),
                                      targets=[Target(*e) for e in tr.labels],
                                      frame_valid=None if valid.all() else valid.astype(np.uint8),
                                      **_pixels(cache.load_frames(traj_id)))
            except StoreError as e:  # checked before anything is appended: the writer stays consistent
                problem = Problem(REJECTED_BY_STORE, traj_id, "", "", str(e))  # type: ignore[arg-type]
                if options.strict:
                    raise ValidationError(problem, options.data_dir) from None
                rejected[traj_id] = [problem]
        skipped = {**failed, **rejected}
        final = dataclasses.replace(
            report, good=[t for t in report.good if t not in skipped], bad={**report.bad, **skipped},
            warnings=[*report.warnings, *(p for p in missing if p.traj_id not in skipped)],
            options={**report.options, "allow_missing_frames": options.allow_missing_frames})
        if writer.num_trajectories == 0:
            final.write(job.report_path)
            raise ExtractError(f"split {job.name}: no trajectory could be encoded "
                               f"(see {job.report_path.with_suffix('.txt')})")
        store = writer.finish(text_features=bar.wrap(text.encode))
    bar.close()
    return store, final


def _pixels(frames: np.ndarray | None) -> dict[str, np.ndarray]:
    # Without --frames the writer is called as before, so a store writer without pixel support still works.
    return {} if frames is None else {"frames": frames}


def _catching(fn: Callable[[str], Any]) -> Callable[[str], Any]:
    def call(x: str) -> Any:
        try:
            return fn(x)
        except LayoutError as e:
            return e
    return call


class _TextProgress:
    """A progress bar over the unique instructions the writer encodes at finish()."""

    def __init__(self, enabled: bool, split: str):
        from tqdm import tqdm

        self.bar = tqdm(unit="instr", desc=f"text {split}", disable=not enabled, dynamic_ncols=True)

    def wrap(self, encode: Callable[[list[str]], np.ndarray]) -> Callable[[list[str]], np.ndarray]:
        def call(strings: list[str]) -> np.ndarray:
            out = encode(strings)
            self.bar.update(len(strings))
            return out
        return call

    def close(self) -> None:
        self.bar.close()
