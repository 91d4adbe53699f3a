"""The feature store, schema version 1 (docs/ARCHITECTURE.md): the validated, lazily memory-mapped
reader; ``store_format.py`` holds the schema, ``store_writer.py`` the writer.

Every array is a raw little-endian C-order ``<name>.bin``; ``manifest.json`` holds its dtype, shape
and SHA-256. Raw files rather than ``.npy`` so the writer can append rows of a 10 GB array while
hashing them, and the reader can map them without parsing a header.

    with StoreWriter(path, d_v=384, d_t=512, encoders={...}) as w:
        w.add_trajectory("vid_0001", poses_Px7, visual_FxDv, targets=[Target(...)])
        w.finish(text_features=encode)          # encode(list[str]) -> (n, d_t)
    store = FeatureStore.open(path)
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax import atomic
from urbannav_jax.data.store_format import (
    _COUNTS,
    _FINITE_SCANS,
    _HASH_CHUNK,
    _OPTIONAL_SCHEMA,
    _ROWS,
    _SCHEMA,
    _VERIFY_MODES,
    MANIFEST,
    SCHEMA_VERSION,
    VERIFIED,
    VERIFIED_SCHEMA,
    IntegrityReport,
    StoreError,
    Target,
    VerifyMode,
    _fill,
    _le,
    valid_prefix_len,
)

# The format's public names, importable from here as before it had a module of its own.
__all__ = ["MANIFEST", "SCHEMA_VERSION", "FeatureStore", "IntegrityReport", "StoreError", "Target", "VerifyMode",
           "open_splits", "valid_prefix_len"]


class _Array:
    """A store array as a read-only attribute (``store.visual``), memmapped on first use."""

    def __set_name__(self, owner, name: str):
        self.name = name

    def __get__(self, store: FeatureStore | None, owner=None):
        if store is None:
            return self
        return store.array(self.name)


class FeatureStore:
    """A validated store; arrays are ``np.memmap`` views opened on first access.

    Pickles without its maps (each Grain worker opens its own), and reading one sample is a
    handful of small slices: nothing is loaded eagerly.
    """

    visual = _Array()
    frame_valid = _Array()
    text = _Array()
    instruction_bytes = _Array()
    instruction_offsets = _Array()
    traj_id_bytes = _Array()
    traj_id_offsets = _Array()
    poses = _Array()
    traj_pose_offset = _Array()
    traj_pose_len = _Array()
    traj_frame_offset = _Array()
    traj_frame_len = _Array()
    traj_len = _Array()
    traj_step_scale = _Array()
    target_traj = _Array()
    target_goal = _Array()
    target_instr = _Array()
    target_distance = _Array()
    target_bbox = _Array()
    goal_traj = _Array()
    goal_t = _Array()
    goal_target_offset = _Array()
    goal_target_count = _Array()
    frames = _Array()  # optional: check has_frames

    def __init__(self, path: Path, manifest: dict[str, Any]):
        self.path = path
        self.manifest = manifest
        self._maps: dict[str, np.ndarray] = {}
        self._traj_index: dict[str, int] | None = None
        self._available: tuple[np.ndarray | None] | None = None  # see _available_rows

    @classmethod
    def open(cls, path: str | os.PathLike) -> FeatureStore:
        """Read and check the manifest and that every array file has exactly its bytes."""
        path = Path(path)
        manifest = _read_manifest(path)
        for name, meta in manifest["arrays"].items():
            f = path / meta["file"]
            want = math.prod(meta["shape"]) * _le(meta["dtype"]).itemsize
            if not f.is_file():
                raise StoreError(f"{f}: array file {name!r} is missing")
            have = f.stat().st_size
            if have != want:
                kind = "truncated" if have < want else "wrong size"
                raise StoreError(f"{f}: {kind}: {have} bytes, shape {meta['shape']} {meta['dtype']} "
                                 f"needs {want}")
        store = cls(path, manifest)
        store._check_small_tables()
        return store

    # -- pickling: drop the maps, reopen lazily

    def __getstate__(self) -> dict[str, Any]:
        return {"path": self.path, "manifest": self.manifest}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(state["path"], state["manifest"])

    def __repr__(self) -> str:
        c = self.manifest["counts"]
        return (f"FeatureStore({str(self.path)!r}, trajectories={c['trajectories']}, goals={c['goals']}, "
                f"d_v={self.d_v}, d_t={self.d_t})")

    # -- raw arrays

    def array(self, name: str) -> np.ndarray:
        """The named array: a read-only view of its memory map (an empty array for zero rows)."""
        a = self._maps.get(name)
        if a is None:
            meta = self.manifest["arrays"][name]
            shape, dtype = tuple(meta["shape"]), _le(meta["dtype"])
            if math.prod(shape) == 0:  # mmap cannot map an empty file
                a = np.empty(shape, dtype=dtype)
            else:
                # A plain ndarray view of the map (the map stays alive as its base): indexing a
                # np.memmap subclass costs several microseconds a call, too much per sample.
                a = np.memmap(self.path / meta["file"], dtype=dtype, mode="r", shape=shape).view(np.ndarray)
            self._maps[name] = a
        return a

    # -- sizes

    @property
    def d_v(self) -> int:
        return int(self.manifest["d_v"])

    @property
    def d_t(self) -> int:
        return int(self.manifest["d_t"])

    @property
    def pose_stride(self) -> int:
        return int(self.manifest["pose_stride"])

    @property
    def counts(self) -> dict[str, int]:
        return dict(self.manifest["counts"])

    @property
    def num_trajectories(self) -> int:
        return int(self.manifest["counts"]["trajectories"])

    @property
    def num_goals(self) -> int:
        return int(self.manifest["counts"]["goals"])

    @property
    def num_targets(self) -> int:
        return int(self.manifest["counts"]["targets"])

    @property
    def num_instructions(self) -> int:
        return int(self.manifest["counts"]["instructions"])

    @property
    def has_frames(self) -> bool:
        """Whether the store holds the frames' pixels (``frame_pixels``)."""
        return "frames" in self.manifest["arrays"]

    @property
    def frame_size(self) -> int | None:
        """S of the stored (S, S, 3) frames, None without frames."""
        return int(self.manifest["frame_size"]) if self.has_frames else None

    # -- per-item access

    def traj_id(self, i: int) -> str:
        off = self.traj_id_offsets
        return bytes(self.traj_id_bytes[off[i]: off[i + 1]]).decode("utf-8")

    def traj_index(self, traj_id: str) -> int:
        """Index of a trajectory id (the id table is decoded once, on first call)."""
        if self._traj_index is None:
            self._traj_index = {self.traj_id(i): i for i in range(self.num_trajectories)}
        try:
            return self._traj_index[traj_id]
        except KeyError:
            raise KeyError(f"{self.path}: no trajectory {traj_id!r}") from None

    def instruction(self, i: int) -> str:
        off = self.instruction_offsets
        return bytes(self.instruction_bytes[off[i]: off[i + 1]]).decode("utf-8")

    def trajectory_poses(self, i: int) -> np.ndarray:
        """(P, 7) raw 5 Hz rows of trajectory i, NaN kept (a view)."""
        off, n = int(self.traj_pose_offset[i]), int(self.traj_pose_len[i])
        return self.poses[off: off + n]

    def poses_1hz(self, i: int) -> np.ndarray:
        """(traj_len[i], 7) the 1 Hz poses the sampler uses: ``[::pose_stride]``, cut at the first NaN."""
        return self.trajectory_poses(i)[:: self.pose_stride][: int(self.traj_len[i])]

    def frame_features(self, i: int, frame_indices: np.ndarray | Sequence[int]) -> np.ndarray:
        """(n, d_v) float16 features of trajectory i's frames.

        A missing frame (``frame_valid == 0``) or an index past the last frame falls back to the
        previous available frame, as the authors' loader walks back through its cache; before the
        first available frame (which the authors' loop never terminates on) the first one is used.
        """
        return self._frame_rows(self.visual, i, frame_indices)

    def frame_pixels(self, i: int, frame_indices: np.ndarray | Sequence[int]) -> np.ndarray:
        """(n, S, S, 3) uint8 RGB pixels of trajectory i's frames, with ``frame_features``'s
        fallback for a missing frame (so pixels and features always show the same frame)."""
        if not self.has_frames:
            raise StoreError(f"{self.path}: this store holds no frames (build it with frames, e.g. "
                             "`extract --frames 224`, or read pixels from another frame source)")
        return self._frame_rows(self.frames, i, frame_indices)

    def available_frames(self, i: int, frame_indices: np.ndarray | Sequence[int]) -> np.ndarray:
        """(n,) int64 the frames of trajectory i that ``frame_features`` reads for
        ``frame_indices``: each index, or the previous available frame (see there)."""
        idx = np.asarray(frame_indices, dtype=np.int64)
        if idx.size and idx.min() < 0:
            raise IndexError(f"{self.path}: trajectory {i}: negative frame index {int(idx.min())}")
        off, n = int(self.traj_frame_offset[i]), int(self.traj_frame_len[i])
        idx = np.minimum(idx, n - 1)
        valid = np.asarray(self.frame_valid[off: off + n], dtype=bool)
        if not valid.all():
            prev = np.maximum.accumulate(np.where(valid, np.arange(n), -1))
            idx = prev[idx]
            idx = np.where(idx < 0, int(np.argmax(valid)), idx)
        return idx

    def frame_rows(self, traj: np.ndarray, frame_indices: np.ndarray) -> np.ndarray:
        """Rows of the store's frame arrays (``visual``, ``frames``) for frames of many trajectories
        at once: ``traj`` (N,), ``frame_indices`` (N, K) -> (N, K) int64, each the row of
        ``available_frames(traj[n], frame_indices[n])`` (the sampler's batch path: one gather
        for a whole batch instead of a read per sample)."""
        traj = np.asarray(traj, dtype=np.int64)
        idx = np.asarray(frame_indices, dtype=np.int64)
        if idx.size and idx.min() < 0:
            raise IndexError(f"{self.path}: negative frame index {int(idx.min())}")
        n = np.asarray(self.traj_frame_len)[traj][:, None]
        rows = np.asarray(self.traj_frame_offset)[traj][:, None] + np.minimum(idx, n - 1)
        available = self._available_rows()
        return rows if available is None else available[rows]

    def _available_rows(self) -> np.ndarray | None:
        """(F,) the row each frame row reads (itself, or its trajectory's previous available
        frame, or its first), built once; None when every frame is available."""
        if self._available is None:
            valid = np.asarray(self.frame_valid, dtype=bool)
            if valid.all():
                self._available = (None,)
                return None
            rows = np.arange(valid.size, dtype=np.int64)
            first = np.asarray(self.traj_frame_offset, dtype=np.int64)
            traj_of = np.repeat(np.arange(first.size), np.asarray(self.traj_frame_len))
            first_valid = first + np.array([np.argmax(valid[o: o + m]) for o, m in
                                            zip(first, np.asarray(self.traj_frame_len))], dtype=np.int64)
            prev = np.maximum.accumulate(np.where(valid, rows, -1))
            self._available = (np.where(prev >= first[traj_of], prev, first_valid[traj_of]),)
        return self._available[0]

    def _frame_rows(self, array: np.ndarray, i: int, frame_indices) -> np.ndarray:
        off = int(self.traj_frame_offset[i])
        idx = self.available_frames(i, frame_indices)
        if idx.size and (np.diff(idx) == 1).all():  # the common case: one contiguous read
            lo = off + int(idx[0])
            return np.array(array[lo: lo + idx.size])
        return np.asarray(array[off + idx])

    def text_features(self, instr_ids: np.ndarray | Sequence[int] | int) -> np.ndarray:
        """(n, d_t) float16 (or (d_t,) for a scalar id)."""
        return np.asarray(self.text[instr_ids])

    # -- integrity

    def verify(self) -> None:
        """Recompute every array's SHA-256 (streaming), scan features and poses for NaN/inf and
        check the index tables' invariants. Records nothing (see ``check_integrity``)."""
        for name in self.manifest["arrays"]:
            self._hash_and_scan(name)
        self._check_tables()

    def check_integrity(self, mode: VerifyMode = "first_use") -> IntegrityReport:
        """Check the array files against the manifest before the store is used for work.

        ``first_use``: hash each file once and record its size, mtime and SHA-256 in
        ``<store>/.verified.json``; later calls rehash only a file whose size or mtime changed
        (a store overwritten in place). ``always``: rehash every file. ``never``: trust the files.
        Hashing also scans features and poses for NaN/inf. A mismatch is a StoreError naming the
        file; a store directory that cannot be written is still checked, just not recorded.
        """
        if mode not in _VERIFY_MODES:
            raise StoreError(f"{self.path}: verify mode {mode!r}, expected one of {list(_VERIFY_MODES)}")
        arrays = self.manifest["arrays"]
        if mode == "never":
            return IntegrityReport(0, 0, len(arrays), 0.0)
        t0 = time.perf_counter()
        before = self._read_record() if mode == "first_use" else {}
        record, hashed, nbytes = {}, 0, 0
        for name, meta in arrays.items():
            st = (self.path / meta["file"]).stat()
            entry = {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha256": meta["sha256"]}
            if before.get(meta["file"]) != entry:
                self._hash_and_scan(name)
                hashed, nbytes = hashed + 1, nbytes + st.st_size
            record[meta["file"]] = entry
        if hashed:
            self._check_tables()
        if record != before:
            try:
                atomic.write_text(self.path / VERIFIED, json.dumps(
                    {"schema": VERIFIED_SCHEMA, "files": record}, indent=1, sort_keys=True))
            except OSError as e:
                warnings.warn(f"{self.path}: verification not recorded ({e}); it will run again", stacklevel=2)
        return IntegrityReport(hashed, nbytes, len(arrays) - hashed, time.perf_counter() - t0)

    def _read_record(self) -> dict[str, dict[str, Any]]:
        """The last recorded verification; a missing or unreadable record means none."""
        try:
            data = json.loads((self.path / VERIFIED).read_text())
        except (OSError, ValueError):
            return {}
        files = data.get("files") if isinstance(data, dict) and data.get("schema") == VERIFIED_SCHEMA else None
        return files if isinstance(files, dict) else {}

    def _hash_and_scan(self, name: str) -> None:
        """Stream one array file: its SHA-256 against the manifest, and the NaN/inf scan."""
        meta = self.manifest["arrays"][name]
        f = self.path / meta["file"]
        dtype, row_shape = _le(meta["dtype"]), tuple(meta["shape"][1:])
        row_bytes = max(1, math.prod(row_shape) * dtype.itemsize)
        buf = bytearray(max(1, _HASH_CHUNK // row_bytes) * row_bytes)
        scan = _FINITE_SCANS.get(name)
        sha, row, bad = hashlib.sha256(), 0, []
        with open(f, "rb", buffering=0) as fh:
            while n := _fill(fh, memoryview(buf)):
                chunk = memoryview(buf)[:n]
                sha.update(chunk)
                if scan is not None and n % row_bytes == 0:  # whole rows, except in a file cut short
                    rows = np.frombuffer(chunk, dtype=dtype).reshape(-1, *row_shape)
                    bad.append(row + np.flatnonzero(scan(rows)))
                row += n // row_bytes
        if sha.hexdigest() != meta["sha256"]:
            raise StoreError(f"{f}: SHA-256 mismatch for array {name!r}: the file changed since the store "
                             "was written (overwritten in place, or corrupt); rebuild the store")
        rows = np.concatenate(bad) if bad else np.empty(0, np.int64)
        if name == "poses" and rows.size:
            rows = self._bad_pose_rows(rows)
        if rows.size:
            self._report_nonfinite(name, f, rows)

    def _bad_pose_rows(self, nonfinite: np.ndarray) -> np.ndarray:
        """Of the pose rows holding NaN/inf, those that are faults: inf, or NaN inside the usable
        1 Hz prefix (``traj_len``) the writer measured."""
        off = self.traj_pose_offset
        t = np.searchsorted(off, nonfinite, side="right") - 1
        k = nonfinite - off[t]
        in_prefix = (k % self.pose_stride == 0) & (k // self.pose_stride < self.traj_len[t])
        return nonfinite[in_prefix | np.isinf(self.poses[nonfinite]).any(axis=1)]

    def _report_nonfinite(self, name: str, f: Path, rows: np.ndarray) -> None:
        r = int(rows[0])
        if name == "text":
            where = f"instruction {r} ({self.instruction(r)[:40]!r})"
        else:
            off = self.traj_frame_offset if name == "visual" else self.traj_pose_offset
            t = int(np.searchsorted(off, r, side="right")) - 1
            unit = "frame" if name == "visual" else "5 Hz pose row"
            where = f"trajectory {self.traj_id(t)!r} {unit} {r - int(off[t])}"
        what = ("inf, or NaN before the trajectory's recorded end (NaN marks a lost pose and may only "
                "follow it)") if name == "poses" else "NaN or inf"
        raise StoreError(f"{f}: array {name!r} row {r} ({where}) holds {what}; {rows.size} such row(s)")

    def _check_small_tables(self) -> None:
        """Checks cheap enough for every open (one value per trajectory); the full scan of
        features and poses is ``check_integrity``'s."""
        def fail(name: str, t: int, value, expected: str) -> None:
            raise StoreError(f"{self.path / self.manifest['arrays'][name]['file']}: array {name!r} row {t} "
                             f"(trajectory {self.traj_id(t)!r}) is {value}, expected {expected} (the file is "
                             "corrupt; rebuild the store)")

        scale = self.traj_step_scale
        bad = ~np.isfinite(scale) | (scale < 0)
        if bad.any():
            t = int(np.argmax(bad))
            fail("traj_step_scale", t, float(scale[t]), "a finite number >= 0")
        n, rows = self.traj_len, -(-self.traj_pose_len // self.pose_stride)  # 1 Hz rows each trajectory has
        bad = (n < 0) | (n > rows)
        if bad.any():
            t = int(np.argmax(bad))
            fail("traj_len", t, int(n[t]), f"0..{int(rows[t])} (its 1 Hz pose rows)")

    def _check_tables(self) -> None:
        def fail(what: str) -> None:
            raise StoreError(f"{self.path}: inconsistent index tables: {what}")

        c = self.manifest["counts"]
        for name, total, key in (("pose", c["pose_rows"], "traj_pose"), ("frame", c["frames"], "traj_frame")):
            off, n = self.array(f"{key}_offset"), self.array(f"{key}_len")
            if len(off) and (off[0] != 0 or (off[1:] != (off + n)[:-1]).any() or off[-1] + n[-1] != total):
                fail(f"{key}_offset/{key}_len do not tile the {name} rows")
        for name, total in (("instruction", len(self.instruction_bytes)), ("traj_id", len(self.traj_id_bytes))):
            off = self.array(f"{name}_offsets")
            if off[0] != 0 or off[-1] != total or (np.diff(off) < 0).any():
                fail(f"{name}_offsets")
        tt, tg = self.target_traj, self.target_goal
        if len(tt) and ((np.diff(tt) < 0).any() or ((np.diff(tt) == 0) & (np.diff(tg) < 0)).any()):
            fail("targets not sorted by (trajectory, t_g)")
        if len(tt) and (tg >= self.traj_frame_len[tt]).any():
            fail("target_goal past the trajectory's frames")
        if len(self.target_instr) and self.target_instr.max() >= c["instructions"]:
            fail("target_instr out of range")
        go, gc = self.goal_target_offset, self.goal_target_count
        if gc.sum() != c["targets"] or (len(go) and (tt[go] != self.goal_traj).any()) or \
                (len(go) and (tg[go] != self.goal_t).any()):
            fail("goal table does not match the targets")


def _read_manifest(path: Path) -> dict[str, Any]:
    f = path / MANIFEST
    if not path.is_dir():
        raise StoreError(f"{path}: no feature store here (directory missing)")
    if not f.is_file():
        raise StoreError(f"{f}: manifest missing (an incomplete or foreign directory?)")
    try:
        m = json.loads(f.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise StoreError(f"{f}: not valid JSON: {e}") from None
    if not isinstance(m, dict):
        raise StoreError(f"{f}: expected a JSON object")
    if m.get("schema_version") != SCHEMA_VERSION:
        raise StoreError(f"{f}: schema_version {m.get('schema_version')!r}, this reader reads {SCHEMA_VERSION}")
    for key in ("d_v", "d_t", "pose_stride", "counts", "arrays"):
        if key not in m:
            raise StoreError(f"{f}: field {key!r} missing")
    counts, arrays = m["counts"], m["arrays"]
    if not isinstance(counts, dict) or any(not isinstance(counts.get(k), int) or counts[k] < 0 for k in _COUNTS):
        raise StoreError(f"{f}: counts must hold non-negative ints {list(_COUNTS)}, got {counts!r}")
    if not isinstance(arrays, dict):
        raise StoreError(f"{f}: field 'arrays' must be an object")
    dims = {"d_v": m["d_v"], "d_t": m["d_t"], "7": 7, "4": 4}
    for name, (dtype, trailing) in _SCHEMA.items():
        meta = arrays.get(name)
        if not isinstance(meta, dict) or not {"file", "dtype", "shape", "sha256"} <= set(meta):
            raise StoreError(f"{f}: arrays.{name} missing or lacks file/dtype/shape/sha256")
        shape = meta["shape"]
        if not isinstance(shape, list) or not shape or any(
                isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in shape):
            raise StoreError(f"{f}: arrays.{name}.shape must be a list of non-negative ints, got {shape!r}")
        want_shape = [_ROWS[name](counts) if name in _ROWS else meta["shape"][0],
                      *(dims[t] for t in trailing)]
        if meta["dtype"] != dtype or list(meta["shape"]) != want_shape:
            raise StoreError(f"{f}: arrays.{name} is {meta['dtype']} {meta['shape']}, expected {dtype} {want_shape}")
        if Path(meta["file"]).name != meta["file"]:
            raise StoreError(f"{f}: arrays.{name}.file must be a plain file name, got {meta['file']!r}")
    if "frames" in arrays:
        size = m.get("frame_size")
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise StoreError(f"{f}: arrays.frames present but frame_size is {size!r} (expected a positive int)")
        dims.update(frame_size=size, **{"3": 3})
    for name, (dtype, trailing) in _OPTIONAL_SCHEMA.items():
        meta = arrays.get(name)
        if meta is None:
            continue
        if not isinstance(meta, dict) or not {"file", "dtype", "shape", "sha256"} <= set(meta):
            raise StoreError(f"{f}: arrays.{name} lacks file/dtype/shape/sha256")
        want_shape = [_ROWS[name](counts), *(dims[t] for t in trailing)]
        if meta["dtype"] != dtype or meta["shape"] != want_shape:
            raise StoreError(f"{f}: arrays.{name} is {meta['dtype']} {meta['shape']}, expected {dtype} {want_shape}")
        if not isinstance(meta["file"], str) or Path(meta["file"]).name != meta["file"]:
            raise StoreError(f"{f}: arrays.{name}.file must be a plain file name, got {meta['file']!r}")
    return m


def open_splits(root: str | os.PathLike, names: Iterable[str]) -> dict[str, FeatureStore]:
    """``{split: FeatureStore}`` for the split directories under ``root``."""
    return {n: FeatureStore.open(Path(root) / n) for n in names}
