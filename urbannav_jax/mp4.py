"""MP4 files that play anywhere: H.264 in yuv420p through PyAV (the ``video`` extra), else
OpenCV's MPEG-4 Part 2 (``mp4v``), which most browsers and many players refuse, with a warning
that says so. Replay's movies and the closed loop's episode videos both write through here.
"""

from __future__ import annotations

import fractions
import importlib.util
import warnings
from pathlib import Path

import numpy as np

from urbannav_jax.errors import UserError


class Mp4Error(UserError, RuntimeError):
    """No encoder can write the file."""


def h264_available() -> bool:
    return importlib.util.find_spec("av") is not None


class Mp4Writer:
    """Frames (H, W, 3) uint8 RGB, one at a time, into ``path``; the first frame fixes the size
    (odd sides are padded by one black row or column: yuv420p needs even ones)."""

    def __init__(self, path: str | Path, fps: float):
        self.path, self.fps = Path(path), float(fps)
        self.codec = "h264" if h264_available() else "mp4v"
        self._size: tuple[int, int] | None = None
        self._container = self._stream = self._cv2 = None
        if self.codec == "mp4v":
            warnings.warn(f"{self.path}: PyAV is not installed, so this MP4 is mp4v (MPEG-4 Part 2), which "
                          "browsers do not play; pip install 'urbannav-jax[video]' for H.264", stacklevel=2)

    def add(self, rgb: np.ndarray) -> None:
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"{self.path}: expected (H, W, 3) uint8 RGB frames, got {rgb.shape} {rgb.dtype}")
        if self._size is None:
            self._open(rgb.shape[0] + rgb.shape[0] % 2, rgb.shape[1] + rgb.shape[1] % 2)
        h, w = self._size
        if rgb.shape[:2] != (h, w):
            canvas = np.zeros((h, w, 3), np.uint8)
            canvas[: min(h, rgb.shape[0]), : min(w, rgb.shape[1])] = rgb[:h, :w]
            rgb = canvas
        if self._stream is not None:
            import av

            for packet in self._stream.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(rgb), format="rgb24")):
                self._container.mux(packet)
        else:
            self._cv2.write(np.ascontiguousarray(rgb[..., ::-1]))

    def _open(self, h: int, w: int) -> None:
        self._size = (h, w)
        if self.codec == "h264":
            import av

            # faststart: the index at the front, so a browser plays the file before it has all of it
            self._container = av.open(str(self.path), mode="w", format="mp4", options={"movflags": "+faststart"})
            rate = fractions.Fraction(self.fps).limit_denominator(1000)
            self._stream = self._container.add_stream("libx264", rate=rate)
            self._stream.width, self._stream.height, self._stream.pix_fmt = w, h, "yuv420p"
        else:
            import cv2

            self._cv2 = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self._cv2.isOpened():
                raise Mp4Error(f"{self.path}: neither PyAV nor an OpenCV mp4v encoder is available")

    def close(self) -> None:
        if self._stream is not None:
            for packet in self._stream.encode():  # flush the encoder's delayed frames
                self._container.mux(packet)
            self._container.close()
        elif self._cv2 is not None:
            self._cv2.release()
        self._container = self._stream = self._cv2 = None
