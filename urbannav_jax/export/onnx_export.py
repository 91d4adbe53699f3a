"""The inference function as an ONNX model (jax2onnx), so a robot on ONNX Runtime needs no JAX."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from urbannav_jax import atomic
from urbannav_jax.runtime.bundle import BundleError, TensorSpec

OPSET = 20  # Gelu is an ONNX op from 20 on (ONNX Runtime 1.17 and later); jax2onnx 0.12 needs 18+


def write_onnx(path: Path, fn: Callable[..., tuple], ins: Sequence[TensorSpec], outs: Sequence[TensorSpec]) -> None:
    """``fn(*inputs)`` (params closed over, so they become initialisers) -> ``path``, batch dim "B"."""
    from jax2onnx import to_onnx

    _load_jax_plugins_only()

    # onnx_ir logs a warning per untyped shape constant it drops: noise, the model is complete.
    logging.getLogger("onnx_ir").setLevel(logging.ERROR)
    try:
        model = to_onnx(fn, [_input(s) for s in ins], model_name="urbannav_policy", opset=OPSET,
                        input_names=[s.name for s in ins], output_names=[s.name for s in outs])
    except Exception as e:  # an op jax2onnx cannot convert: name it, offer the way out
        first = str(e).splitlines()[0] if str(e) else ""
        raise BundleError(f"ONNX export failed ({type(e).__name__}: {first}); pass --no-onnx to export "
                          "the jax.export policy alone") from e
    with atomic.replacing(path) as tmp:
        tmp.write_bytes(model.SerializeToString())


def _load_jax_plugins_only() -> None:
    """Register jax2onnx's plugins for JAX primitives only, not its Flax/Equinox ones.

    ``to_onnx`` imports every plugin module on first use, and its example modules build and
    compile dozens of small Equinox models at import: about 40 s on a loaded 2-core machine,
    against a few seconds for the JAX-primitive plugins. The inference function is traced to
    JAX primitives (the policy's layers are its own), so those are all it needs. The hook is
    private to jax2onnx: where it has moved, the full import runs as before.
    """
    try:
        from jax2onnx.plugins import plugin_system as ps

        if ps._already_imported_plugins:
            return
        ps._import_tree(Path(ps.__file__).parent / "jax", "jax2onnx.plugins.jax")
        ps._already_imported_plugins = True
    except (ImportError, AttributeError):
        return


def _input(spec: TensorSpec):
    import jax

    # A string dim: jax2onnx makes one symbol per name, shared by every input (our own symbolic
    # dims would each be a separate "B" to it).
    return jax.ShapeDtypeStruct(tuple(spec.shape), spec.dtype)


def run_onnx(path: Path, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.log_severity_level = 3  # constant-folding notices about CastLike are noise
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    names = [o.name for o in session.get_outputs()]
    feed = {i.name: inputs[i.name] for i in session.get_inputs()}
    return dict(zip(names, session.run(names, feed)))
