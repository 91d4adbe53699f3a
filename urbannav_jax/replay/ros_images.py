"""ROS image messages -> RGB uint8 arrays (rosbags-image and OpenCV; no cv_bridge, no ROS install).

Duck-typed: any object with the fields of ``sensor_msgs/Image`` (``height, width, encoding,
step, data``, optionally ``is_bigendian``) or ``sensor_msgs/CompressedImage`` (``format, data``)
works, so the bag reader (``rosbags`` messages) and a live rclpy node share this code.

Raw images go through ``rosbags.image`` (the ``ros`` extra), which converts every encoding
cameras publish: 8- and 16-bit RGB/BGR(A) and mono, the four Bayer patterns at 8 and 16 bits,
YUV 4:2:2 (UYVY, YUYV) and NV12/NV21; 16-bit images are scaled to 8 bits. Two things are done
here first: rows padded beyond ``width`` (``step`` larger than a row's bytes) are cut to the
row, which rosbags-image does not do, and any failure is one ``ImageMessageError`` line naming
the encoding.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from urbannav_jax.errors import UserError


class ImageMessageError(UserError, ValueError):
    """An image message this reader cannot turn into RGB pixels."""


def _rosbags_image():
    try:
        from rosbags import image
    except ImportError:
        raise ImageMessageError("sensor_msgs/Image needs rosbags-image: pip install 'urbannav-jax[ros]'") from None
    return image


def image_to_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` of any encoding rosbags-image reads -> (H, W, 3) uint8 RGB."""
    ri = _rosbags_image()
    enc = str(msg.encoding)
    try:
        _, _, typestr, channels = ri.image.to_cvtype(enc)
    except ri.ImageFormatError:
        raise ImageMessageError(f"sensor_msgs/Image encoding {enc!r} is not supported (rosbags-image reads "
                                f"{', '.join(ri.image.ENCODINGMAP)} and OpenCV's 8UC3-style types)") from None
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    # NV12/NV21 are 1.5 rows of luma+chroma per image row; every other encoding is one row per row
    rows = h * 3 // 2 if enc in ("nv12", "nv21") else h
    row_bytes = w * channels * np.dtype(typestr).itemsize
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(),
                         np.uint8)
    if step < row_bytes or data.size < rows * step:
        raise ImageMessageError(f"sensor_msgs/Image {w}x{h} {enc}: step {step} and {data.size} data bytes "
                                f"do not hold {rows} rows of {row_bytes} bytes")
    packed = np.ascontiguousarray(data[: rows * step].reshape(rows, step)[:, :row_bytes]).reshape(-1)
    plain = SimpleNamespace(height=h, width=w, encoding=enc, step=row_bytes, data=packed,
                            is_bigendian=int(getattr(msg, "is_bigendian", 0)))
    try:
        rgb = ri.image_to_cvimage(plain, "rgb8")
    except (ri.ImageConversionError, ri.ImageFormatError, ValueError, TypeError) as e:
        raise ImageMessageError(f"sensor_msgs/Image {w}x{h} {enc}: cannot convert to RGB ({e})") from None
    if rgb.ndim == 2:  # a mono image converts to itself when asked for one channel
        rgb = np.repeat(rgb[..., None], 3, axis=2)
    return np.ascontiguousarray(rgb, dtype=np.uint8)


def compressed_to_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/CompressedImage`` (JPEG or PNG) -> (H, W, 3) uint8 RGB."""
    import cv2

    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(),
                         np.uint8)
    bgr = cv2.imdecode(data, cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageMessageError(f"sensor_msgs/CompressedImage format {msg.format!r}: OpenCV cannot decode "
                                f"its {data.size} bytes (expected JPEG or PNG)")
    return np.ascontiguousarray(bgr[..., ::-1])


def message_to_rgb(msg: Any) -> np.ndarray:
    """Either kind of image message -> (H, W, 3) uint8 RGB."""
    return compressed_to_rgb(msg) if hasattr(msg, "format") and not hasattr(msg, "encoding") else image_to_rgb(msg)
