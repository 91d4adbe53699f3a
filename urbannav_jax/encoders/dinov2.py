"""DINOv2 (with or without register tokens) in Flax Linen, loaded from a Hugging Face checkpoint.

Matches transformers' ``Dinov2Model`` / ``Dinov2WithRegistersModel`` at any input size: patch
embedding (the stride-p convolution as a reshape and one matmul), CLS token, position
embeddings resampled exactly as the reference resamples them, register tokens, pre-norm blocks
with layer scale, a GELU MLP or the giant model's SwiGLU, final LayerNorm. Outputs the pooler
output (the normalised CLS token) and, optionally, the normalised patch tokens average-pooled
to a small grid.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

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
from urbannav_jax.encoders.preprocess import ImagePreprocess, check_frames

MODEL_TYPES = ("dinov2", "dinov2_with_registers")
Grid = tuple[int, int]  # (rows, columns)


@dataclass(frozen=True)
class DinoV2Spec:
    model_type: str
    hidden_size: int
    num_layers: int
    num_heads: int
    patch_size: int
    num_channels: int
    trained_grid: int  # the position embeddings cover trained_grid x trained_grid patches
    mlp_hidden: int
    use_swiglu: bool
    hidden_act: str
    layer_norm_eps: float
    qkv_bias: bool
    num_register_tokens: int
    antialias: bool  # the registers model resamples its position embeddings with antialias=True

    @classmethod
    def from_config(cls, config: dict[str, Any], directory: Path) -> DinoV2Spec:
        """Read through transformers' config classes, so absent fields take their defaults."""
        from transformers import Dinov2Config, Dinov2WithRegistersConfig

        model_type = check_model_type(config, MODEL_TYPES, directory)
        hf = (Dinov2Config if model_type == "dinov2" else Dinov2WithRegistersConfig).from_dict(config)
        for field in ("image_size", "patch_size"):
            if not isinstance(getattr(hf, field), int):
                raise config_error(directory, field, "an int (square images and patches)", getattr(hf, field))
        if hf.image_size < hf.patch_size:
            raise config_error(directory, "image_size", f">= patch_size {hf.patch_size}", hf.image_size)
        if hf.hidden_size % hf.num_attention_heads:
            raise config_error(directory, "num_attention_heads", f"a divisor of hidden_size {hf.hidden_size}",
                               hf.num_attention_heads)
        if not hf.use_swiglu_ffn and hf.hidden_act not in ACTIVATIONS:
            raise config_error(directory, "hidden_act", f"one of {sorted(ACTIVATIONS)}", hf.hidden_act)
        mlp_hidden = int(hf.hidden_size * hf.mlp_ratio)
        if hf.use_swiglu_ffn:  # as transformers' Dinov2SwiGLUFFN: 2/3 of it, up to a multiple of 8
            mlp_hidden = (int(mlp_hidden * 2 / 3) + 7) // 8 * 8
        return cls(
            model_type=model_type,
            hidden_size=hf.hidden_size,
            num_layers=hf.num_hidden_layers,
            num_heads=hf.num_attention_heads,
            patch_size=hf.patch_size,
            num_channels=hf.num_channels,
            trained_grid=hf.image_size // hf.patch_size,
            mlp_hidden=mlp_hidden,
            use_swiglu=hf.use_swiglu_ffn,
            hidden_act=hf.hidden_act,
            layer_norm_eps=hf.layer_norm_eps,
            qkv_bias=hf.qkv_bias,
            num_register_tokens=hf.num_register_tokens if model_type == "dinov2_with_registers" else 0,
            antialias=model_type == "dinov2_with_registers",
        )


# ----------------------------------------------------------------------------- resampling


