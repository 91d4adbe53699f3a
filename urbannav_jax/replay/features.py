"""Where a replay's features come from when the recording holds pixels and words, not features.

In order: the bundle's own encoders (``policy.encode_image`` / ``encode_text`` where it has
them), else the local Hugging Face checkpoints named on the command line (``--vision-encoder``
DINOv2, ``--text-encoder`` CLIP, as ``urbannav_jax.extract`` ran them), else, for an
instruction on the embedded benchmark, its fixed text projection. The widths must match the
policy's inputs; a mismatch is an error before the drive starts.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax.errors import UserError

ImageFeature = Callable[[np.ndarray], np.ndarray]  # (1, H, W, 3) uint8 -> (1, D_v)
TextFeature = Callable[[str], np.ndarray]  # instruction -> (D_t,)


class FeatureError(UserError, ValueError):
    """No way to turn the recording's pixels or the instruction into the policy's features."""


def bundle_encoder(policy: Any, kind: str) -> dict | None:
    """The manifest entry of the bundle's ``kind`` ("vision" / "text") encoder, or None."""
    manifest = getattr(policy, "manifest", None)
    return (manifest.get("encoders") or {}).get(kind) if isinstance(manifest, dict) else None


def image_feature(policy: Any, vision_encoder: Path | None, d_v: int) -> ImageFeature | None:
    if vision_encoder is not None:
        from urbannav_jax.encoders import load_vision_encoder

        enc = load_vision_encoder(vision_encoder, batch_size=1)  # one frame a step: no padding to 32
        if enc.dim != d_v:
            raise FeatureError(f"--vision-encoder {vision_encoder}: features are {enc.dim}-d, the policy takes "
                               f"{d_v}-d obs_features")
        return enc.encode
    entry = bundle_encoder(policy, "vision")
    if entry is not None:
        from urbannav_jax.encoders.preprocess import resize

        size = tuple(entry["resize"] or entry["crop"])  # the bundle centre-crops frames at its resize size

        def encode(frames_u8: np.ndarray) -> np.ndarray:
            frames = np.stack([f if f.shape[:2] == size else resize(f, size) for f in frames_u8])
            return policy.encode_image(frames)

        return encode
    if not hasattr(policy, "manifest") and hasattr(policy, "encode_image"):  # another object with the contract
        return policy.encode_image
    return None


def text_feature(policy: Any, text_encoder: Path | None, d_t: int, store: Any = None) -> TextFeature | None:
    if text_encoder is not None:
        from urbannav_jax.encoders import load_text_encoder

        enc = load_text_encoder(text_encoder, batch_size=1)  # one instruction a goal
        if enc.dim != d_t:
            raise FeatureError(f"--text-encoder {text_encoder}: features are {enc.dim}-d, the policy takes "
                               f"{d_t}-d text_feature")
        return lambda s: enc.encode([s])[0]
    entry = bundle_encoder(policy, "text")
    if entry is not None:
        from urbannav_jax.encoders.clip_text import load_tokenizer

        tok = entry["tokenizer"]
        tokenizer = load_tokenizer(Path(policy.bundle_dir) / tok["dir"])

        def encode(text: str) -> np.ndarray:
            ids = tokenizer([text], padding="max_length", max_length=int(tok["max_length"]), truncation=True,
                            return_tensors="np")["input_ids"]
            return np.asarray(policy.encode_text(ids.astype(np.int32))).reshape(-1)

        return encode
    if store is not None:
        return synth_text_feature(store, d_t)
    return None


def synth_text_feature(store: Any, d_t: int) -> TextFeature | None:
    """The embedded benchmark's fixed text projection, rebuilt from the store's recorded config."""
    from urbannav_jax.config import SynthConfig
    from urbannav_jax.synth import build

    source = store.manifest.get("source") or {}
    raw = source.get("synth_config")
    if source.get("generator") != build.GENERATOR or not isinstance(raw, dict):
        return None
    enc = build.Encoders.of(SynthConfig(**raw)).text
    if store.d_t != d_t:
        raise FeatureError(f"{store.path}: text features are {store.d_t}-d, the policy takes {d_t}-d")
    return lambda s: np.asarray(enc([s]), np.float32)[0]
