"""The pictures of a drive as one movie: MP4 (H.264 through PyAV, else mp4v: ``urbannav_jax/mp4.py``), or GIF
through Pillow if installed.

``MovieWriter`` takes pictures one at a time (an MP4 streams to disk; a GIF keeps its frames
until the end, so it suits short drives) and renames the finished file into place on ``close``;
``abort`` (or an exception inside ``with``) leaves nothing under the final name.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from urbannav_jax.errors import UserError
from urbannav_jax.mp4 import Mp4Writer

FORMATS = ("mp4", "gif", "none")


class MovieError(UserError, RuntimeError):
    """A movie that cannot be written (no encoder, or the optional GIF writer missing)."""


def check_format(fmt: str) -> None:
    if fmt not in FORMATS:
        raise MovieError(f"--video {fmt!r}: expected one of {', '.join(FORMATS)}")
    if fmt == "gif":
        try:
            import PIL  # noqa: F401
        except ImportError:
            raise MovieError("--video gif needs Pillow (pip install pillow); --video mp4 needs only OpenCV") from None


class MovieWriter:
    def __init__(self, path: Path, fps: float, fmt: str):
        check_format(fmt)
        self.path, self.fps, self.fmt = Path(path), float(fps), fmt
        # the suffix picks OpenCV's container, so the temporary name keeps it
        self._tmp = self.path.with_name(f".{self.path.stem}.tmp-{os.getpid()}{self.path.suffix}")
        self._writer = None
        self._gif: list[np.ndarray] = []
        self.count = 0

    def add(self, img_bgr: np.ndarray) -> None:
        if self.fmt == "mp4":
            if self._writer is None:
                self._writer = Mp4Writer(self._tmp, self.fps)
            self._writer.add(np.ascontiguousarray(img_bgr[..., ::-1]))
        else:
            self._gif.append(np.ascontiguousarray(img_bgr[..., ::-1]))
        self.count += 1

    def close(self) -> Path:
        if self.count == 0:
            self.abort()
            raise MovieError(f"{self.path}: no pictures to write")
        if self.fmt == "mp4":
            self._writer.close()
        else:
            from PIL import Image

            first, *rest = (Image.fromarray(a) for a in self._gif)
            first.save(self._tmp, format="GIF", save_all=True, append_images=rest,
                       duration=max(20, int(1000 / self.fps)), loop=0)
        os.replace(self._tmp, self.path)
        return self.path

    def abort(self) -> None:
        if self._writer is not None:
            self._writer.close()
        self._tmp.unlink(missing_ok=True)

    def __enter__(self) -> MovieWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.abort()
