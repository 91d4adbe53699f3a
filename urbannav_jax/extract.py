"""Features of an official-layout UrbanNav dataset -> feature stores (issue 3, SPEC sections 2 and 4).

    python -m urbannav_jax.extract --data DATA_DIR \\
        --split train=splits/train.pkl --split test_seen=splits/test_seen.pkl \\
        --split test_unseen=splits/test_unseen.pkl \\
        --text-encoder ckpt/clip-vit-base-patch32 --vision-encoder ckpt/dinov2-large \\
        --out data/urbannav [--crop 350,630] [--batch-size 64] [--dtype float32|bfloat16] \\
        [--strict] [--workers 8] [--restart] [--allow-missing-frames]

writes ``<out>/<split>/`` (the store format of ``data/store.py``, the one the embedded benchmark
writes), so ``python train.py data.root=data data.dataset=urbannav`` trains on it.

Per split:

1. Validation (``official.validate``): a trajectory with any error is skipped and listed in
   ``<out>/<split>.report.json`` (summary in ``.txt``); ``--strict`` stops at the first problem.
   A frame that passes the header check but cannot be decoded is found while encoding and
   reported the same way.
2. Encoding: frames are decoded and cropped (ImageNet normalisation, centre crop 350x630 by
   default, SPEC 4) by a thread pool, ahead of the device, into fixed-size batches sharded over
   every local device; the last batch is zero-padded, so the encoder compiles once.
3. Assembly: poses, labels and the cached features stream into a ``StoreWriter`` in split order;
   identical instruction strings are encoded once, by the text encoder, at ``finish()``.

Resuming. Each split works in ``<out>/.<split>.extract/``: ``params.json`` (what the features
depend on: dataset, split file, encoder checkpoints by content hash, preprocessing, dtype),
``plan.json`` (the validated trajectories and their frame counts, fixed at the first run) and
one float16 ``traj/<id>.npy`` per finished trajectory (written atomically; NaN rows mark frames
with no feature), or ``traj/<id>.failed.json`` for one skipped while encoding. Batches are cut from the plan's frame sequence, never from what is left to
do, so a resumed run feeds the device exactly the batches an uninterrupted one does, and the
finished store is byte-identical (same manifest) when the batch size and devices are the same.
Rerunning the same command resumes; other parameters are an error naming them (``--restart``
discards the work directory). A finished store with the same parameters is left as it is.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import io
import itertools
import json
import os
import re
import shutil
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from urbannav_jax import __version__, atomic
from urbannav_jax.data.store import MANIFEST, FeatureStore, StoreError, StoreWriter, Target
from urbannav_jax.official.layout import (DEFAULT_POSE_STRIDE, Kind, LayoutError, Problem, frame_name,
                                          read_trajectory, scan_frames)
from urbannav_jax.official.splits import SplitFileError, load_split
from urbannav_jax.official.validate import ValidationError, ValidationReport, validate_dataset

if TYPE_CHECKING:
    import jax

    from urbannav_jax.encoders import ImagePreprocess, TextEncoder

WORK_SCHEMA = "urbannav-extract-work/1"
EXTRACTOR = "urbannav_jax.extract"
# A trajectory the store writer refuses (e.g. a zero quaternion, which validation does not check).
REJECTED_BY_STORE = "rejected_by_store"
_SPLIT_NAME_RE = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}")
_HASH_CHUNK = 1 << 24


class ExtractError(RuntimeError):
    """Bad input to the extraction or a work directory it cannot resume."""


@dataclass(frozen=True)
class ExtractOptions:
    """Everything one extraction run depends on; the CLI fills it from its flags."""

    data_dir: Path  # one folder per trajectory
    splits: Mapping[str, Path]  # store name -> split file (pickle or text), in run order
    text_encoder: Path  # CLIP checkpoint directory (with its tokenizer)
    vision_encoder: Path  # DINOv2 checkpoint directory
    out: Path  # stores go to <out>/<split>/
    crop: tuple[int, int] = (350, 630)  # centre crop (h, w) after the resize, SPEC 4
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


@dataclass(frozen=True)
class SplitResult:
    store: FeatureStore
    report: ValidationReport | None  # good = in the store; bad = every one skipped (None: no report file)
    frames_encoded: int  # by this run (0 when the store already existed)
    encode_seconds: float
    steady_frames_per_s: float  # after the first batch, which includes compilation (nan if < 2 batches)
    resumed_trajectories: int  # found finished in the work directory

    @property
    def frames_per_s(self) -> float:
        return self.frames_encoded / self.encode_seconds if self.encode_seconds > 0 else float("nan")


# ----------------------------------------------------------------------------- encoders


def _directory_sha256(directory: Path) -> str:
    """Content hash of a checkpoint directory's files (weights, config, tokenizer)."""
    sha = hashlib.sha256()
    for f in sorted(p for p in directory.iterdir() if p.is_file() and not p.name.startswith(".")):
        sha.update(f"{f.name}\0{f.stat().st_size}\0".encode())
        with open(f, "rb") as fh:
            while chunk := fh.read(_HASH_CHUNK):
                sha.update(chunk)
    return sha.hexdigest()


