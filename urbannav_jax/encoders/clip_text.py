"""The CLIP text tower and its projection into the joint image-text space, in Flax Linen.

Matches transformers' ``CLIPTextModelWithProjection`` (and ``CLIPModel.get_text_features``):
token + absolute position embeddings, pre-norm causal Transformer, final LayerNorm, the hidden
state at the end-of-text token, a bias-free projection. Loads from a ``CLIPModel`` checkpoint
(the vision tower is never read) or a ``CLIPTextModelWithProjection`` one; the tokenizer comes
from the same directory through transformers, offline.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbannav_jax.encoders.frozen import FrozenParams, check_params, parse_dtype, run_batched
from urbannav_jax.encoders.hf_checkpoint import (
    CheckpointError,
    SafetensorsWeights,
    check_model_type,
    checkpoint_dir,
    config_error,
    read_config,
)
from urbannav_jax.encoders.layers import ACTIVATIONS, MLP, SelfAttention, dense, layer_norm, linear, norm

MODEL_TYPES = ("clip", "clip_text_model")
_TOWER = "text_model."  # CLIPModel and CLIPTextModelWithProjection both nest the tower here
# transformers' CLIPTextConfig.eos_token_id before PR #24773; such configs pool at argmax(input_ids).
_LEGACY_EOS_TOKEN_ID = 2


@dataclass(frozen=True)
class CLIPTextSpec:
    vocab_size: int
    hidden_size: int
    num_layers: int
    num_heads: int
    intermediate_size: int
    max_positions: int
    hidden_act: str
    layer_norm_eps: float
    eos_token_id: int
    projection_dim: int

    @classmethod
    def from_config(cls, config: dict[str, Any], directory: Path) -> CLIPTextSpec:
        """Read through transformers' config classes, so absent fields take their defaults."""
        from transformers import CLIPConfig, CLIPTextConfig

        model_type = check_model_type(config, MODEL_TYPES, directory)
        if model_type == "clip":
            full = CLIPConfig.from_dict(config)
            text, projection_dim = full.text_config, full.projection_dim
        else:
            text = CLIPTextConfig.from_dict(config)
            projection_dim = text.projection_dim
        if text.hidden_act not in ACTIVATIONS:
            raise config_error(directory, "hidden_act", f"one of {sorted(ACTIVATIONS)}", text.hidden_act)
        if text.hidden_size % text.num_attention_heads:
            raise config_error(directory, "num_attention_heads", f"a divisor of hidden_size {text.hidden_size}",
                               text.num_attention_heads)
        return cls(
            vocab_size=text.vocab_size,
            hidden_size=text.hidden_size,
            num_layers=text.num_hidden_layers,
            num_heads=text.num_attention_heads,
            intermediate_size=text.intermediate_size,
            max_positions=text.max_position_embeddings,
            hidden_act=text.hidden_act,
            layer_norm_eps=text.layer_norm_eps,
            eos_token_id=text.eos_token_id,
            projection_dim=projection_dim,
        )


def pooling_positions(input_ids_BxL: jax.Array, eos_token_id: int) -> jax.Array:
    """Where transformers' CLIPTextTransformer reads the pooled state, (B,) int."""
    if eos_token_id == _LEGACY_EOS_TOKEN_ID:
        # Old configs: the end-of-text token is the highest id in the vocabulary.
        return jnp.argmax(input_ids_BxL, axis=-1)
    # The first end-of-text token (padding may repeat it).
    return jnp.argmax(input_ids_BxL == eos_token_id, axis=-1)


class CLIPEncoderLayer(nn.Module):
    spec: CLIPTextSpec
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_BxLxD: jax.Array) -> jax.Array:
        s = self.spec
        h = layer_norm(s.layer_norm_eps, self.dtype, "layer_norm1")(x_BxLxD)
        attention = SelfAttention(s.num_heads, causal=True, dtype=self.dtype, out_name="out_proj", name="self_attn")
        x = x_BxLxD + attention(h)
        h = layer_norm(s.layer_norm_eps, self.dtype, "layer_norm2")(x)
        return x + MLP(s.intermediate_size, s.hidden_act, self.dtype, name="mlp")(h)


class CLIPTextTower(nn.Module):
    """Token ids (B, L), L <= max_positions -> text embeddings (B, projection_dim)."""

    spec: CLIPTextSpec
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, input_ids_BxL: jax.Array) -> jax.Array:
        s = self.spec
        b, length = input_ids_BxL.shape
        if length > s.max_positions:
            raise ValueError(f"sequence length {length} exceeds max_position_embeddings {s.max_positions}")
        x = nn.Embed(s.vocab_size, s.hidden_size, dtype=self.dtype, name="token_embedding")(input_ids_BxL)
        pos_PxD = self.param("position_embedding", nn.initializers.zeros, (s.max_positions, s.hidden_size))
        x = x + pos_PxD[None, :length].astype(x.dtype)
        for i in range(s.num_layers):
            x = CLIPEncoderLayer(s, self.dtype, name=f"layer_{i}")(x)
        x = layer_norm(s.layer_norm_eps, self.dtype, "final_layer_norm")(x)
        pooled_BxD = x[jnp.arange(b), pooling_positions(input_ids_BxL, s.eos_token_id)]
        return dense(s.projection_dim, self.dtype, "text_projection", use_bias=False)(pooled_BxD)


