"""The robot runtime: load an exported policy bundle and run it without the training code.

    policy = urbannav_jax.runtime.load("bundle/", backend="jax")   # or backend="onnx"
    policy.spec                       # inputs and outputs: name, shape with "B", dtype, unit
    out = policy(obs_features=..., text_feature=..., step_length_m=...)   # NumPy in, NumPy out

Import boundary: this package imports NumPy and the standard library; ``backend="jax"`` adds
jax and safetensors, ``backend="onnx"`` onnxruntime only (jax is never imported then). The
backends are imported lazily, inside ``load``, for that reason.
"""

from __future__ import annotations

from pathlib import Path

from urbannav_jax.runtime.bundle import BundleError, PolicySpec, TensorSpec
from urbannav_jax.runtime.policy import LoadedPolicy

BACKENDS = ("jax", "onnx")

__all__ = ["BACKENDS", "BundleError", "LoadedPolicy", "PolicySpec", "TensorSpec", "load"]


def load(bundle_dir: str | Path, backend: str = "jax", *, threads: int | None = None) -> LoadedPolicy:
    """The bundle's policy on ``backend``, after checking its manifest and every file's SHA-256.

    ``threads``: ONNX Runtime's intra-op threads (None: its default, one per core). On a CPU
    shared with other processes 1 is often faster at batch 1 (no spinning workers; see
    benchmarks/latency.py). JAX takes its threads from XLA_FLAGS.
    """
    if backend == "jax":
        from urbannav_jax.runtime.jax_backend import load_jax

        return load_jax(Path(bundle_dir))
    if backend == "onnx":
        from urbannav_jax.runtime.onnx_backend import load_onnx

        return load_onnx(Path(bundle_dir), threads=threads)
    raise BundleError(f"backend: expected one of {', '.join(BACKENDS)}, got {backend!r}")
