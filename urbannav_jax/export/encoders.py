"""The run's image and text encoders exported beside the policy, so a robot turns camera frames and
token ids into the features the policy was trained on (docs/REFERENCE.md, "Deployment").

Only for features made by ``urbannav_jax.extract``: its store manifest records each encoder's
name, checkpoint path and content hash, and the preprocessing it ran. A checkpoint is exported
only if its name and hash are those the store records (the features would differ otherwise).

    vision_encoder.jaxexport / .safetensors   uint8 frames (B, h, w, 3) at the crop size -> (B, d_v);
                                              ImageNet normalisation inside, as in extraction
    text_encoder.jaxexport / .safetensors     token ids (B, L) int32 -> (B, d_t)
    tokenizer/                                the checkpoint's tokenizer files (ids come from them)

Resize and centre crop are host steps in extraction (cv2); the runtime does the centre crop
(slicing) and expects frames already resized to ``resize`` (cv2.INTER_AREA when shrinking).
"""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import jax
import numpy as np
from safetensors.numpy import save_file

from urbannav_jax import atomic, run_files
from urbannav_jax.export.features import FeatureSource
from urbannav_jax.runtime import bundle
from urbannav_jax.runtime.bundle import BundleError

VISION_FILE, VISION_PARAMS = "vision_encoder.jaxexport", "vision_encoder.safetensors"
TEXT_FILE, TEXT_PARAMS = "text_encoder.jaxexport", "text_encoder.safetensors"
TOKENIZER_DIR = "tokenizer"
NOT_TOKENIZER = (".safetensors", ".bin", ".msgpack", ".h5", ".pt", ".index.json")  # weights and their indexes
ATOL = 1e-4


def resolve(source: FeatureSource, extraction: dict[str, Any] | None, vision: str | Path | None,
            text: str | Path | None) -> tuple[Path | None, Path | None]:
    """The checkpoint directories to export: given ones, else those the store's extraction recorded
    (when they are still on disk); (None, None) for features that no encoder here made."""
    if source.kind != "extracted":
        if vision or text:
            raise BundleError(f"--vision-encoder/--text-encoder: the run's features are {source.kind} "
                              f"({source.store}), not made by urbannav_jax.extract; there is no encoder to export")
        return None, None
    recorded = extraction or {}

    def pick(given, key):
        if given:
            return Path(given)
        path = recorded.get(key, {}).get("path")
        return Path(path) if path and Path(path).is_dir() else None

    return pick(vision, "vision_encoder"), pick(text, "text_encoder")


def _check_identity(path: Path, name: str, recorded_name: str | None, extraction: dict, key: str) -> None:
    from urbannav_jax.extract.runner import directory_sha256

    if recorded_name is not None and name != recorded_name:
        raise BundleError(f"{path}: this encoder is {name!r}, but the run's features were made by {recorded_name!r}")
    digest = extraction.get(key, {}).get("sha256")
    if digest and directory_sha256(path) != digest:
        raise BundleError(f"{path}: its files differ from the checkpoint extraction used (SHA-256 of the "
                          f"directory does not match the store manifest's {key}.sha256)")


def _export(fn, params: dict, arg: jax.ShapeDtypeStruct, platforms) -> tuple[bytes, Any]:
    from jax import export

    flat = run_files.flatten_variables({"params": params})
    structs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in flat.items()}
    exp = export.export(jax.jit(lambda f, x: fn(run_files.unflatten_variables(f)["params"], x)),
                        platforms=list(platforms))(structs, arg)
    return bytes(exp.serialize()), flat


def _write(tmp: Path, file: str, params_file: str, serialized: bytes, flat: dict) -> None:
    atomic.write_bytes(tmp / file, serialized)
    with atomic.replacing(tmp / params_file) as p:
        save_file(flat, str(p))


def _self_check(kind: str, serialized: bytes, flat: dict, x: np.ndarray, want: np.ndarray) -> float:
    from jax import export

    got = np.asarray(export.deserialize(bytearray(serialized)).call(flat, x))
    diff = float(np.max(np.abs(got - want)))
    if not diff <= ATOL:
        raise BundleError(f"{kind} encoder export differs from the extraction encoder by {diff:.3g} (tolerance {ATOL})")
    return diff


