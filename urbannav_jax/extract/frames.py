"""JPEG frames -> encoder pixels (and, with ``--frames S``, stored S x S pixels), decoded through Grain.

A Grain ``MapDataset`` over the planned frames maps each path to its decoded pixels in a pool
of threads (OpenCV releases the GIL while decoding), ahead of the device and in order; the
iterator then cuts fixed-size batches, the last one zero-padded, so the encoder compiles once.

Stored pixels (``--frames S``) are the authors' current frame, cut exactly as the training
side's official-layout frame source cuts a JPEG (``data.frames.crop_and_resize``), so a model
sees the same pixels whether they come from the store or from the frame folders.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np

from urbannav_jax.extract.parallel import ordered_threaded_map
from urbannav_jax.official.layout import frame_name

if TYPE_CHECKING:
    from urbannav_jax.encoders import ImagePreprocess


def read_rgb(path: Path) -> np.ndarray | None:
    """RGB uint8 (H, W, 3), no EXIF rotation (as PIL opens the frames in the authors' code); None if undecodable."""
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def decode_frame(path: Path, preprocess: ImagePreprocess) -> tuple[np.ndarray | None, str | None]:
    """``(RGB uint8 (h, w, 3) resized and cropped, None)`` or ``(None, why it failed)``."""
    decoded = FrameDecoder(preprocess, None)((path, None))
    return decoded.pixels, decoded.reason


class DecodedFrame(NamedTuple):
    pixels: np.ndarray | None  # (h, w, 3) uint8 encoder input; None when it failed
    stored: np.ndarray | None  # (S, S, 3) uint8 pixels for the store; None when not asked for or failed
    reason: str | None  # why it failed, None when it did not


@dataclass(frozen=True)
class FrameDecoder:
    """The decode map: ``(path, known reason or None) -> DecodedFrame``; decodes each JPEG once."""

    preprocess: ImagePreprocess
    frame_size: int | None

    def __call__(self, frame: tuple[Path, str | None]) -> DecodedFrame:
        path, known_bad = frame
        if known_bad is not None:  # validation found it unreadable: a truncated JPEG would still decode
            return DecodedFrame(None, None, known_bad)
        rgb = read_rgb(path)
        if rgb is None:
            return DecodedFrame(None, None, "cv2.imread could not decode the image (found while encoding)")
        try:
            pixels = self.preprocess.geometry(rgb[None])[0]
        except ValueError as e:  # a frame smaller than the crop
            return DecodedFrame(None, None, f"{e} (found while encoding)")
        return DecodedFrame(pixels, self._stored(rgb, pixels), None)

    def _stored(self, rgb: np.ndarray, pixels: np.ndarray) -> np.ndarray | None:
        from urbannav_jax.data.frames import crop_and_resize

        return None if self.frame_size is None else crop_and_resize(rgb, self.frame_size)


class PlannedFrames(Sequence[tuple[Path, "str | None"]]):
    """The frames of some batches of a plan's frame sequence, as a random-access Grain source.

    Item j is global frame ``starts[j // batch_size] + j % batch_size``: every batch is full but
    possibly the plan's last, which sorts last.
    """

    def __init__(self, data_dir: Path, traj_ids: Sequence[str], offsets: np.ndarray,
                 missing: Mapping[str, Mapping[int, str]], starts: Sequence[int], total: int, batch_size: int):
        self.data_dir, self.traj_ids, self.offsets, self.missing = Path(data_dir), traj_ids, offsets, missing
        self.starts, self.batch_size = list(starts), batch_size
        self._len = sum(min(s + batch_size, total) - s for s in self.starts)

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, j):  # type: ignore[override]
        if not 0 <= j < self._len:
            raise IndexError(j)
        g = self.starts[j // self.batch_size] + j % self.batch_size
        k = int(np.searchsorted(self.offsets, g, side="right")) - 1
        traj_id, i = self.traj_ids[k], g - int(self.offsets[k])
        return self.data_dir / traj_id / frame_name(i), self.missing.get(traj_id, {}).get(i)


class FrameBatch(NamedTuple):
    pixels_BxHxWx3: np.ndarray  # uint8, zero rows for failed frames and the padding
    stored_NxSxSx3: np.ndarray | None  # uint8, n rows (zeros for failed frames); None without --frames
    failures: dict[int, str]  # row -> why it has no pixels
    n: int  # real rows (< B only for the plan's last batch)


def decoded_batches(frames: PlannedFrames, decoder: FrameDecoder, crop: tuple[int, int], workers: int
                    ) -> Iterator[FrameBatch]:
    """``frames`` decoded by ``workers`` threads, two batches ahead, cut into padded batches."""
    b = frames.batch_size
    h, w = crop

    def stack(decoded: Sequence[DecodedFrame]) -> FrameBatch:
        x = np.zeros((b, h, w, 3), np.uint8)
        stored = None if decoder.frame_size is None else np.zeros(
            (len(decoded), decoder.frame_size, decoder.frame_size, 3), np.uint8)
        failures: dict[int, str] = {}
        for r, d in enumerate(decoded):
            if d.pixels is None:
                failures[r] = d.reason
                continue
            x[r] = d.pixels
            if stored is not None:
                stored[r] = d.stored
        return FrameBatch(x, stored, failures, len(decoded))

    # Two batches ahead keeps the device fed without holding a split's frames in memory.
    return ordered_threaded_map(frames, decoder, workers=workers, buffer=max(2 * b, 4 * workers),
                                batch_size=b, batch_fn=stack)
