"""Where the pixels of a frame come from: ``FrameSource(traj_index, frame_index) -> (S, S, 3) uint8``.

Only the film_image policy reads pixels, and only the current frame of each sample, so the
pipeline asks a frame source for one image per sample (in the Grain worker). Three sources:

- ``StoreFrames``: the store's optional ``frames`` array (``extract --frames S`` writes it);
- ``LayoutFrames``: the official layout, ``<frames_dir>/<traj_id>/<frame:04d>.jpg``, decoded with
  OpenCV, RGB, the authors' centre crop (350x630 of a 360x640 frame), resized to S x S;
- a generated store's own drawing (``generated_frames``): the embedded benchmark registers
  ``synth.frames.SynthFrames``, drawn on demand from the scene its store was built from; 75k
  stored frames would take 11 GB, a drawing ~1 ms.

A missing frame falls back to the previous one exactly as ``FeatureStore.frame_features`` does,
so the picture and ``obs[:, -1]`` always show the same frame. Normalisation (/255, ImageNet
mean/std) happens in the model. Every source pickles without its open files or caches and
reopens them lazily, as ``FeatureStore`` does, so each Grain worker builds its own.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from urbannav_jax.data.store import FeatureStore
from urbannav_jax.errors import UserError

AUTHORS_FRAME = (360, 640)  # (height, width) of the official frames
AUTHORS_CROP = (350, 630)  # the authors' centre crop of it


class FramesError(UserError, ValueError):
    """No pixels for a frame: a source that does not fit the store, or a frame that cannot be read."""


@runtime_checkable
class FrameSource(Protocol):
    """``source(traj_index, frame_index)`` -> (S, S, 3) uint8 RGB, S = ``source.frame_size``."""

    frame_size: int

    def __call__(self, traj_index: int, frame_index: int) -> np.ndarray: ...


# ----------------------------------------------------------------------------- the store's array


class StoreFrames:
    """The ``frames`` array of a store (rows aligned with its features)."""

    def __init__(self, store: FeatureStore, frame_size: int | None = None):
        if not store.has_frames:
            raise FramesError(f"{store.path}: data.frames=store, but this store holds no frames "
                              "(write them with `extract --frames 224`, or use data.frames=layout "
                              "with data.frames_dir)")
        if frame_size is not None and frame_size != store.frame_size:
            raise FramesError(f"{store.path}: the store's frames are {store.frame_size}x{store.frame_size}, "
                              f"data.frame_size is {frame_size}")
        self.store = store
        self.frame_size = int(store.frame_size)

    def __call__(self, traj_index: int, frame_index: int) -> np.ndarray:
        return self.store.frame_pixels(traj_index, [frame_index])[0]

    def __repr__(self) -> str:
        return f"StoreFrames({str(self.store.path)!r}, size={self.frame_size})"


# ----------------------------------------------------------------------------- the official layout


def crop_and_resize(rgb_HxWx3: np.ndarray, size: int) -> np.ndarray:
    """(size, size, 3) uint8: the authors' centre crop (350x630 of 360x640, the same share of a
    frame of another size), squeezed to size x size with area averaging."""
    import cv2

    h, w = rgb_HxWx3.shape[:2]
    ch = min(h, max(1, round(h * AUTHORS_CROP[0] / AUTHORS_FRAME[0])))
    cw = min(w, max(1, round(w * AUTHORS_CROP[1] / AUTHORS_FRAME[1])))
    top, left = int(round((h - ch) / 2.0)), int(round((w - cw) / 2.0))  # torchvision's rounding
    crop = rgb_HxWx3[top: top + ch, left: left + cw]
    shrink = size <= ch and size <= cw
    return cv2.resize(crop, (size, size), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def decode_frame(path: str | Path, size: int) -> np.ndarray:
    """Read one jpg (RGB, no EXIF rotation, as PIL opens the authors' frames) and
    ``crop_and_resize`` it."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None:
        raise FramesError(f"{path}: cv2.imread could not decode the image")
    return crop_and_resize(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), size)


