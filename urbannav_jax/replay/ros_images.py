"""ROS image messages -> RGB uint8 arrays (NumPy and OpenCV; no cv_bridge, no ROS install).

Duck-typed: any object with the fields of ``sensor_msgs/Image`` (``height, width, encoding,
step, data``) or ``sensor_msgs/CompressedImage`` (``format, data``) works, so the bag reader
(``rosbags`` messages) and a live rclpy node share this code.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from urbannav_jax.errors import UserError

# encoding -> (channels, order of the channels); 16-bit and Bayer encodings are not camera RGB
ENCODINGS = {"rgb8": (3, "rgb"), "bgr8": (3, "bgr"), "rgba8": (4, "rgb"), "bgra8": (4, "bgr"),
             "mono8": (1, "mono"), "8UC3": (3, "bgr"), "8UC1": (1, "mono")}


class ImageMessageError(UserError, ValueError):
    """An image message this reader cannot turn into RGB pixels."""


def image_to_rgb(msg: Any) -> np.ndarray:
    """A ``sensor_msgs/Image`` -> (H, W, 3) uint8 RGB."""
    enc = str(msg.encoding)
    if enc not in ENCODINGS:
        raise ImageMessageError(f"sensor_msgs/Image encoding {enc!r} is not supported "
                                f"(expected one of {', '.join(ENCODINGS)})")
    channels, order = ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    data = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(),
                         np.uint8)
    if step < w * channels or data.size < h * step:
        raise ImageMessageError(f"sensor_msgs/Image {w}x{h} {enc}: step {step} and {data.size} data bytes "
                                f"do not hold {h} rows of {w * channels} bytes")
    rows = data[: h * step].reshape(h, step)[:, : w * channels].reshape(h, w, channels)
    if order == "mono":
        return np.ascontiguousarray(np.repeat(rows, 3, axis=2))
    rgb = rows[..., :3] if order == "rgb" else rows[..., 2::-1]
    return np.ascontiguousarray(rgb)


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