def bicubic_matrix(n_in: int, n_out: int, antialias: bool) -> np.ndarray:
    """(n_out, n_in) weights of torch's 1-D bicubic resampling, ``align_corners=False``.

    ``F.interpolate(mode="bicubic")`` is separable, so resampling a grid is ``M_h @ X @ M_w.T``.
    Without antialias torch uses the a=-0.75 cubic at source ``(i + 0.5) * scale - 0.5`` with
    edge indices clamped. With antialias it uses Pillow's a=-0.5 filter, widened by the scale
    when shrinking, with weights renormalised where the support leaves the grid. The weights
    are computed in float32 as torch computes them for float32 input.
    """
    f32 = np.float32
    scale = f32(n_in) / f32(n_out)  # `size=` given, no `scale_factor`: torch uses in / out
    m = np.zeros((n_out, n_in), np.float32)
    if not antialias:
        a = f32(-0.75)
        near = lambda t: ((a + 2) * t - (a + 3)) * t * t + 1  # |t| <= 1
        far = lambda t: ((a * t - 5 * a) * t + 8 * a) * t - 4 * a  # 1 < |t| < 2
        for i in range(n_out):
            src = scale * (f32(i) + f32(0.5)) - f32(0.5)
            i0 = int(np.floor(src))
            t = f32(src - f32(i0))
            for k, w in enumerate((far(t + 1), near(t), near(1 - t), far(2 - t))):
                m[i, min(max(i0 - 1 + k, 0), n_in - 1)] += w
        return m
    a = -0.5

    def pillow_cubic(x: float) -> float:
        x = abs(x)
        if x < 1.0:
            return ((a + 2.0) * x - (a + 3.0)) * x * x + 1.0
        if x < 2.0:
            return (((x - 5.0) * x + 8.0) * x - 4.0) * a
        return 0.0

    support = f32(2.0) * scale if scale >= 1.0 else f32(2.0)
    inv_scale = f32(1.0) / scale if scale >= 1.0 else f32(1.0)
    for i in range(n_out):
        center = scale * (f32(i) + f32(0.5))
        lo = max(int(center - support + f32(0.5)), 0)
        hi = min(int(center + support + f32(0.5)), n_in)
        w = np.array([pillow_cubic(float(f32((j - center + f32(0.5)) * inv_scale))) for j in range(lo, hi)], np.float32)
        total = w.sum()
        m[i, lo:hi] = w / total if total != 0 else w
    return m


def adaptive_pool_matrix(n_in: int, n_out: int) -> np.ndarray:
    """(n_out, n_in) averaging weights of torch's AdaptiveAvgPool bins: [floor(i n/k), ceil((i+1) n/k))."""
    m = np.zeros((n_out, n_in), np.float32)
    for i in range(n_out):
        lo, hi = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        m[i, lo:hi] = 1.0 / (hi - lo)
    return m


def resample_positions(pos_GxGxD: jax.Array, grid: Grid, antialias: bool) -> jax.Array:
    """Trained position embeddings resampled to ``grid`` patches, in float32 as the reference does."""
    g = pos_GxGxD.shape[0]
    if grid == (g, g):
        return pos_GxGxD
    m_h = jnp.asarray(bicubic_matrix(g, grid[0], antialias))
    m_w = jnp.asarray(bicubic_matrix(g, grid[1], antialias))
    return jnp.einsum("hi,wj,ijd->hwd", m_h, m_w, pos_GxGxD.astype(jnp.float32), precision=jax.lax.Precision.HIGHEST)


# ----------------------------------------------------------------------------- model


class SwiGLU(nn.Module):
    hidden: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        gate = dense(self.hidden, self.dtype, "gate_proj")(x)
        up = dense(self.hidden, self.dtype, "up_proj")(x)
        return dense(x.shape[-1], self.dtype, "down_proj")(jax.nn.silu(gate) * up)


class DinoV2Layer(nn.Module):
    spec: DinoV2Spec
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x_BxTxD: jax.Array) -> jax.Array:
        s, d = self.spec, self.spec.hidden_size
        h = layer_norm(s.layer_norm_eps, self.dtype, "norm1")(x_BxTxD)
        h = SelfAttention(s.num_heads, qkv_bias=s.qkv_bias, dtype=self.dtype, name="attention")(h)
        x = x_BxTxD + h * self.param("layer_scale1", nn.initializers.ones, (d,)).astype(h.dtype)[None, None, :]
        h = layer_norm(s.layer_norm_eps, self.dtype, "norm2")(x)
        mlp = SwiGLU(s.mlp_hidden, self.dtype, name="mlp") if s.use_swiglu else MLP(
            s.mlp_hidden, s.hidden_act, self.dtype, name="mlp")
        h = mlp(h)
        return x + h * self.param("layer_scale2", nn.initializers.ones, (d,)).astype(h.dtype)[None, None, :]


