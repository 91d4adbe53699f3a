"""Run a bundle's ONNX policy on ONNX Runtime: onnxruntime + NumPy, jax is never imported."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import onnxruntime as ort

from urbannav_jax.runtime.bundle import BundleError, read_manifest
from urbannav_jax.runtime.policy import LoadedPolicy


def load_onnx(bundle_dir: Path, *, threads: int | None = None) -> LoadedPolicy:
    manifest = read_manifest(bundle_dir)
    entry = manifest.get("policy", {}).get("onnx")
    if not entry:
        raise BundleError(f"{bundle_dir / 'manifest.json'}: no 'policy.onnx' entry; re-export without --no-onnx")
    options = ort.SessionOptions()
    options.log_severity_level = 3  # warnings about unused initialisers are noise on a robot's console
    if threads is not None:
        options.intra_op_num_threads = threads
    session = ort.InferenceSession(str(bundle_dir / entry["file"]), options, providers=["CPUExecutionProvider"])
    input_names = [i.name for i in session.get_inputs()]
    output_names = [o.name for o in session.get_outputs()]
    spec_in = [d["name"] for d in manifest["inputs"]]
    if input_names != spec_in:
        raise BundleError(f"{bundle_dir / entry['file']}: inputs {input_names} do not match manifest {spec_in}")

    def run(arrays: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
        values = session.run(output_names, dict(zip(input_names, arrays)))
        return dict(zip(output_names, values))

    return LoadedPolicy(bundle_dir, manifest, "onnx", run)
