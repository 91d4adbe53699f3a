"""Frames -> vision encoder input: resize and centre crop on the host, normalisation on the device.

The defaults reproduce the authors' feature cache (``scripts/extract_features_cache.py``):
``Resize([360, 640])``, ``ToTensor``, ImageNet ``Normalize``, ``center_crop([350, 630])`` (350 and
630 are multiples of the 14-pixel patch). Normalising is per pixel, so it commutes with the
crop; it runs inside the jitted encoder on uint8 input, a quarter of the bytes a float copy
would send to the device.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import jax
import jax.numpy as jnp
import numpy as np

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)

Size = tuple[int, int]  # (height, width) in pixels


@dataclass(frozen=True)
class ImagePreprocess:
    """How RGB uint8 frames become encoder pixels.

    ``resize``: every frame not already this size is resized to it first (None: keep the size).
    ``crop``: then the centre (H, W) window is kept, offsets rounded as torchvision's
    ``center_crop`` rounds them (None: keep the whole frame). For frames already cropped to
    the encoder's input size, use ``ImagePreprocess(resize=None, crop=None)``.
    """

    resize: Size | None = (360, 640)
    crop: Size | None = (350, 630)
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD

    def __post_init__(self) -> None:
        for field, size in (("resize", self.resize), ("crop", self.crop)):
            if size is not None and (len(size) != 2 or any(not isinstance(v, int) or v < 1 for v in size)):
                raise ValueError(f"ImagePreprocess.{field} must be None or (height, width) positive ints, got {size!r}")
        if self.resize is not None and self.crop is not None and (
            self.crop[0] > self.resize[0] or self.crop[1] > self.resize[1]
        ):
            raise ValueError(f"ImagePreprocess: crop {self.crop} is larger than resize {self.resize}")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(f"ImagePreprocess: mean and std need 3 values, std > 0 (got {self.mean}, {self.std})")

    @property
    def tag(self) -> str:
        """A short description for feature-store manifests, e.g. ``r360x640-c350x630``."""
        parts = [f"r{self.resize[0]}x{self.resize[1]}" if self.resize else "",
                 f"c{self.crop[0]}x{self.crop[1]}" if self.crop else ""]
        return "-".join(p for p in parts if p) or "native"

    def output_size(self, frame_size: Size) -> Size:
        size = self.resize or frame_size
        if self.crop is None:
            return size
        if self.crop[0] > size[0] or self.crop[1] > size[1]:
            raise ValueError(f"frames of {size[0]}x{size[1]} are smaller than the crop {self.crop[0]}x{self.crop[1]}; "
                             "set ImagePreprocess.resize")
        return self.crop

    def geometry(self, frames_NxHxWx3: np.ndarray) -> np.ndarray:
        """Resize and centre crop on the host; uint8 in, uint8 (N, h, w, 3) out."""
        frames = check_frames(frames_NxHxWx3)
        if self.resize is not None and frames.shape[1:3] != self.resize:
            frames = np.stack([resize(f, self.resize) for f in frames])
        h, w = self.output_size(frames.shape[1:3])
        top = int(round((frames.shape[1] - h) / 2.0))
        left = int(round((frames.shape[2] - w) / 2.0))
        return np.ascontiguousarray(frames[:, top : top + h, left : left + w])

    def normalize(self, frames_u8: jax.Array) -> jax.Array:
        """uint8 (..., 3) -> float32 ``(x / 255 - mean) / std`` (ToTensor then Normalize)."""
        x = frames_u8.astype(jnp.float32) / 255.0
        # Explicit broadcast over the leading axes (the suite runs with rank promotion as an error).
        shape = (1,) * (x.ndim - 1) + (3,)
        mean, std = (jnp.asarray(v, jnp.float32).reshape(shape) for v in (self.mean, self.std))
        return (x - mean) / std


def check_frames(frames: np.ndarray) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"frames must be uint8 RGB of shape (N, H, W, 3), got {frames.dtype} {frames.shape}")
    return frames


def resize(frame_HxWx3: np.ndarray, size: Size) -> np.ndarray:
    """One frame to ``size``: area averaging when shrinking (close to torchvision's antialiased
    bilinear Resize), bilinear when enlarging."""
    shrink = size[0] <= frame_HxWx3.shape[0] and size[1] <= frame_HxWx3.shape[1]
    return cv2.resize(frame_HxWx3, (size[1], size[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