class DinoV2(nn.Module):
    """Normalised pixels (B, H, W, C) -> (CLS (B, D), pooled patch grid (B, h, w, D) or None).

    As the reference's stride-p convolution does, rows and columns past the last whole patch
    are ignored. Both outputs are float32.
    """

    spec: DinoV2Spec
    dtype: Any = jnp.float32
    pool_grid: Grid | None = None

    @nn.compact
    def __call__(self, pixels_BxHxWxC: jax.Array) -> tuple[jax.Array, jax.Array | None]:
        s, d, p = self.spec, self.spec.hidden_size, self.spec.patch_size
        b, height, width, c = pixels_BxHxWxC.shape
        gh, gw = height // p, width // p
        if gh == 0 or gw == 0 or c != s.num_channels:
            raise ValueError(f"DINOv2 input must be (B, H>={p}, W>={p}, {s.num_channels}), got {pixels_BxHxWxC.shape}")
        patches = pixels_BxHxWxC[:, : gh * p, : gw * p].reshape(b, gh, p, gw, p, c)
        patches = patches.transpose(0, 1, 3, 2, 4, 5).reshape(b, gh * gw, p * p * c)
        x = dense(d, self.dtype, "patch_embed")(patches.astype(self.dtype))

        g = s.trained_grid
        cls_D = self.param("cls_token", nn.initializers.zeros, (d,))
        pos_TxD = self.param("position_embeddings", nn.initializers.zeros, (g * g + 1, d))
        pos_patch = resample_positions(pos_TxD[1:].reshape(g, g, d), (gh, gw), s.antialias)
        x = x + pos_patch.reshape(1, gh * gw, d).astype(x.dtype)
        cls = jnp.broadcast_to((cls_D + pos_TxD[0]).astype(x.dtype), (b, 1, d))
        tokens = [cls]
        if s.num_register_tokens:  # registers join after the position embeddings, without one
            regs_RxD = self.param("register_tokens", nn.initializers.zeros, (s.num_register_tokens, d))
            tokens.append(jnp.broadcast_to(regs_RxD.astype(x.dtype), (b, s.num_register_tokens, d)))
        x = jnp.concatenate([*tokens, x], axis=1)

        for i in range(s.num_layers):
            x = DinoV2Layer(s, self.dtype, name=f"layer_{i}")(x)
        x = layer_norm(s.layer_norm_eps, self.dtype, "layernorm")(x).astype(jnp.float32)

        if self.pool_grid is None:
            return x[:, 0], None
        grid = x[:, 1 + s.num_register_tokens :].reshape(b, gh, gw, d)
        pool_h = jnp.asarray(adaptive_pool_matrix(gh, self.pool_grid[0]))
        pool_w = jnp.asarray(adaptive_pool_matrix(gw, self.pool_grid[1]))
        pooled = jnp.einsum("ih,jw,bhwd->bijd", pool_h, pool_w, grid, precision=jax.lax.Precision.HIGHEST)
        return x[:, 0], pooled


# ----------------------------------------------------------------------------- checkpoint