class LayoutFrames:
    """Frames of the official layout: ``<root>/<traj_id>/<frame:04d>.jpg`` for the store's ids.

    The frame is first resolved as the store resolves features (a frame marked missing there
    falls back); a jpg that is absent on disk falls back further to the previous one present.
    """

    def __init__(self, root: str | Path, store: FeatureStore, frame_size: int = 224):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FramesError(f"data.frames_dir: {self.root} is not a directory (expected "
                              "<frames_dir>/<traj_id>/<frame:04d>.jpg)")
        self.store, self.frame_size = store, int(frame_size)

    def path(self, traj_index: int, frame_index: int) -> Path:
        return self.root / self.store.traj_id(traj_index) / f"{frame_index:04d}.jpg"

    def __call__(self, traj_index: int, frame_index: int) -> np.ndarray:
        t = int(self.store.available_frames(traj_index, [frame_index])[0])
        for k in range(t, -1, -1):
            p = self.path(traj_index, k)
            if p.is_file():
                return decode_frame(p, self.frame_size)
        raise FramesError(f"{self.path(traj_index, t)}: missing, and so is every earlier frame of "
                          f"trajectory {self.store.traj_id(traj_index)!r}")

    def __repr__(self) -> str:
        return f"LayoutFrames({str(self.root)!r}, size={self.frame_size})"


# ----------------------------------------------------------------------------- generated stores


# A store a generator wrote (``manifest["source"]["generator"]``) can have its frames drawn by
# that generator: the embedded benchmark (``synth/frames.py``) registers here. The data layer
# names no generator; it asks the one the store names, importing it when it ships inside this
# package (importing it registers it), so a pickled pipeline works in a fresh Grain worker too.
_GENERATORS: dict[str, Callable[[FeatureStore, int], FrameSource]] = {}


def register_generator(name: str, draw: Callable[[FeatureStore, int], FrameSource]) -> None:
    """``draw(store, frame_size)`` -> the frame source of a store whose ``source.generator`` is ``name``."""
    _GENERATORS[name] = draw


def store_generator(store: FeatureStore) -> str | None:
    name = (store.manifest.get("source") or {}).get("generator")
    return name if isinstance(name, str) else None


def _drawer(name: str | None) -> Callable[[FeatureStore, int], FrameSource] | None:
    if name is not None and name not in _GENERATORS and name.split(".")[0] == __name__.split(".")[0]:
        try:
            importlib.import_module(name)
        except ImportError:
            return None
    return _GENERATORS.get(name) if name is not None else None


def generated_frames(store: FeatureStore, frame_size: int = 224) -> FrameSource:
    """The pictures the store's generator draws; a one-line error for a store no generator drew."""
    name = store_generator(store)
    draw = _drawer(name)
    if draw is None:
        raise FramesError(f"{store.path}: data.frames=synth needs a store of the embedded benchmark (whose "
                          f"generator draws its frames); this one has source.generator {name!r}; set "
                          "data.frames_dir to its frame folders")
    return draw(store, frame_size)


# ----------------------------------------------------------------------------- choosing one


def frame_source(data_cfg: Any, store: FeatureStore) -> FrameSource:
    """The frame source ``data.frames`` names for ``store`` (``data_cfg``: a DataConfig, or a
    Config whose ``.data`` is one).

    ``auto``: the store's frames if it has them, else the drawing for the embedded benchmark,
    else the layout under ``data.frames_dir``, else an error asking for it.
    """
    cfg = getattr(data_cfg, "data", data_cfg)
    kind, size, frames_dir = cfg.frames, int(cfg.frame_size), cfg.frames_dir
    if kind == "auto":
        drawn = _drawer(store_generator(store)) is not None
        kind = "store" if store.has_frames else "synth" if drawn else "layout" if frames_dir else None
        if kind is None:
            raise FramesError(f"{store.path}: the film_image policy needs pixels, but this store holds no "
                              "frames; set data.frames_dir to the folder holding <traj_id>/<frame:04d>.jpg "
                              "(or write them into the store with `extract --frames 224`)")
    if kind == "store":
        return StoreFrames(store, size)
    if kind == "synth":
        return generated_frames(store, size)
    if kind == "layout":
        if not frames_dir:
            raise FramesError("data.frames=layout needs data.frames_dir (the folder holding "
                              "<traj_id>/<frame:04d>.jpg)")
        return LayoutFrames(frames_dir, store, size)
    raise FramesError(f"data.frames: expected auto, store, layout or synth, got {kind!r}")
