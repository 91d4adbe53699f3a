"""Writing a feature store: a streaming atomic writer (rows appended and hashed as they come, the
store published by one rename).

    with StoreWriter(path, d_v=384, d_t=512, encoders={...}) as w:
        w.add_trajectory("vid_0001", poses_Px7, visual_FxDv, targets=[Target(...)])
        w.finish(text_features=encode)          # encode(list[str]) -> (n, d_t)
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import os
import shutil
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax.data.geometry import step_scale
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.data.store_format import (
    _SCHEMA,
    MANIFEST,
    SCHEMA_VERSION,
    StoreError,
    Target,
    _le,
    valid_prefix_len,
)

TEXT_CHUNK = 4096  # unique strings per text_features(...) call


class _ArrayStream:
    """Appends rows of one array to its raw file, hashing the bytes on the way out."""

    def __init__(self, directory: Path, name: str, dtype: str, row_shape: tuple[int, ...]):
        self.name, self.dtype, self.row_shape = name, _le(dtype), row_shape
        self.file = f"{name}.bin"
        self.rows = 0
        self._sha = hashlib.sha256()
        self._fh = open(directory / self.file, "wb")

    def append(self, rows: np.ndarray) -> None:
        rows = np.ascontiguousarray(rows, dtype=self.dtype)
        assert rows.shape[1:] == self.row_shape, (self.name, rows.shape, self.row_shape)
        if rows.size == 0:
            return
        buf = memoryview(rows).cast("B")
        self._fh.write(buf)
        self._sha.update(buf)
        self.rows += rows.shape[0]

    def close(self) -> dict[str, Any]:
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self._fh.close()
        return {"file": self.file, "dtype": self.dtype.name, "shape": [self.rows, *self.row_shape],
                "sha256": self._sha.hexdigest()}

    def discard(self) -> None:
        if not self._fh.closed:
            self._fh.close()


def _as_float_array(x: Any, ndim: int, where: str, what: str) -> np.ndarray:
    a = np.asarray(x)
    if a.ndim != ndim or not (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.integer)):
        raise StoreError(f"{where}: {what} must be a {ndim}-d real array, got shape {a.shape} dtype {a.dtype}")
    return a


class StoreWriter:
    """Builds a store in ``<path>.tmp-<pid>`` and renames it into place on ``finish()``.

    Frames, poses and strings stream to disk as trajectories arrive (the visual array is never
    held in memory); the target table (~3M rows on the real data) is kept in memory, sorted by
    (trajectory, t_g) and turned into goals at ``finish()``.
    """

    def __init__(self, path: str | os.PathLike, *, d_v: int, d_t: int, pose_stride: int = 5,
                 encoders: dict[str, str] | None = None, source: dict[str, Any] | None = None,
                 overwrite: bool = False):
        self.path = Path(path)
        for name, v in (("d_v", d_v), ("d_t", d_t), ("pose_stride", pose_stride)):
            if isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 1:
                raise StoreError(f"StoreWriter({self.path}): {name} must be a positive int, got {v!r}")
        if self.path.exists() and not overwrite:
            raise StoreError(f"{self.path} already exists (pass overwrite=True to replace it)")
        self.d_v, self.d_t, self.pose_stride = int(d_v), int(d_t), int(pose_stride)
        self.encoders = dict(encoders or {})
        self.source = dict(source or {})
        self.overwrite = overwrite
        self.tmp = self.path.with_name(f"{self.path.name}.tmp-{os.getpid()}")
        if self.tmp.exists():  # a crashed writer of a previous process with our pid
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self._done = False
        s = lambda name, row=(): _ArrayStream(self.tmp, name, _SCHEMA[name][0], row)
        self._visual = s("visual", (self.d_v,))
        self._frame_valid = s("frame_valid")
        self._poses = s("poses", (7,))
        self._instr_bytes = s("instruction_bytes")
        self._traj_id_bytes = s("traj_id_bytes")
        self._streams = [self._visual, self._frame_valid, self._poses, self._instr_bytes,
                         self._traj_id_bytes]
        self._instr_ids: dict[str, int] = {}
        self._instr_offsets: list[int] = [0]
        self._traj_ids: dict[str, int] = {}
        self._traj_id_offsets: list[int] = [0]
        self._traj: dict[str, list] = {k: [] for k in (
            "traj_pose_offset", "traj_pose_len", "traj_frame_offset", "traj_frame_len", "traj_len",
            "traj_step_scale")}
        self._targets: dict[str, list[np.ndarray]] = {k: [] for k in (
            "target_traj", "target_goal", "target_instr", "target_distance", "target_bbox")}

    # -- context manager: an exception (or leaving without finish) removes the temp dir

    def __enter__(self) -> StoreWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if self._done:
            return
        self.abort()
        if exc_type is None:
            raise StoreError(f"StoreWriter({self.path}): left the `with` block without finish(); "
                             "nothing was written")

    def abort(self) -> None:
        """Discard everything written so far."""
        for st in self._streams:
            st.discard()
        shutil.rmtree(self.tmp, ignore_errors=True)
        self._done = True

    @property
    def num_trajectories(self) -> int:
        return len(self._traj_ids)

    # -- input

    def add_trajectory(self, traj_id: str, poses: np.ndarray, visual: np.ndarray,
                       targets: Iterable[Target | Sequence] = (),
                       frame_valid: np.ndarray | None = None, frames: np.ndarray | None = None) -> int:
        """Append one trajectory; returns its index.

        poses (P, 7) 5 Hz rows ``x y z qx qy qz qw`` (NaN allowed; the 1 Hz prefix before the first
        NaN is the usable trajectory); visual (F, d_v) 1 Hz frame features; frame_valid (F,) 0/1
        (0 = feature missing: its row is stored as zeros and readers fall back to the previous
        frame); targets: ``Target(t_g, instruction, distance, bbox)`` with 0 <= t_g < F; frames
        (F, S, S, 3) uint8 RGB pixels of the same frames (optional, but given for every trajectory
        of a store or for none; S fixed by the first trajectory).
        """
        if self._done:
            raise StoreError(f"StoreWriter({self.path}): add_trajectory after finish()/abort()")
        if not isinstance(traj_id, str) or not traj_id:
            raise StoreError(f"{self.path}: traj_id must be a non-empty str, got {traj_id!r}")
        where = f"{self.path}: trajectory {traj_id!r}"
        if traj_id in self._traj_ids:
            raise StoreError(f"{where}: added twice")

        poses, sub, n1 = self._check_poses(poses, where)
        visual16, valid = self._check_visual(visual, frame_valid, where)
        n_frames = visual16.shape[0]
        tg, ti, td, tb = self._parse_targets(targets, n_frames, where)
        pixels = self._check_frames(frames, n_frames, valid, where)

        idx = len(self._traj_ids)
        self._traj["traj_pose_offset"].append(self._poses.rows)
        self._traj["traj_pose_len"].append(poses.shape[0])
        self._traj["traj_frame_offset"].append(self._visual.rows)
        self._traj["traj_frame_len"].append(n_frames)
        self._traj["traj_len"].append(n1)
        self._traj["traj_step_scale"].append(step_scale(sub[:n1]))
        self._poses.append(poses)
        self._visual.append(visual16)
        self._frame_valid.append(valid.astype(np.uint8))
        if pixels is not None:
            self._frames.append(pixels)
        self._traj_ids[traj_id] = idx
        raw = traj_id.encode("utf-8")
        self._traj_id_bytes.append(np.frombuffer(raw, dtype=np.uint8))
        self._traj_id_offsets.append(self._traj_id_offsets[-1] + len(raw))
        self._targets["target_traj"].append(np.full(len(tg), idx, dtype=np.int32))
        self._targets["target_goal"].append(tg)
        self._targets["target_instr"].append(ti)
        self._targets["target_distance"].append(td)
        self._targets["target_bbox"].append(tb)
        return idx

    def _check_poses(self, poses, where: str) -> tuple[np.ndarray, np.ndarray, int]:
        """(the float32 5 Hz poses, their 1 Hz rows, the usable 1 Hz length before the first NaN)."""
        poses = _as_float_array(poses, 2, where, "poses")
        if poses.shape[1] != 7:
            raise StoreError(f"{where}: poses must have shape (P, 7) [x y z qx qy qz qw], got {poses.shape}")
        poses = poses.astype(np.float32)
        if np.isinf(poses).any():  # as the official layout's check: NaN = a lost pose, inf = a fault
            r, c = (int(v[0]) for v in np.nonzero(np.isinf(poses)))
            raise StoreError(f"{where}: poses row {r} column {c} is infinite (NaN marks a lost pose; "
                             "inf is not allowed)")
        sub = poses[:: self.pose_stride]
        n1 = valid_prefix_len(sub)
        qnorm = np.linalg.norm(sub[:n1, 3:], axis=1)
        if n1 and qnorm.min() < 1e-6:
            r = int(np.argmin(qnorm)) * self.pose_stride
            raise StoreError(f"{where}: poses row {r} has a zero quaternion (columns qx qy qz qw)")
        return poses, sub, n1

    def _check_visual(self, visual, frame_valid, where: str) -> tuple[np.ndarray, np.ndarray]:
        """(the float16 features, missing frames zeroed; the (F,) bool valid mask)."""
        visual = _as_float_array(visual, 2, where, "visual")
        n_frames = visual.shape[0]
        if visual.shape[1] != self.d_v or n_frames == 0:
            raise StoreError(f"{where}: visual must have shape (F >= 1, d_v={self.d_v}), got {visual.shape}")
        if frame_valid is None:
            valid = np.ones(n_frames, dtype=bool)
        else:
            fv = np.asarray(frame_valid)
            if fv.shape != (n_frames,) or not np.isin(fv, (0, 1)).all():
                raise StoreError(f"{where}: frame_valid must be (F={n_frames},) of 0/1, got shape "
                                 f"{fv.shape} values {np.unique(fv)[:5]}")
            valid = fv.astype(bool)
        if not valid.any():
            raise StoreError(f"{where}: frame_valid marks every frame missing (skip this trajectory)")
        with np.errstate(over="ignore", invalid="ignore"):  # checked right below
            visual16 = np.where(valid[:, None], visual, 0).astype(np.float16)
        if not np.isfinite(visual16).all():
            r = int(np.argmax(~np.isfinite(visual16).all(axis=1)))
            raise StoreError(f"{where}: visual row {r} is not finite in float16 "
                             f"(|value| > 65504 or NaN); mark it frame_valid=0 or rescale")
        return visual16, valid

    def _check_frames(self, frames, n_frames: int, valid: np.ndarray, where: str) -> np.ndarray | None:
        """The (F, S, S, 3) uint8 pixels to append (missing frames zeroed), or None."""
        have = getattr(self, "_frames", None)
        if frames is None:
            if have is not None:
                raise StoreError(f"{where}: frames missing, but earlier trajectories of this store have "
                                 "them (give frames for every trajectory or for none)")
            return None
        if have is None and self._traj_ids:
            raise StoreError(f"{where}: frames given, but earlier trajectories of this store have none "
                             "(give frames for every trajectory or for none)")
        a = np.asarray(frames)
        size = have.row_shape[0] if have is not None else (a.shape[1] if a.ndim == 4 else 0)
        if a.dtype != np.uint8 or a.ndim != 4 or a.shape[0] != n_frames or a.shape[3] != 3 or \
                a.shape[1] != a.shape[2] or a.shape[1] != size or size < 1:
            want = f"S={size}" if have is not None else "S"
            raise StoreError(f"{where}: frames must be (F={n_frames}, {want}, {want}, 3) uint8 RGB, got "
                             f"shape {a.shape} dtype {a.dtype}")
        if have is None:
            self._frames = _ArrayStream(self.tmp, "frames", "uint8", (size, size, 3))
            self._streams.append(self._frames)
        return np.where(valid[:, None, None, None], a, np.uint8(0))

    def _parse_targets(self, targets, n_frames: int, where: str):
        tg, ti, td, tb = [], [], [], []
        for k, t in enumerate(targets):
            try:
                t_g, text, dist, bbox = t
            except (TypeError, ValueError):
                raise StoreError(f"{where}: targets[{k}] must be Target(t_g, instruction, distance, bbox), "
                                 f"got {t!r}") from None
            if isinstance(t_g, (bool, np.bool_)) or not isinstance(t_g, numbers.Integral) or not 0 <= t_g < n_frames:
                raise StoreError(f"{where}: targets[{k}].t_g must be an int in [0, {n_frames}), got {t_g!r}")
            if not isinstance(text, str) or not text:
                raise StoreError(f"{where}: targets[{k}].instruction must be a non-empty str, got {text!r}")
            if not isinstance(dist, numbers.Real) or not math.isfinite(dist) or dist < 0:
                raise StoreError(f"{where}: targets[{k}].distance must be a finite number >= 0, got {dist!r}")
            box = np.asarray(bbox, dtype=np.float64) if not isinstance(bbox, str) else np.empty(0)
            if box.shape != (4,) or not np.isfinite(box).all():
                raise StoreError(f"{where}: targets[{k}].bbox must be 4 finite numbers x1 y1 x2 y2, got {bbox!r}")
            tg.append(int(t_g))
            ti.append(self._intern(text))
            td.append(float(dist))
            tb.append(box)
        return (np.asarray(tg, dtype=np.int32), np.asarray(ti, dtype=np.int64),
                np.asarray(td, dtype=np.float32), np.asarray(tb, dtype=np.float32).reshape(-1, 4))

    def _intern(self, text: str) -> int:
        """Instruction id; an identical string is stored (and encoded) once."""
        i = self._instr_ids.get(text)
        if i is None:
            i = self._instr_ids[text] = len(self._instr_ids)
            raw = text.encode("utf-8")
            self._instr_bytes.append(np.frombuffer(raw, dtype=np.uint8))
            self._instr_offsets.append(self._instr_offsets[-1] + len(raw))
        return i

    # -- output

    def finish(self, text_features: Callable[[list[str]], np.ndarray] | np.ndarray) -> FeatureStore:
        """Encode the unique instructions, write the tables and manifest, rename into place.

        ``text_features``: a callable ``f(list[str]) -> (n, d_t)`` called on chunks of
        ``TEXT_CHUNK`` unique strings in id order, or an ``(N_instr, d_t)`` array in id order.
        """
        if self._done:
            raise StoreError(f"StoreWriter({self.path}): finish() called twice or after abort()")
        try:
            store = self._finish(text_features)
        except BaseException:
            self.abort()
            raise
        self._done = True
        return store

    def _finish(self, text_features) -> FeatureStore:
        arrays: dict[str, dict[str, Any]] = {}
        for st in self._streams:
            arrays[st.name] = st.close()
        arrays["text"] = self._write_text(text_features)

        def small(name: str, values) -> None:
            dtype, trailing = _SCHEMA[name]
            row = tuple(int(x) for x in trailing)
            st = _ArrayStream(self.tmp, name, dtype, row)
            st.append(np.asarray(values, dtype=_le(dtype)).reshape(-1, *row))
            arrays[name] = st.close()

        small("instruction_offsets", self._instr_offsets)
        small("traj_id_offsets", self._traj_id_offsets)
        for name, values in self._traj.items():
            small(name, values)

        tgt = {k: (np.concatenate(v) if v else np.empty((0, 4) if k == "target_bbox" else 0))
               for k, v in self._targets.items()}
        order = np.lexsort((tgt["target_goal"], tgt["target_traj"]))  # stable: label order kept
        for name, values in tgt.items():
            small(name, values[order])
        traj, t_g = tgt["target_traj"][order], tgt["target_goal"][order]
        new_goal = np.ones(len(traj), dtype=bool)  # a target that starts a (trajectory, t_g) run
        new_goal[1:] = (traj[1:] != traj[:-1]) | (t_g[1:] != t_g[:-1])
        starts = np.flatnonzero(new_goal)
        small("goal_traj", traj[starts])
        small("goal_t", t_g[starts])
        small("goal_target_offset", starts)
        small("goal_target_count", np.diff(np.r_[starts, len(traj)]))

        counts = {"trajectories": len(self._traj_ids), "frames": self._visual.rows,
                  "pose_rows": self._poses.rows, "instructions": len(self._instr_ids),
                  "targets": len(traj), "goals": len(starts)}
        manifest = {"schema_version": SCHEMA_VERSION, "d_v": self.d_v, "d_t": self.d_t,
                    "pose_stride": self.pose_stride, "encoders": self.encoders, "counts": counts,
                    "arrays": {k: arrays[k] for k in _SCHEMA}, "source": self.source}
        frames = getattr(self, "_frames", None)
        if frames is not None:  # absent keys keep a frame-less store's manifest as it always was
            manifest["frame_size"] = frames.row_shape[0]
            manifest["arrays"]["frames"] = arrays["frames"]
        with open(self.tmp / MANIFEST, "w") as f:  # written last: its presence means complete
            json.dump(manifest, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        self._publish()
        return FeatureStore.open(self.path)

    def _write_text(self, text_features) -> dict[str, Any]:
        st = _ArrayStream(self.tmp, "text", "float16", (self.d_t,))
        self._streams.append(st)
        n = len(self._instr_ids)
        where = f"{self.path}: text_features"
        if callable(text_features):
            strings = list(self._instr_ids)  # insertion order = id order
            for lo in range(0, n, TEXT_CHUNK):
                chunk = strings[lo: lo + TEXT_CHUNK]
                st.append(self._check_text(text_features(chunk), len(chunk), f"{where}(strings {lo}..)"))
        else:
            st.append(self._check_text(text_features, n, where))
        return st.close()

    def _check_text(self, feats: Any, n: int, where: str) -> np.ndarray:
        a = np.asarray(feats)
        if a.shape != (n, self.d_t) or not np.issubdtype(a.dtype, np.number):
            raise StoreError(f"{where}: expected ({n}, d_t={self.d_t}) numbers, got shape {a.shape} dtype {a.dtype}")
        with np.errstate(over="ignore", invalid="ignore"):  # checked right below
            a16 = a.astype(np.float16)
        if not np.isfinite(a16).all():
            raise StoreError(f"{where}: non-finite values in float16")
        return a16

    def _publish(self) -> None:
        """Rename the finished temp dir into place; an existing store is swapped out, then deleted."""
        old = None
        if self.path.exists():
            if not self.overwrite:
                raise StoreError(f"{self.path} appeared while writing (pass overwrite=True to replace it)")
            old = self.path.with_name(f"{self.path.name}.old-{os.getpid()}")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(self.path, old)
        os.replace(self.tmp, self.path)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