def load_params(weights: SafetensorsWeights, spec: DinoV2Spec) -> dict[str, Any]:
    """Checkpoint tensors -> the DinoV2 parameter tree (float32 NumPy).

    Reads the layout ``save_pretrained`` writes (``attention.attention.query``, SwiGLU as
    ``mlp.weights_in``), the newer in-memory names (``attention.q_proj``, ``mlp.gate_proj``) and
    an optional ``dinov2.`` prefix (checkpoints of the classification model).
    """
    d, p, c, f, g = spec.hidden_size, spec.patch_size, spec.num_channels, spec.mlp_hidden, spec.trained_grid
    prefixes = ("", f"{spec.model_type}.", "dinov2.")
    prefix = next((x for x in prefixes if f"{x}embeddings.cls_token" in weights), "")
    if f"{prefix}encoder.layer.{spec.num_layers}.norm1.weight" in weights:
        raise CheckpointError(f"{weights.directory}: holds layer {spec.num_layers} but config.json says "
                              f"num_hidden_layers={spec.num_layers}")

    def get(name: str, *shape: int) -> np.ndarray:
        return weights.get(prefix + name, shape)

    def linear_layer(names: tuple[str, ...], n_out: int, n_in: int, bias: bool = True) -> dict[str, np.ndarray]:
        """The first of ``names`` (alternative layouts of one linear layer) that the checkpoint holds."""
        base = next((n for n in names if f"{prefix}{n}.weight" in weights), None)
        if base is None:
            weights.get_any([f"{prefix}{n}.weight" for n in names])  # raises, naming every layout tried
        return linear(get(f"{base}.weight", n_out, n_in), get(f"{base}.bias", n_out) if bias else None)

    def layer_norm_params(name: str) -> dict[str, np.ndarray]:
        return norm(get(name + ".weight", d), get(name + ".bias", d))

    conv_DxCxPxP = get("embeddings.patch_embeddings.projection.weight", d, c, p, p)
    params: dict[str, Any] = {
        # (D, C, p, p) -> (p * p * C, D): rows ordered as the model flattens a patch, (row, col, channel).
        "patch_embed": {"kernel": conv_DxCxPxP.transpose(2, 3, 1, 0).reshape(p * p * c, d),
                        "bias": get("embeddings.patch_embeddings.projection.bias", d)},
        "cls_token": get("embeddings.cls_token", 1, 1, d).reshape(d),
        "position_embeddings": get("embeddings.position_embeddings", 1, g * g + 1, d).reshape(g * g + 1, d),
        "layernorm": layer_norm_params("layernorm"),
    }
    if spec.num_register_tokens:
        r = spec.num_register_tokens
        params["register_tokens"] = get("embeddings.register_tokens", 1, r, d).reshape(r, d)
    for i in range(spec.num_layers):
        q = f"encoder.layer.{i}."
        attention = {
            ours: linear_layer((f"{q}attention.attention.{saved}", f"{q}attention.{ours}"), d, d, bias=spec.qkv_bias)
            for ours, saved in (("q_proj", "query"), ("k_proj", "key"), ("v_proj", "value"))
        }
        attention["o_proj"] = linear_layer((f"{q}attention.output.dense", f"{q}attention.o_proj"), d, d)
        if not spec.use_swiglu:
            mlp = {"fc1": linear_layer((q + "mlp.fc1",), f, d), "fc2": linear_layer((q + "mlp.fc2",), d, f)}
        elif prefix + q + "mlp.weights_in.weight" in weights:  # gate and up stacked, gate first
            w_in, b_in = get(q + "mlp.weights_in.weight", 2 * f, d), get(q + "mlp.weights_in.bias", 2 * f)
            mlp = {"gate_proj": linear(w_in[:f], b_in[:f]), "up_proj": linear(w_in[f:], b_in[f:]),
                   "down_proj": linear_layer((q + "mlp.weights_out", q + "mlp.down_proj"), d, f)}
        else:
            mlp = {"gate_proj": linear_layer((q + "mlp.gate_proj",), f, d),
                   "up_proj": linear_layer((q + "mlp.up_proj",), f, d),
                   "down_proj": linear_layer((q + "mlp.down_proj",), d, f)}
        params[f"layer_{i}"] = {
            "norm1": layer_norm_params(q + "norm1"),
            "attention": attention,
            "layer_scale1": get(q + "layer_scale1.lambda1", d),
            "norm2": layer_norm_params(q + "norm2"),
            "mlp": mlp,
            "layer_scale2": get(q + "layer_scale2.lambda1", d),
        }
    return params


# ----------------------------------------------------------------------------- encoder


class VisionFeatures(NamedTuple):
    cls: np.ndarray  # (N, D) float32, the pooler output
    grid: np.ndarray | None  # (N, h, w, D) float32 pooled patch tokens, or None without pool_grid