def export_vision(tmp: Path, path: Path, source: FeatureSource, extraction: dict, platforms) -> dict[str, Any]:
    from jax import export

    from urbannav_jax.encoders.dinov2 import DinoV2, DinoV2Spec, VisionEncoder, load_params
    from urbannav_jax.encoders.frozen import parse_dtype
    from urbannav_jax.encoders.hf_checkpoint import SafetensorsWeights, checkpoint_dir, read_config
    from urbannav_jax.encoders.preprocess import ImagePreprocess

    pre_rec = extraction.get("preprocess", {})
    preprocess = ImagePreprocess(resize=tuple(pre_rec["resize"]) if pre_rec.get("resize") else None,
                                 crop=tuple(pre_rec["crop"]) if pre_rec.get("crop") else None,
                                 mean=tuple(pre_rec.get("mean", ImagePreprocess().mean)),
                                 std=tuple(pre_rec.get("std", ImagePreprocess().std)))
    dtype = extraction.get("dtype", "float32")
    pool_grid = tuple(extraction["pool_grid"]) if extraction.get("pool_grid") else None
    directory = checkpoint_dir(path)
    spec = DinoV2Spec.from_config(read_config(directory), directory)
    params = load_params(SafetensorsWeights(directory), spec)
    encoder = VisionEncoder(directory, spec, params, dtype, pool_grid, preprocess, batch_size=2)
    _check_identity(path, encoder.name, source.visual, extraction, "vision_encoder")
    if preprocess.crop is None:
        raise BundleError(f"{path}: extraction ran without a crop; export needs a fixed frame size")
    module = DinoV2(spec, parse_dtype(dtype), encoder.pool_grid)

    def fn(p, frames_u8):
        cls, grid = module.apply({"params": p}, preprocess.normalize(frames_u8))
        if grid is None:
            return cls.astype(np.float32)
        return jax.numpy.concatenate([cls, grid.reshape(grid.shape[0], -1)], axis=1).astype(np.float32)

    (b,) = export.symbolic_shape(bundle.BATCH)
    h, w = preprocess.crop
    serialized, flat = _export(fn, params, jax.ShapeDtypeStruct((b, h, w, 3), np.uint8), platforms)
    size = preprocess.resize or preprocess.crop
    frames = np.random.default_rng(0).integers(0, 256, (2, *size, 3), dtype=np.uint8)
    diff = _self_check("vision", serialized, flat, preprocess.geometry(frames), encoder.encode(frames))
    _write(tmp, VISION_FILE, VISION_PARAMS, serialized, flat)
    return {"file": VISION_FILE, "params": VISION_PARAMS, "name": encoder.name, "dim": encoder.dim,
            "input": {"name": "frames", "shape": [bundle.BATCH, h, w, 3], "dtype": "uint8", "unit": "pixel"},
            "resize": list(preprocess.resize) if preprocess.resize else None, "crop": [h, w],
            "mean": list(preprocess.mean), "std": list(preprocess.std), "dtype": dtype,
            "max_abs_diff_at_export": diff,
            "note": "frames RGB uint8; resize to 'resize' (cv2.INTER_AREA when shrinking) before encode_image, "
                    "which centre-crops to 'crop' and normalises inside"}


def export_text(tmp: Path, path: Path, source: FeatureSource, extraction: dict, platforms) -> dict[str, Any]:
    from jax import export

    from urbannav_jax.encoders.clip_text import CLIPTextSpec, CLIPTextTower, TextEncoder, load_params, load_tokenizer
    from urbannav_jax.encoders.frozen import parse_dtype
    from urbannav_jax.encoders.hf_checkpoint import SafetensorsWeights, checkpoint_dir, read_config

    dtype = extraction.get("dtype", "float32")
    directory = checkpoint_dir(path)
    spec = CLIPTextSpec.from_config(read_config(directory), directory)
    params = load_params(SafetensorsWeights(directory), spec)
    encoder = TextEncoder(directory, spec, params, load_tokenizer(directory), dtype, batch_size=2)
    _check_identity(path, encoder.name, source.text, extraction, "text_encoder")
    module = CLIPTextTower(spec, parse_dtype(dtype))
    (b,) = export.symbolic_shape(bundle.BATCH)
    serialized, flat = _export(lambda p, ids: module.apply({"params": p}, ids).astype(np.float32), params,
                               jax.ShapeDtypeStruct((b, encoder.max_length), np.int32), platforms)
    ids = encoder.tokenize(["walk to the red door", "turn left"])
    diff = _self_check("text", serialized, flat, ids, encoder.encode_ids(ids))
    _write(tmp, TEXT_FILE, TEXT_PARAMS, serialized, flat)
    (tmp / TOKENIZER_DIR).mkdir()
    copied = sorted(f.name for f in directory.iterdir() if f.is_file() and not f.name.startswith(".")
                    and f.name != "config.json" and not f.name.endswith(NOT_TOKENIZER))
    for f in copied:
        shutil.copyfile(directory / f, tmp / TOKENIZER_DIR / f)
    return {"file": TEXT_FILE, "params": TEXT_PARAMS, "name": encoder.name, "dim": encoder.dim,
            "input": {"name": "token_ids", "shape": [bundle.BATCH, encoder.max_length], "dtype": "int32",
                      "unit": "token"},
            "tokenizer": {"dir": TOKENIZER_DIR, "files": copied, "max_length": encoder.max_length,
                          "pad_token_id": int(encoder.tokenizer.pad_token_id)},
            "dtype": dtype, "max_abs_diff_at_export": diff,
            "note": "ids as the tokenizer in tokenizer/ makes them: padding='max_length', truncation=True"}


def export_encoders(tmp: Path, source: FeatureSource, extraction: dict | None, vision: Path | None,
                    text: Path | None, platforms) -> dict[str, Any]:
    entries: dict[str, Any] = {}
    if vision is not None:
        entries["vision"] = export_vision(tmp, vision, source, extraction or {}, platforms)
    if text is not None:
        entries["text"] = export_text(tmp, text, source, extraction or {}, platforms)
    return entries
