"""The embedded benchmark's pictures as a frame source (``data/frames.py``): each frame drawn on
demand from the scene its store was built from, registered for stores whose
``source.generator`` is this package's."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from urbannav_jax.config import SynthConfig
from urbannav_jax.data import frames as frames_lib
from urbannav_jax.data.frames import FramesError
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.synth import build

SYNTH_DRAW_SIZE = 224  # smaller synth frames are drawn at this size and area-averaged down


class SynthFrames:
    """Pictures of the embedded benchmark, drawn from the scene recorded in the store's source.

    A frame smaller than ``SYNTH_DRAW_SIZE`` is drawn at that size and area-averaged down, as
    ``LayoutFrames`` shrinks a camera frame: thin far details blend into the pixels instead of
    vanishing between them.

    The split's cities and each trajectory's true walk are regenerated from the store's
    ``source.synth_config`` (cached per process: ~30 ms a city, ~10 ms a walk); the regenerated
    pose rows must equal the stored ones bit for bit, so a picture never shows another walk.
    """

    def __init__(self, store: FeatureStore, frame_size: int = 224):
        source = store.manifest.get("source") or {}
        if source.get("generator") != build.GENERATOR:
            raise FramesError(f"{store.path}: data.frames=synth needs a store of the embedded benchmark "
                              f"(source.generator {build.GENERATOR!r}), this one has "
                              f"{source.get('generator')!r}; set data.frames_dir to its frame folders")
        if source.get("generator_version") != build.GENERATOR_VERSION:
            raise FramesError(f"{store.path}: built by generator version {source.get('generator_version')!r}, "
                              f"this code draws version {build.GENERATOR_VERSION}; rebuild the benchmark")
        raw = source.get("synth_config")
        names = [f.name for f in dataclasses.fields(SynthConfig)]
        if not isinstance(raw, dict) or set(raw) != set(names):
            raise FramesError(f"{store.path}: source.synth_config must hold the SynthConfig fields {names}")
        self.synth_cfg = SynthConfig(**raw)
        self.split = str(source.get("split"))
        self.store, self.frame_size = store, int(frame_size)
        self._cities: dict[int, Any] = {}
        self._cameras: dict[int, tuple[np.ndarray, np.ndarray, float, Any]] = {}

    def __getstate__(self) -> dict[str, Any]:
        return {k: v for k, v in self.__dict__.items() if k not in ("_cities", "_cameras")}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state, _cities={}, _cameras={})

    def camera(self, traj_index: int) -> tuple[np.ndarray, np.ndarray, float, Any]:
        """(F, 2) map positions, (F,) yaws of the 1 Hz frames, the clock at frame 0, and the city."""
        cam = self._cameras.get(traj_index)
        if cam is None:
            traj_id = self.store.traj_id(traj_index)
            try:
                c, w = build.parse_traj_id(self.split, self.synth_cfg, traj_id)
            except ValueError as e:
                raise FramesError(f"{self.store.path}: {e}") from None
            city = self._cities.get(c)
            if city is None:
                city = self._cities[c] = build.split_city(self.split, self.synth_cfg, c)
            walk, poses = build.split_walk(self.split, self.synth_cfg, c, w, city)
            if not np.array_equal(poses, self.store.trajectory_poses(traj_index)):
                raise FramesError(f"{self.store.path}: trajectory {traj_id!r}: the stored poses differ from the "
                                  "walk regenerated from source.synth_config; its frames cannot be drawn")
            xz, yaw = walk.frames()
            cam = self._cameras[traj_index] = (xz, yaw, walk.clock, city)
        return cam

    def __call__(self, traj_index: int, frame_index: int) -> np.ndarray:
        from urbannav_jax.synth.picture import draw_frame  # OpenCV: imported where a frame is drawn

        t = int(self.store.available_frames(traj_index, [frame_index])[0])
        xz, yaw, clock, city = self.camera(traj_index)
        if self.frame_size >= SYNTH_DRAW_SIZE:
            return draw_frame(city, xz[t], yaw[t], clock + t, self.frame_size)
        import cv2

        big = draw_frame(city, xz[t], yaw[t], clock + t, SYNTH_DRAW_SIZE)
        return cv2.resize(big, (self.frame_size, self.frame_size), interpolation=cv2.INTER_AREA)

    def __repr__(self) -> str:
        return f"SynthFrames({str(self.store.path)!r}, split={self.split!r}, size={self.frame_size})"


frames_lib.register_generator(build.GENERATOR, SynthFrames)