class VisionEncoder:
    """Frozen DINOv2 features of RGB uint8 frames.

    ``encode(frames (N, H, W, 3) uint8) -> (N, dim)`` float32. Frames go through
    ``preprocess`` (by default: resize to 360x640 unless already that size, centre crop
    350x630, ImageNet normalisation), so raw frames are expected; pass
    ``ImagePreprocess(resize=None, crop=None)`` for frames already at the encoder's input size.
    Without ``pool_grid`` a row is the CLS feature, ``dim = D``; with ``pool_grid=(h, w)`` it is
    ``[CLS, grid row-major (h, w, D)]`` flattened, ``dim = D * (1 + h * w)`` (``encode_parts``
    returns the two pieces separately). Batches of ``batch_size`` frames, the last padded, so
    jit compiles once per frame size.
    """

    def __init__(self, directory: Path, spec: DinoV2Spec, params: dict, dtype: str, pool_grid: Grid | None,
                 preprocess: ImagePreprocess, batch_size: int):
        if pool_grid is not None and (len(pool_grid) != 2 or any(not isinstance(v, int) or v < 1 for v in pool_grid)):
            raise ValueError(f"pool_grid must be None or (rows, columns) positive ints, got {pool_grid!r}")
        self.spec = spec
        self.width = spec.hidden_size
        self.pool_grid = None if pool_grid is None else tuple(pool_grid)
        self.dim = self.width * (1 + (0 if pool_grid is None else pool_grid[0] * pool_grid[1]))
        self.preprocess = preprocess
        self.batch_size = batch_size
        grid_tag = "" if pool_grid is None else f"+grid{pool_grid[0]}x{pool_grid[1]}"
        self.name = (f"{directory.name}/{spec.model_type}-cls{grid_tag}@{preprocess.tag}"
                     + ("" if dtype == "float32" else f"/{dtype}"))
        module = DinoV2(spec, parse_dtype(dtype), self.pool_grid)
        side = spec.trained_grid * spec.patch_size
        check_params(module, params, jax.ShapeDtypeStruct((1, side, side, spec.num_channels), jnp.float32))
        frozen = FrozenParams(params, module.dtype)
        self._from_pixels = frozen.jit(lambda prm, x: module.apply({"params": prm}, x))
        self._from_frames = frozen.jit(lambda prm, u8: module.apply({"params": prm}, preprocess.normalize(u8)))

    def encode_parts(self, frames_NxHxWx3: np.ndarray) -> VisionFeatures:
        frames = check_frames(frames_NxHxWx3)
        if len(frames) == 0:
            return self._empty()
        return VisionFeatures(*run_batched(self._from_frames, frames, self.batch_size, self.preprocess.geometry))

    def encode_pixels(self, pixels_NxHxWxC: np.ndarray) -> VisionFeatures:
        """Features of already normalised float pixels (no resize, crop or normalisation)."""
        pixels = np.asarray(pixels_NxHxWxC, np.float32)
        if pixels.ndim != 4:
            raise ValueError(f"pixels must be (N, H, W, C), got shape {pixels.shape}")
        if len(pixels) == 0:
            return self._empty()
        return VisionFeatures(*run_batched(self._from_pixels, pixels, self.batch_size))

    def encode(self, frames_NxHxWx3: np.ndarray) -> np.ndarray:
        """(N, dim) float32: CLS, then the flattened pooled grid when ``pool_grid`` is set."""
        parts = self.encode_parts(frames_NxHxWx3)
        if parts.grid is None:
            return parts.cls
        return np.concatenate([parts.cls, parts.grid.reshape(len(parts.grid), -1)], axis=1)

    def _empty(self) -> VisionFeatures:
        grid = None if self.pool_grid is None else np.zeros((0, *self.pool_grid, self.width), np.float32)
        return VisionFeatures(np.zeros((0, self.width), np.float32), grid)


def load_vision_encoder(path: str | Path, dtype: str = "float32", pool_grid: Grid | None = None, *,
                        preprocess: ImagePreprocess | None = None, batch_size: int = 32) -> VisionEncoder:
    """A DINOv2 encoder from a local Hugging Face checkpoint directory (no network).

    ``path`` holds config.json (model_type "dinov2" or "dinov2_with_registers") and the
    safetensors weights (single file or sharded with an index).
    """
    directory = checkpoint_dir(path)
    parse_dtype(dtype)
    spec = DinoV2Spec.from_config(read_config(directory), directory)
    params = load_params(SafetensorsWeights(directory), spec)
    return VisionEncoder(directory, spec, params, dtype, pool_grid, preprocess or ImagePreprocess(), batch_size)
