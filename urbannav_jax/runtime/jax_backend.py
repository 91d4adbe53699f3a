"""Run a bundle's ``jax.export``-serialized policy: jax + safetensors, no Flax or model code."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np
from jax import export
from safetensors.numpy import load_file

from urbannav_jax.runtime.bundle import JAX_FILE, PARAMS_FILE, BundleError, read_manifest
from urbannav_jax.runtime.policy import LoadedPolicy


def load_exported(bundle_dir: Path, manifest: dict) -> tuple[export.Exported, dict[str, np.ndarray]]:
    entry = manifest.get("policy", {}).get("jax")
    if not entry:
        raise BundleError(f"{bundle_dir / 'manifest.json'}: no 'policy.jax' entry; this bundle has no JAX policy")
    platform = jax.default_backend()
    if platform == "gpu":  # jax.export names the GPU platforms by their toolkit
        platform = "rocm" if "rocm" in jax.devices()[0].client.platform_version.lower() else "cuda"
    if platform not in entry["platforms"]:
        raise BundleError(f"{bundle_dir / JAX_FILE}: exported for {', '.join(entry['platforms'])}, but this "
                          f"process runs jax on {platform}; re-export with --platforms {platform}")
    exported = _deserialize(bundle_dir / entry["file"])
    params = load_file(str(bundle_dir / PARAMS_FILE))
    return exported, params


def load_jax(bundle_dir: Path) -> LoadedPolicy:
    manifest = read_manifest(bundle_dir)
    exported, params = load_exported(bundle_dir, manifest)
    params = jax.device_put(params)  # once: every call reuses the on-device weights
    call = jax.jit(exported.call)
    names = [d["name"] for d in manifest["outputs"]]  # the function returns them in this order

    if manifest["policy"]["jax"].get("params") == "baked":  # the weights are constants of the function
        def run(arrays: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
            return dict(zip(names, jax.device_get(call(*arrays)), strict=True))
    else:
        def run(arrays: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
            return dict(zip(names, jax.device_get(call(params, *arrays)), strict=True))

    encoders = {kind: _load_encoder(bundle_dir, kind, entry) for kind, entry in manifest.get("encoders", {}).items()}
    return LoadedPolicy(bundle_dir, manifest, "jax", run, encoders)


def _deserialize(path: Path) -> export.Exported:
    try:
        return export.deserialize(bytearray(path.read_bytes()))
    except Exception as e:  # flatbuffer errors name neither the file nor the cause
        raise BundleError(f"{path}: cannot deserialize ({type(e).__name__}: {e}); "
                          "was it written by a newer jax?") from None


def _load_encoder(bundle_dir: Path, kind: str, entry: dict) -> Callable[[np.ndarray], np.ndarray]:
    """An encoder's exported function with its params; frames are centre-cropped here (slicing)."""
    call = jax.jit(_deserialize(bundle_dir / entry["file"]).call)
    params = jax.device_put(load_file(str(bundle_dir / entry["params"])))
    spec = entry["input"]
    fixed = tuple(spec["shape"][1:])

    def encode(x: np.ndarray) -> np.ndarray:
        if not isinstance(x, np.ndarray) or x.dtype != np.dtype(spec["dtype"]):
            got = x.dtype if isinstance(x, np.ndarray) else type(x).__name__
            raise BundleError(f"{kind} encoder input {spec['name']}: expected a {spec['dtype']} NumPy array, got {got}")
        if kind == "vision":
            x = center_crop(x, entry)
        if x.ndim != len(spec["shape"]) or tuple(x.shape[1:]) != fixed or len(x) == 0:
            raise BundleError(f"{kind} encoder input {spec['name']}: expected shape (B, {', '.join(map(str, fixed))}), "
                              f"got {tuple(x.shape)}")
        return np.asarray(call(params, x))

    return encode


def center_crop(frames: np.ndarray, entry: dict) -> np.ndarray:
    """Frames at the resize size -> the centre crop, offsets rounded as extraction rounds them."""
    h, w = entry["crop"]
    if frames.ndim != 4 or tuple(frames.shape[1:3]) == (h, w):
        return frames
    size = tuple(entry["resize"] or ())
    if tuple(frames.shape[1:3]) != size:
        raise BundleError(f"vision encoder input frames: expected (B, {size[0]}, {size[1]}, 3) (resize them as "
                          f"extraction did, cv2.INTER_AREA when shrinking) or (B, {h}, {w}, 3), got {frames.shape}")
    top, left = int(round((size[0] - h) / 2.0)), int(round((size[1] - w) / 2.0))
    return np.ascontiguousarray(frames[:, top:top + h, left:left + w])
