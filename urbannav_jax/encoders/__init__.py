"""Frozen encoders in Flax, loaded from local Hugging Face checkpoint directories.

```python
text = load_text_encoder("ckpt/clip-vit-base-patch32")          # CLIPModel or CLIPTextModelWithProjection
text.encode(["turn left at the red door"])                        # (1, 512) float32
vision = load_vision_encoder("ckpt/dinov2-large", dtype="bfloat16", pool_grid=(2, 4))
vision.encode(frames_u8)                                          # (N, 1024 * 9): CLS + 2x4 grid
vision.encode_parts(frames_u8)                                    # VisionFeatures(cls (N, 1024), grid (N, 2, 4, 1024))
```
Both objects carry ``.dim`` (the width of an ``encode`` row) and ``.name`` (for the feature-store
manifest). No network: configs, weights and tokenizer files come from the directory. torch is
never needed; the parity tests compare against transformers' PyTorch models when it is installed.

Imports are deferred so that ``import urbannav_jax.encoders`` stays cheap.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from urbannav_jax.encoders.clip_text import TextEncoder, load_text_encoder
    from urbannav_jax.encoders.dinov2 import VisionEncoder, VisionFeatures, load_vision_encoder
    from urbannav_jax.encoders.hf_checkpoint import CheckpointError
    from urbannav_jax.encoders.preprocess import ImagePreprocess

_EXPORTS = {
    "load_text_encoder": "clip_text",
    "TextEncoder": "clip_text",
    "load_vision_encoder": "dinov2",
    "VisionEncoder": "dinov2",
    "VisionFeatures": "dinov2",
    "CheckpointError": "hf_checkpoint",
    "ImagePreprocess": "preprocess",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module 'urbannav_jax.encoders' has no attribute {name!r}")
    import importlib

    return getattr(importlib.import_module(f"urbannav_jax.encoders.{_EXPORTS[name]}"), name)
