"""Tiny random Hugging Face checkpoints written with NumPy alone (no torch).

    vision_dir = write_tiny_dinov2(tmp_path / "dino")          # Dinov2Model layout, 32-d
    text_dir = write_tiny_clip_text(tmp_path / "clip")         # CLIPTextModelWithProjection + tokenizer

Each directory is what ``save_pretrained`` writes: ``config.json``, one ``model.safetensors``
with the tensor names and shapes transformers uses, and for the text model the tokenizer files.
``load_vision_encoder`` / ``load_text_encoder`` read them, and so does transformers'
``from_pretrained`` (pinned by ``tests/test_extract.py`` where torch is installed), so a pipeline
test that needs real encoders runs where torch is absent.

Weights are O(1) random values (not HF's small init), so a mis-mapped tensor changes the output.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from safetensors.numpy import save_file


def _random(rng: np.random.Generator, name: str, shape: tuple[int, ...]) -> np.ndarray:
    noise = rng.standard_normal(shape).astype(np.float32)
    if "norm" in name and name.endswith("weight"):
        return 1.0 + 0.2 * noise
    if "position_embedding" in name:
        return noise
    if "layer_scale" in name:
        return 1.0 + 0.1 * noise
    return 0.2 * noise


def _save(directory: Path, config: dict, shapes: dict[str, tuple[int, ...]], seed: int) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    tensors = {name: _random(rng, name, shape) for name, shape in sorted(shapes.items())}
    save_file(tensors, str(directory / "model.safetensors"), metadata={"format": "pt"})
    (directory / "config.json").write_text(json.dumps(config, indent=1))
    return directory


def write_tiny_dinov2(directory: str | Path, *, hidden: int = 32, layers: int = 1, heads: int = 2,
                      patch: int = 14, image_size: int = 56, seed: int = 0) -> Path:
    """A ``Dinov2Model`` checkpoint: ``image_size / patch`` trained grid, GELU MLP of 4x width."""
    d, f, g = hidden, 4 * hidden, image_size // patch
    config = {"model_type": "dinov2", "architectures": ["Dinov2Model"], "hidden_size": d,
              "num_hidden_layers": layers, "num_attention_heads": heads, "mlp_ratio": 4,
              "patch_size": patch, "image_size": image_size, "num_channels": 3, "hidden_act": "gelu",
              "layer_norm_eps": 1e-6, "qkv_bias": True, "layerscale_value": 1.0,
              "use_swiglu_ffn": False}
    shapes: dict[str, tuple[int, ...]] = {
        "embeddings.cls_token": (1, 1, d),
        "embeddings.mask_token": (1, d),
        "embeddings.position_embeddings": (1, g * g + 1, d),
        "embeddings.patch_embeddings.projection.weight": (d, 3, patch, patch),
        "embeddings.patch_embeddings.projection.bias": (d,),
        "layernorm.weight": (d,), "layernorm.bias": (d,),
    }
    for i in range(layers):
        p = f"encoder.layer.{i}."
        for name in ("attention.attention.query", "attention.attention.key", "attention.attention.value",
                     "attention.output.dense"):
            shapes[f"{p}{name}.weight"], shapes[f"{p}{name}.bias"] = (d, d), (d,)
        for name in ("norm1", "norm2"):
            shapes[f"{p}{name}.weight"], shapes[f"{p}{name}.bias"] = (d,), (d,)
        shapes[f"{p}layer_scale1.lambda1"] = shapes[f"{p}layer_scale2.lambda1"] = (d,)
        shapes[f"{p}mlp.fc1.weight"], shapes[f"{p}mlp.fc1.bias"] = (f, d), (f,)
        shapes[f"{p}mlp.fc2.weight"], shapes[f"{p}mlp.fc2.bias"] = (d, f), (d,)
    return _save(Path(directory), config, shapes, seed)


def tiny_clip_tokenizer():
    """A CLIP BPE tokenizer over the byte-level alphabet, its ``</w>`` forms and a few merges."""
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers import CLIPTokenizer

    base = sorted(ByteLevel.alphabet())
    merges = ["t h", "th e</w>", "a l", "w al", "wal k</w>", "t o</w>", "r e", "re d</w>", "o n</w>",
              "i n", "e r</w>", "a n", "an d</w>", "l e", "f t</w>", "le ft</w>"]
    tokens = base + [b + "</w>" for b in base] + ["".join(m.split()) for m in merges]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    return CLIPTokenizer(vocab={t: i for i, t in enumerate(tokens)}, merges=[tuple(m.split()) for m in merges])


def write_tiny_clip_text(directory: str | Path, *, hidden: int = 32, layers: int = 1, heads: int = 2,
                         projection: int = 16, max_positions: int = 77, seed: int = 1) -> Path:
    """A ``CLIPTextModelWithProjection`` checkpoint (quick_gelu) with its tokenizer beside it."""
    tokenizer = tiny_clip_tokenizer()
    d, f, v = hidden, 4 * hidden, len(tokenizer)
    config = {"model_type": "clip_text_model", "architectures": ["CLIPTextModelWithProjection"],
              "vocab_size": v, "hidden_size": d, "intermediate_size": f, "projection_dim": projection,
              "num_hidden_layers": layers, "num_attention_heads": heads,
              "max_position_embeddings": max_positions, "hidden_act": "quick_gelu",
              "layer_norm_eps": 1e-5, "bos_token_id": tokenizer.bos_token_id,
              "eos_token_id": tokenizer.eos_token_id, "pad_token_id": tokenizer.pad_token_id}
    t = "text_model."
    shapes: dict[str, tuple[int, ...]] = {
        f"{t}embeddings.token_embedding.weight": (v, d),
        f"{t}embeddings.position_embedding.weight": (max_positions, d),
        f"{t}final_layer_norm.weight": (d,), f"{t}final_layer_norm.bias": (d,),
        "text_projection.weight": (projection, d),
    }
    for i in range(layers):
        p = f"{t}encoder.layers.{i}."
        for name in ("q_proj", "k_proj", "v_proj", "out_proj"):
            shapes[f"{p}self_attn.{name}.weight"], shapes[f"{p}self_attn.{name}.bias"] = (d, d), (d,)
        for name in ("layer_norm1", "layer_norm2"):
            shapes[f"{p}{name}.weight"], shapes[f"{p}{name}.bias"] = (d,), (d,)
        shapes[f"{p}mlp.fc1.weight"], shapes[f"{p}mlp.fc1.bias"] = (f, d), (f,)
        shapes[f"{p}mlp.fc2.weight"], shapes[f"{p}mlp.fc2.bias"] = (d, f), (d,)
    path = _save(Path(directory), config, shapes, seed)
    tokenizer.save_pretrained(str(path))
    return path