class ShardedVision:
    """DINOv2 features of uint8 frame batches, data parallel over the local devices.

    ``__call__(frames (B, h, w, 3) uint8) -> (B, dim) float16`` device array, dispatched
    asynchronously; B is always ``batch_size`` (the caller pads), so it compiles once. Rows are
    ``[CLS, pooled grid row-major]`` exactly as ``VisionEncoder.encode`` lays them out.
    """

    def __init__(self, path: Path, *, preprocess: ImagePreprocess, dtype: str, pool_grid: tuple[int, int] | None,
                 batch_size: int, devices: Sequence[jax.Device] | None = None):
        import jax
        import jax.numpy as jnp
        from jax.sharding import AxisType, Mesh, NamedSharding, PartitionSpec as P

        from urbannav_jax.encoders import dinov2
        from urbannav_jax.encoders.frozen import parse_dtype
        from urbannav_jax.encoders.hf_checkpoint import SafetensorsWeights, checkpoint_dir, read_config

        directory = checkpoint_dir(path)
        compute = parse_dtype(dtype)
        spec = dinov2.DinoV2Spec.from_config(read_config(directory), directory)
        params = dinov2.load_params(SafetensorsWeights(directory), spec)
        # The package's encoder object checks the mapped tree against the module and names the
        # features as `load_vision_encoder` does; its single-device copy of the weights is
        # dropped with it, since this class keeps a replicated one.
        named = dinov2.VisionEncoder(directory, spec, params, dtype, pool_grid, preprocess, batch_size)
        self.name, self.dim, self.preprocess = named.name, named.dim, preprocess
        self.dtype, self.pool_grid = dtype, None if pool_grid is None else tuple(pool_grid)
        del named

        self.devices = list(devices or jax.local_devices())
        n = len(self.devices)
        self.batch_size = -(-batch_size // n) * n
        mesh = Mesh(np.asarray(self.devices), ("batch",), axis_types=(AxisType.Auto,))
        replicated, self._rows = NamedSharding(mesh, P()), NamedSharding(mesh, P("batch"))
        self._params = jax.device_put(jax.tree.map(lambda a: np.asarray(a).astype(compute), params), replicated)
        module = dinov2.DinoV2(spec, compute, None if pool_grid is None else tuple(pool_grid))

        def forward(params, frames_BxHxWx3):
            cls_BxD, grid = module.apply({"params": params}, preprocess.normalize(frames_BxHxWx3))
            if grid is not None:
                cls_BxD = jnp.concatenate([cls_BxD, grid.reshape(grid.shape[0], -1)], axis=1)
            return cls_BxD.astype(jnp.float16)  # the store's dtype; halves the copy to the host

        self._forward = jax.jit(forward, in_shardings=(replicated, self._rows), out_shardings=self._rows)
        # float32 as the package's encoders run it: full-precision matmuls (no TF32 on GPUs).
        self._precision = "highest" if compute == jnp.float32 else None

    def __call__(self, frames_BxHxWx3: np.ndarray) -> jax.Array:
        import jax

        if frames_BxHxWx3.shape[0] != self.batch_size:
            raise ValueError(f"ShardedVision: expected a batch of {self.batch_size} frames, got {frames_BxHxWx3.shape}")
        x = jax.device_put(frames_BxHxWx3, self._rows)
        if self._precision is None:
            return self._forward(self._params, x)
        with jax.default_matmul_precision(self._precision):
            return self._forward(self._params, x)


@dataclass
class Encoders:
    """The two frozen encoders of a run and their identities (for resuming and the manifest)."""

    vision: ShardedVision
    text: TextEncoder
    identity: dict[str, dict[str, str]]  # {"vision_encoder": {path, name, sha256}, "text_encoder": ...}

    @classmethod
    def load(cls, vision_path: Path, text_path: Path, *, preprocess: ImagePreprocess, dtype: str = "float32",
             pool_grid: tuple[int, int] | None = None, batch_size: int = 64, text_batch_size: int = 256,
             devices: Sequence[jax.Device] | None = None) -> Encoders:
        from urbannav_jax.encoders import load_text_encoder

        vision = ShardedVision(Path(vision_path), preprocess=preprocess, dtype=dtype, pool_grid=pool_grid,
                               batch_size=batch_size, devices=devices)
        text = load_text_encoder(text_path, dtype, batch_size=text_batch_size)
        identity = {
            key: {"path": str(Path(p).resolve()), "name": name, "sha256": _directory_sha256(Path(p))}
            for key, p, name in (("vision_encoder", vision_path, vision.name), ("text_encoder", text_path, text.name))
        }
        return cls(vision, text, identity)


# ----------------------------------------------------------------------------- frames


def decode_frame(path: Path, preprocess: ImagePreprocess) -> tuple[np.ndarray | None, str | None]:
    """``(RGB uint8 (h, w, 3) resized and cropped, None)`` or ``(None, why it failed)``."""
    import cv2

    # RGB, no EXIF rotation: as PIL opens the frames in the authors' feature cache.
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        return None, "cv2.imread could not decode the image (found while encoding)"
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    try:
        return preprocess.geometry(rgb[None])[0], None
    except ValueError as e:  # a frame smaller than the crop
        return None, f"{e} (found while encoding)"


def _ordered_map(pool: ThreadPoolExecutor, fn: Callable[[Any], Any], items: Iterable[Any],
                 window: int) -> Iterator[Any]:
    """``fn`` over ``items`` in the pool's threads, results in order, at most ``window`` in flight.

    ``pool.map`` would submit everything at once and hold every decoded frame of a split.
    """
    it = iter(items)
    pending: deque[Future] = deque(pool.submit(fn, x) for x in itertools.islice(it, window))
    try:
        while pending:
            result = pending.popleft().result()
            for x in itertools.islice(it, 1):
                pending.append(pool.submit(fn, x))
            yield result
    finally:
        for f in pending:
            f.cancel()


# ----------------------------------------------------------------------------- plan and work dir


@dataclass(frozen=True)
class Plan:
    """The trajectories to extract, in split order, and where their frames sit in one sequence."""

    traj_ids: tuple[str, ...]
    frame_counts: np.ndarray  # (T,) int64
    # --allow-missing-frames: frames validation found unreadable -> why; they are not decoded.
    # (A truncated JPEG still decodes, grey below the cut: its feature would be garbage.)
    missing: Mapping[str, Mapping[int, str]] = dataclasses.field(default_factory=dict)

    @property
    def offsets(self) -> np.ndarray:
        """(T + 1,) first global frame index of each trajectory, then the total."""
        return np.concatenate([[0], np.cumsum(self.frame_counts)]).astype(np.int64)

    @property
    def total_frames(self) -> int:
        return int(self.frame_counts.sum())

    def batches_covering(self, trajectories: Iterable[int], batch_size: int) -> list[int]:
        """Sorted indices of the batches (of the whole plan's frame sequence) holding their frames."""
        off = self.offsets
        out: set[int] = set()
        for k in trajectories:
            out.update(range(int(off[k]) // batch_size, (int(off[k + 1]) - 1) // batch_size + 1))
        return sorted(out)

    def to_json(self) -> str:
        return json.dumps({"trajectories": [[t, int(n)] for t, n in zip(self.traj_ids, self.frame_counts)],
                           "missing": {t: {str(i): why for i, why in m.items()} for t, m in self.missing.items()}})

    @classmethod
    def from_json(cls, text: str, where: Path) -> Plan:
        try:
            d = json.loads(text)
            ids = tuple(str(r[0]) for r in d["trajectories"])
            counts = np.asarray([int(r[1]) for r in d["trajectories"]], np.int64).reshape(-1)
            missing = {t: {int(i): str(why) for i, why in m.items()} for t, m in d["missing"].items()}
        except (json.JSONDecodeError, KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise ExtractError(f"{where}: not a plan written by this extractor ({e}); pass --restart") from None
        return cls(ids, counts, missing)


class WorkDir:
    """``<out>/.<split>.extract/``: run parameters, plan, and the finished trajectories."""

    def __init__(self, path: Path):
        self.path = path
        self.params_file, self.plan_file = path / "params.json", path / "plan.json"
        self.validation_file = path / "validation.json"
        self.traj_dir = path / "traj"

    def exists(self) -> bool:
        return self.params_file.is_file()  # written last: without it the directory holds nothing usable

    def features_file(self, traj_id: str) -> Path:
        return self.traj_dir / f"{traj_id}.npy"

    def failed_file(self, traj_id: str) -> Path:
        return self.traj_dir / f"{traj_id}.failed.json"

    def create(self, params: dict, plan: Plan, report: ValidationReport) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
        self.traj_dir.mkdir(parents=True)
        atomic.write_text(self.plan_file, plan.to_json())
        atomic.write_text(self.validation_file, json.dumps(report.to_dict()))
        atomic.write_text(self.params_file, json.dumps(params, indent=1, sort_keys=True))

    def load(self) -> tuple[dict, Plan, ValidationReport]:
        try:
            params = json.loads(self.params_file.read_text())
            report = _report_from_dict(json.loads(self.validation_file.read_text()))
        except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ExtractError(f"{self.path}: unreadable work directory ({e}); pass --restart") from None
        return params, Plan.from_json(self.plan_file.read_text(), self.plan_file), report

    def write_features(self, traj_id: str, features_FxD: np.ndarray) -> None:
        buf = io.BytesIO()
        np.save(buf, np.ascontiguousarray(features_FxD, np.float16), allow_pickle=False)
        atomic.write_bytes(self.features_file(traj_id), buf.getvalue())

    def write_failed(self, traj_id: str, problems: Sequence[Problem]) -> None:
        atomic.write_text(self.failed_file(traj_id), json.dumps([p.to_dict() for p in problems]))

    def finished(self, plan: Plan, dim: int) -> tuple[set[str], dict[str, list[Problem]]]:
        """(trajectories with features, failed trajectories and why). A damaged or foreign
        feature file (a crash on a file system that reorders writes) is deleted and redone."""
        for stale in self.traj_dir.glob(".*.tmp"):  # an atomic write cut short
            stale.unlink(missing_ok=True)
        done: set[str] = set()
        failed: dict[str, list[Problem]] = {}
        for traj_id, n in zip(plan.traj_ids, plan.frame_counts):
            f, bad = self.features_file(traj_id), self.failed_file(traj_id)
            if bad.is_file():
                failed[traj_id] = [_problem_from_dict(p) for p in json.loads(bad.read_text())]
            elif f.is_file():
                try:
                    a = np.load(f, mmap_mode="r", allow_pickle=False)
                    ok = a.shape == (int(n), dim) and a.dtype == np.float16
                except (OSError, ValueError):
                    ok = False
                if ok:
                    done.add(traj_id)
                else:
                    print(f"warning: {f}: damaged feature file, encoding {traj_id} again", file=sys.stderr)
                    f.unlink()
        return done, failed

    def load_features(self, traj_id: str) -> np.ndarray:
        return np.load(self.features_file(traj_id), allow_pickle=False)

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)


def _problem_from_dict(d: Mapping[str, str]) -> Problem:
    try:
        kind: Kind | str = Kind(d["kind"])
    except ValueError:  # this module's own kinds (REJECTED_BY_STORE)
        kind = d["kind"]
    return Problem(kind, d["traj_id"], d["file"], d["where"], d["message"], d["severity"])  # type: ignore[arg-type]


def _report_from_dict(d: Mapping[str, Any]) -> ValidationReport:
    return ValidationReport(
        root=d["root"], split=d["split"], n_requested=int(d["n_requested"]), good=list(d["good"]),
        bad={t: [_problem_from_dict(p) for p in ps] for t, ps in d["bad"].items()},
        warnings=[_problem_from_dict(p) for p in d["warnings"]], options=dict(d["options"]))


# ----------------------------------------------------------------------------- one split


@dataclass
class _SplitJob:
    name: str
    split_file: Path
    store_path: Path
    report_path: Path
    work: WorkDir
    params: dict
    plan: Plan | None = None  # None: the store exists with these parameters, nothing to do
    report: ValidationReport | None = None
    resumed: bool = False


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
    return json.loads(json.dumps(params))  # as it reads back from params.json and the manifest


def _differences(old: Mapping[str, Any], new: Mapping[str, Any]) -> list[str]:
    return [f"{k}: {old.get(k)!r} -> {new.get(k)!r}" for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]


def _validate(options: ExtractOptions, job: _SplitJob) -> tuple[Plan, ValidationReport]:
    report = validate_dataset(options.data_dir, job.split_file, strict=options.strict,
                              check_images=options.image_check, pose_stride=options.pose_stride,
                              workers=options.workers, progress=options.progress)
    missing: dict[str, dict[int, str]] = {}
    if options.allow_missing_frames:
        report, missing = _keep_unreadable_frames(report, load_split(job.split_file))
    with ThreadPoolExecutor(max(1, options.workers)) as pool:
        frames = pool.map(lambda t: scan_frames(Path(options.data_dir) / t, t)[0], report.good)
        counts = np.asarray([len(f) for f in frames], np.int64)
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


def _prepare(options: ExtractOptions, name: str, split_file: Path, encoders: Encoders) -> _SplitJob:
    """Decide what a split needs: nothing (finished), a resume, or validation and a fresh plan."""
    out = Path(options.out)
    job = _SplitJob(name, split_file, out / name, out / f"{name}.report.json", WorkDir(out / f".{name}.extract"),
                    run_params(options, name, split_file, encoders))
    if options.restart:
        job.work.remove()
    if job.work.exists():  # before the store: a resumed --restart run replaces the store it finds
        saved, plan, report = job.work.load()
        diff = _differences(saved, job.params)
        if diff:
            raise ExtractError(f"{job.work.path}: an unfinished extraction with other parameters "
                               f"({'; '.join(diff)}); rerun with the original ones to resume it, or pass "
                               "--restart to discard it")
        job.plan, job.report, job.resumed = plan, report, True
        return job
    if not options.restart and (job.store_path / MANIFEST).is_file():
        built = FeatureStore.open(job.store_path).manifest.get("source", {}).get("extraction")
        if built == job.params:
            return job
        diff = _differences(built, job.params) if isinstance(built, dict) else ["not built by this extractor"]
        raise ExtractError(f"{job.store_path} exists, built with other parameters ({'; '.join(diff)}); "
                           "pass --restart to rebuild it")
    job.plan, job.report = _validate(options, job)
    job.report.write(job.report_path)
    if not job.plan.traj_ids:
        raise ExtractError(f"split {name}: no usable trajectory (see {job.report_path.with_suffix('.txt')})")
    job.work.create(job.params, job.plan, job.report)
    return job


class _Encoding:
    """Encodes the unfinished trajectories of a plan into its work directory."""

    def __init__(self, job: _SplitJob, encoders: Encoders, options: ExtractOptions,
                 on_trajectory_done: Callable[[str], None] | None):
        self.job, self.plan, self.options = job, job.plan, options
        self.vision = encoders.vision
        self.on_trajectory_done = on_trajectory_done
        self.done, self.failed = job.work.finished(self.plan, self.vision.dim)
        self.todo = {k for k, t in enumerate(self.plan.traj_ids) if t not in self.done and t not in self.failed}
        self.offsets = self.plan.offsets
        self._features: dict[int, np.ndarray] = {}  # trajectory -> (F, dim) float16, while in flight
        self._missing: dict[int, dict[int, str]] = {}  # trajectory -> {frame: why it has no feature}
        self._filled: dict[int, int] = {}

    def run(self) -> tuple[int, float, float]:
        """Encode; returns (frames encoded, seconds, frames/s after the first batch)."""
        b = self.vision.batch_size
        batches = self.plan.batches_covering(sorted(self.todo), b)
        if not batches:
            return 0, 0.0, float("nan")
        total = self.plan.total_frames
        ranges = [(j * b, min((j + 1) * b, total)) for j in batches]
        n_frames = sum(hi - lo for lo, hi in ranges)
        h, w = self.vision.preprocess.crop
        from tqdm import tqdm

        bar = tqdm(total=n_frames, unit="frame", desc=f"encode {self.job.name}", disable=not self.options.progress,
                   dynamic_ncols=True, smoothing=0.05)
        pool = ThreadPoolExecutor(max(1, self.options.workers), thread_name_prefix="decode")
        frames = (self._frame(g) for lo, hi in ranges for g in range(lo, hi))
        window = max(2 * b, 4 * self.options.workers)  # two batches ahead keeps the device fed
        decoded = _ordered_map(pool, self._decode, frames, window)
        t0 = time.perf_counter()
        t_first = None
        in_flight = None
        try:
            for lo, hi in ranges:
                x = np.zeros((b, h, w, 3), np.uint8)
                failures: dict[int, str] = {}
                for r in range(hi - lo):
                    image, reason = next(decoded)
                    if image is None:
                        failures[r] = reason
                        if self.options.strict:
                            k, i = self._locate(lo + r)
                            problem = Problem(Kind.UNREADABLE_IMAGE, self.plan.traj_ids[k], frame_name(i), "", reason)
                            raise ValidationError(problem, self.options.data_dir)
                    else:
                        x[r] = image
                out = self.vision(x)  # asynchronous: the device runs while the next batch decodes
                if in_flight is not None:
                    self._collect(*in_flight)
                    bar.update(in_flight[1] - in_flight[0])
                    if t_first is None:
                        t_first = time.perf_counter()
                in_flight = (lo, hi, out, failures)
            self._collect(*in_flight)
            bar.update(in_flight[1] - in_flight[0])
        finally:
            decoded.close()
            pool.shutdown(wait=True, cancel_futures=True)
            bar.close()
        seconds = time.perf_counter() - t0
        first = ranges[0][1] - ranges[0][0]
        steady = (n_frames - first) / (time.perf_counter() - t_first) if t_first and n_frames > first else float("nan")
        return n_frames, seconds, steady

    def _frame(self, g: int) -> tuple[Path, str | None]:
        """Path of global frame g and, if validation found it unreadable, why."""
        k, i = self._locate(g)
        traj_id = self.plan.traj_ids[k]
        return Path(self.options.data_dir) / traj_id / frame_name(i), self.plan.missing.get(traj_id, {}).get(i)

    def _decode(self, frame: tuple[Path, str | None]) -> tuple[np.ndarray | None, str | None]:
        path, known_bad = frame
        return (None, known_bad) if known_bad is not None else decode_frame(path, self.vision.preprocess)

    def _locate(self, g: int) -> tuple[int, int]:
        k = int(np.searchsorted(self.offsets, g, side="right")) - 1
        return k, g - int(self.offsets[k])

    def _collect(self, lo: int, hi: int, out: jax.Array, failures: dict[int, str]) -> None:
        rows = np.asarray(out)  # (B, dim) float16; waits for this batch only
        k_first, _ = self._locate(lo)
        k_last, _ = self._locate(hi - 1)
        for k in range(k_first, k_last + 1):
            if k not in self.todo:
                continue  # a finished trajectory sharing the batch: its rows are already cached
            base, n = int(self.offsets[k]), int(self.plan.frame_counts[k])
            a, z = max(lo, base), min(hi, base + n)  # global frames of k in this batch
            feats = self._features.setdefault(k, np.empty((n, self.vision.dim), np.float16))
            feats[a - base: z - base] = rows[a - lo: z - lo]
            for r, reason in failures.items():
                if a <= lo + r < z:
                    self._missing.setdefault(k, {})[lo + r - base] = reason
            self._filled[k] = self._filled.get(k, 0) + (z - a)
            if self._filled[k] == n:
                self._finish(k)

    def _finish(self, k: int) -> None:
        traj_id = self.plan.traj_ids[k]
        feats, missing = self._features.pop(k), self._missing.pop(k, {})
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
            self.job.work.write_features(traj_id, feats)
            self.done.add(traj_id)
        self.todo.discard(k)
        if self.on_trajectory_done is not None:
            self.on_trajectory_done(traj_id)


def _assemble(job: _SplitJob, encoders: Encoders, options: ExtractOptions,
              failed: dict[str, list[Problem]]) -> tuple[FeatureStore, ValidationReport]:
    """Stream the finished trajectories into the store, in split order; returns the final report."""
    vision, text = encoders.vision, encoders.text
    report = job.report
    rejected: dict[str, list[Problem]] = {}
    missing: list[Problem] = []  # frames found undecodable while encoding (validation's are reported)
    source = {"extractor": EXTRACTOR, "urbannav_jax_version": __version__, "dataset": job.params["dataset"],
              "split": job.name, "split_file": job.params["split_file"], "crop": job.params["preprocess"]["crop"],
              "resize": job.params["preprocess"]["resize"], "dtype": options.dtype, "report": job.report_path.name,
              "extraction": job.params}
    ids = [t for t in job.plan.traj_ids if t not in failed]
    bar = _TextProgress(options.progress, job.name)
    read = lambda t: read_trajectory(options.data_dir, t, pose_stride=options.pose_stride)
    with StoreWriter(job.store_path, d_v=vision.dim, d_t=text.dim, pose_stride=options.pose_stride,
                     encoders={"visual": vision.name, "text": text.name}, source=source,
                     overwrite=True) as writer, \
            ThreadPoolExecutor(max(1, options.workers)) as pool:
        for traj_id, tr in zip(ids, _ordered_map(pool, _catching(read), ids, 4 * max(1, options.workers))):
            if isinstance(tr, LayoutError):
                raise ExtractError(f"{tr} (the dataset changed since validation; pass --restart)")
            feats = job.work.load_features(traj_id)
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
                                      frame_valid=None if valid.all() else valid.astype(np.uint8))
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


# ----------------------------------------------------------------------------- the run


def _check_inputs(options: ExtractOptions) -> None:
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


def _check_encoders_match(options: ExtractOptions, encoders: Encoders) -> None:
    v = encoders.vision
    loaded = (v.preprocess.crop, v.preprocess.resize, v.dtype, v.pool_grid)
    size = lambda x: None if x is None else tuple(x)
    asked = (size(options.crop), size(options.resize), options.dtype, size(options.pool_grid))
    if loaded != asked:
        raise ExtractError(f"extract(): encoders loaded with crop, resize, dtype, pool_grid = {loaded}, "
                           f"the options say {asked}")


def load_encoders(options: ExtractOptions, devices: Sequence[jax.Device] | None = None) -> Encoders:
    from urbannav_jax.encoders import ImagePreprocess

    preprocess = ImagePreprocess(resize=options.resize, crop=options.crop)
    return Encoders.load(options.vision_encoder, options.text_encoder, preprocess=preprocess, dtype=options.dtype,
                         pool_grid=options.pool_grid, batch_size=options.batch_size,
                         text_batch_size=options.text_batch_size, devices=devices)


def extract(options: ExtractOptions, *, encoders: Encoders | None = None,
            on_trajectory_done: Callable[[str], None] | None = None,
            log: Callable[[str], None] = print) -> dict[str, SplitResult]:
    """Extract every split of ``options``; see the module docstring.

    Every split is validated (or its work directory checked) before any frame is encoded, so a
    strict-mode failure or a parameter mismatch stops the run early. ``encoders`` defaults to
    ``load_encoders(options)`` (pass one to reuse compiled encoders across calls).
    ``on_trajectory_done(traj_id)`` is called after each trajectory's features are saved.
    """
    _check_inputs(options)
    if encoders is None:
        encoders = load_encoders(options)
    _check_encoders_match(options, encoders)
    v, t = encoders.vision, encoders.text
    log(f"encoders: visual {v.name} ({v.dim}-d, {len(v.devices)} device(s), batch {v.batch_size}), "
        f"text {t.name} ({t.dim}-d)")
    Path(options.out).mkdir(parents=True, exist_ok=True)
    jobs = [_prepare(options, name, Path(f), encoders) for name, f in options.splits.items()]
    for job in jobs:
        if job.plan is not None and not job.resumed:
            r = job.report
            log(f"{job.name}: {r.n_requested} trajectories requested, {len(r.good)} good, {len(r.bad)} skipped "
                f"(report: {job.report_path}, summary: {job.report_path.with_suffix('.txt')})")
            for problems in itertools.islice(r.bad.values(), 3):
                log(f"  skipped {problems[0]}")
            if len(r.bad) > 3:
                log(f"  ... and {len(r.bad) - 3} more")

    results: dict[str, SplitResult] = {}
    for job in jobs:
        if job.plan is None:
            store = FeatureStore.open(job.store_path)
            log(f"{job.name}: {job.store_path} already extracted with these parameters (--restart rebuilds it)")
            report = _report_from_dict(json.loads(job.report_path.read_text())) if job.report_path.is_file() else None
            results[job.name] = SplitResult(store, report, 0, 0.0, float("nan"), store.num_trajectories)
            continue
        encoding = _Encoding(job, encoders, options, on_trajectory_done)
        resumed = len(encoding.done) + len(encoding.failed)
        if job.resumed:
            log(f"{job.name}: resuming {job.work.path}: {resumed} of {len(job.plan.traj_ids)} trajectories finished")
        frames, seconds, steady = encoding.run()
        if frames:
            log(f"{job.name}: encoded {frames} frames in {seconds:.1f} s ({frames / seconds:.1f} frames/s; "
                f"{steady:.1f} frames/s after the first batch, which compiles) on {len(v.devices)} device(s), "
                f"batch {v.batch_size}")
        store, report = _assemble(job, encoders, options, encoding.failed)
        report.write(job.report_path)
        job.work.remove()
        c = store.counts
        log(f"{job.name}: wrote {job.store_path} ({c['trajectories']} trajectories, {c['frames']} frames, "
            f"{c['instructions']} unique instructions, {c['targets']} targets); {len(report.bad)} of "
            f"{len(report.good) + len(report.bad)} trajectories skipped (see {job.report_path})")
        results[job.name] = SplitResult(store, report, frames, seconds, steady, resumed)
    return results


# ----------------------------------------------------------------------------- CLI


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


def _split_arg(text: str) -> tuple[str, Path]:
    name, sep, path = text.partition("=")
    if not sep or not name or not path:
        raise argparse.ArgumentTypeError(f"expected NAME=FILE (e.g. train=splits/train.pkl), got {text!r}")
    return name, Path(path)


def build_parser(prog: str = "python -m urbannav_jax.extract") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Encode an official-layout UrbanNav dataset into feature "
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
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """CLI entry point (``python -m urbannav_jax.extract``, ``urbannav extract``); returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    splits: dict[str, Path] = {}
    for name, path in args.split:
        if name in splits:
            parser.error(f"--split {name}: given twice")
        splits[name] = path
    options = ExtractOptions(
        data_dir=args.data, splits=splits, text_encoder=args.text_encoder, vision_encoder=args.vision_encoder,
        out=args.out, crop=args.crop, resize=args.resize, pool_grid=args.pool_grid, batch_size=args.batch_size,
        text_batch_size=args.text_batch_size, dtype=args.dtype, strict=args.strict, workers=args.workers,
        restart=args.restart, allow_missing_frames=args.allow_missing_frames, image_check=args.images,
        progress=not args.no_progress)
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    from urbannav_jax.encoders import CheckpointError

    try:
        extract(options)
    except (ExtractError, ValidationError, SplitFileError, CheckpointError, StoreError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\ninterrupted: finished trajectories are kept; rerun the same command to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