def load_params(weights: SafetensorsWeights, spec: CLIPTextSpec) -> dict[str, Any]:
    """Checkpoint tensors -> the CLIPTextTower parameter tree (float32 NumPy)."""
    if "text_projection.weight" not in weights:
        hint = ""
        if "final_layer_norm.weight" in weights:  # an unprefixed tower: a CLIPTextModel checkpoint
            hint = " (a CLIPTextModel checkpoint has no projection; use a CLIPModel or CLIPTextModelWithProjection one)"
        raise CheckpointError(f"{weights.directory}: weight 'text_projection.weight' not found in "
                              f"{', '.join(weights.files)}{hint}")
    extra_layer = f"{_TOWER}encoder.layers.{spec.num_layers}.layer_norm1.weight"
    if extra_layer in weights:
        raise CheckpointError(f"{weights.directory}: holds {extra_layer!r} but config.json says "
                              f"num_hidden_layers={spec.num_layers}")
    d, f = spec.hidden_size, spec.intermediate_size

    def get(name: str, *shape: int) -> np.ndarray:
        return weights.get(_TOWER + name, shape)

    def linear_layer(name: str, n_out: int, n_in: int) -> dict[str, np.ndarray]:
        return linear(get(f"{name}.weight", n_out, n_in), get(f"{name}.bias", n_out))

    def layer_norm_params(name: str) -> dict[str, np.ndarray]:
        return norm(get(f"{name}.weight", d), get(f"{name}.bias", d))

    params: dict[str, Any] = {
        "token_embedding": {"embedding": get("embeddings.token_embedding.weight", spec.vocab_size, d)},
        "position_embedding": get("embeddings.position_embedding.weight", spec.max_positions, d),
        "final_layer_norm": layer_norm_params("final_layer_norm"),
        "text_projection": linear(weights.get("text_projection.weight", (spec.projection_dim, d))),
    }
    for i in range(spec.num_layers):
        p = f"encoder.layers.{i}."
        params[f"layer_{i}"] = {
            "layer_norm1": layer_norm_params(p + "layer_norm1"),
            "self_attn": {n: linear_layer(f"{p}self_attn.{n}", d, d)
                          for n in ("q_proj", "k_proj", "v_proj", "out_proj")},
            "layer_norm2": layer_norm_params(p + "layer_norm2"),
            "mlp": {"fc1": linear_layer(p + "mlp.fc1", f, d), "fc2": linear_layer(p + "mlp.fc2", d, f)},
        }
    return params


class TextEncoder:
    """Frozen CLIP text features: a list of strings -> (N, dim) float32 in the joint space.

    Strings are tokenized with the checkpoint's own tokenizer, padded (and truncated) to
    ``max_length`` = max_position_embeddings, and run in batches of ``batch_size`` rows, so
    jit compiles once. Features are not L2-normalised (CLIP's ``text_embeds`` as returned).
    """

    def __init__(self, directory: Path, spec: CLIPTextSpec, params: dict, tokenizer: Any, dtype: str,
                 batch_size: int):
        self.spec = spec
        self.dim = spec.projection_dim
        self.max_length = spec.max_positions
        self.batch_size = batch_size
        self.tokenizer = tokenizer
        self.name = f"{directory.name}/clip-text" + ("" if dtype == "float32" else f"/{dtype}")
        module = CLIPTextTower(spec, parse_dtype(dtype))
        check_params(module, params, jax.ShapeDtypeStruct((1, self.max_length), jnp.int32))
        self._forward = FrozenParams(params, module.dtype).jit(lambda p, ids: module.apply({"params": p}, ids))

    def tokenize(self, texts: Sequence[str]) -> np.ndarray:
        """(N, max_length) int32 token ids, as transformers' tokenizer pads and truncates them."""
        if isinstance(texts, str) or not all(isinstance(t, str) for t in texts):
            raise TypeError("TextEncoder.tokenize takes a sequence of strings")
        ids = self.tokenizer(list(texts), padding="max_length", max_length=self.max_length, truncation=True,
                             return_tensors="np")["input_ids"]
        return ids.astype(np.int32)

    def encode_ids(self, input_ids_NxL: np.ndarray) -> np.ndarray:
        ids = np.asarray(input_ids_NxL, np.int32)
        if ids.ndim != 2:
            raise ValueError(f"input_ids must be (N, L), got shape {ids.shape}")
        if len(ids) == 0:
            return np.zeros((0, self.dim), np.float32)
        (out,) = run_batched(lambda x: (self._forward(x),), ids, self.batch_size)
        return out

    def encode(self, texts: Sequence[str]) -> np.ndarray:
        """(N, dim) float32 text features."""
        ids = self.tokenize(texts) if len(texts) or isinstance(texts, str) else np.zeros((0, self.max_length))
        return self.encode_ids(ids)


def load_tokenizer(directory: Path) -> Any:
    from transformers import AutoTokenizer

    try:
        tokenizer = AutoTokenizer.from_pretrained(str(directory), local_files_only=True)
    except (OSError, ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"{directory}: no loadable tokenizer (expected tokenizer.json, or vocab.json and "
                              f"merges.txt, saved with the model): {e}") from None
    if tokenizer.pad_token_id is None:
        raise CheckpointError(f"{directory}: the tokenizer defines no pad token")
    return tokenizer


def load_text_encoder(path: str | Path, dtype: str = "float32", *, batch_size: int = 256,
                      tokenizer_path: str | Path | None = None) -> TextEncoder:
    """A CLIP text encoder from a local Hugging Face checkpoint directory (no network).

    ``path`` holds config.json (model_type "clip" or "clip_text_model"), the safetensors
    weights and, unless ``tokenizer_path`` names another directory, the tokenizer files.
    """
    directory = checkpoint_dir(path)
    parse_dtype(dtype)
    spec = CLIPTextSpec.from_config(read_config(directory), directory)
    params = load_params(SafetensorsWeights(directory), spec)
    tokenizer = load_tokenizer(checkpoint_dir(tokenizer_path) if tokenizer_path is not None else directory)
    return TextEncoder(directory, spec, params, tokenizer, dtype, batch_size)
