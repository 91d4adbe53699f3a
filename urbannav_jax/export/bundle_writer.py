"""Run directory -> policy bundle (the format is in urbannav_jax/runtime/bundle.py).

By default the params travel as arguments of the ``jax.export`` function: the serialized
function depends only on the config and shapes, so a retrained run of the same config reuses
it (swap params.safetensors), the weights stay inspectable and checksummed in one safetensors
file, and the function file stays small. ``jax_params="baked"`` makes them constants instead (a
function that takes the inputs alone, for a file that holds the weights a second time). XLA may
lay constants out for its dots: that made a bare chain of batch-1 matmuls faster here, but not
the policy (155 vs 161 ms per official-size step, benchmarks/latency.py), so it is not the
default. ONNX has no such split worth having (weights are its initialisers), so policy.onnx
bakes them in.

The bundle directory appears complete or not at all: everything is written into a hidden
sibling directory first, then renamed into place. An existing bundle is replaced; any other
non-empty directory is refused.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import save_file

import urbannav_jax
from urbannav_jax import atomic, run_files
from urbannav_jax import config as config_lib
from urbannav_jax.data.batch import Batch
from urbannav_jax.export import encoders as encoders_lib
from urbannav_jax.export import features as features_lib
from urbannav_jax.export.inference import (
    PolicyDims,
    check_params_fit,
    infer_dims,
    inference_fn,
    input_specs,
    output_specs,
)
from urbannav_jax.models import policy
from urbannav_jax.runtime import bundle
from urbannav_jax.runtime.bundle import BundleError, TensorSpec

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
PRECISIONS = ("float32", "bfloat16")
JAX_PARAMS = ("arguments", "baked")
EXAMPLE_BATCH = 3
EXAMPLE_SEED = 0
SELF_CHECK_ATOL = 1e-5  # the exported function against the training-side apply, at export time
ONNX_SELF_CHECK_ATOL = 1e-4


class ExportError(BundleError):
    """A run directory or an export option that cannot become a bundle."""


class ExportResult(NamedTuple):
    out_dir: Path
    manifest: dict[str, Any]


# ----------------------------------------------------------------------------- checks before work


def is_bundle(out_dir: Path) -> bool:
    try:
        return json.loads((out_dir / bundle.MANIFEST_FILE).read_text(encoding="utf-8")).get(
            "format") == bundle.BUNDLE_FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def check_out_dir(out_dir: Path) -> None:
    """Refuse to replace a directory that is not a bundle (an empty one is fine)."""
    atomic.check_replaceable_dir(out_dir, is_bundle, what="a policy bundle", option="OUT_DIR", error=ExportError)


def check_options(platforms: Sequence[str], precision: str) -> tuple[str, ...]:
    platforms = tuple(dict.fromkeys(platforms))
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown or not platforms:
        raise ExportError(f"--platforms: expected some of {', '.join(PLATFORMS)}, got {', '.join(platforms) or 'none'}")
    if "cpu" not in platforms:
        platforms = ("cpu", *platforms)  # the example batch is checked on this machine's CPU
    if precision not in PRECISIONS:
        raise ExportError(f"--precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    return platforms


def check_run_dir(run_dir: Path) -> None:
    if not run_dir.is_dir():
        raise ExportError(f"{run_dir}: not a directory (expected a run directory with config.yaml and "
                          f"{run_files.PARAMS_FILE})")
    for name in (run_files.CONFIG_FILE, run_files.PARAMS_FILE):
        if not (run_dir / name).is_file():
            raise ExportError(f"{run_dir / name}: missing; export needs a finished run "
                              f"({run_files.CONFIG_FILE} and {run_files.PARAMS_FILE})")


# ----------------------------------------------------------------------------- pieces


def with_precision(cfg: config_lib.Config, variables: dict, precision: str) -> tuple[config_lib.Config, dict]:
    """bfloat16: params stored and computed in bfloat16 (matmuls accumulate in float32);
    BatchNorm statistics stay float32 (they are a few hundred numbers and set the scale)."""
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, dtype=precision))
    if precision == "float32":
        return cfg, variables
    params = jax.tree.map(lambda a: np.asarray(a).astype(jnp.bfloat16), variables["params"])
    return cfg, {**variables, "params": params}


def example_inputs(specs: Sequence[TensorSpec], batch: int, typical_step_m: float | None) -> dict[str, np.ndarray]:
    """A deterministic example batch in the units the spec names (features rounded through float16,
    as stores hold them; past poses a forward walk ending at the origin)."""
    rng = np.random.default_rng(EXAMPLE_SEED)
    out = {}
    for s in specs:
        shape = tuple(batch if d == bundle.BATCH else d for d in s.shape)
        if s.name == bundle.PAST_POSES:
            c = shape[1]
            walk = np.stack([np.zeros(c), -np.arange(c - 1, -1, -1, dtype=np.float64)], axis=-1)
            out[s.name] = (walk[None] + 0.1 * rng.standard_normal(shape)).astype(np.float32)
            out[s.name][:, -1] = 0.0
        elif s.name == bundle.STEP_LENGTH_M:
            out[s.name] = np.full(shape, typical_step_m or 1.0, np.float32) * rng.uniform(0.8, 1.2, shape).astype(
                np.float32)
        elif s.dtype == "uint8":
            out[s.name] = rng.integers(0, 256, shape, dtype=np.uint8)
        else:
            out[s.name] = rng.standard_normal(shape).astype(np.float16).astype(np.float32)
    return out


def reference_outputs(variables: dict, cfg: config_lib.Config, inputs: dict[str, np.ndarray],
                      dims: PolicyDims) -> dict[str, np.ndarray]:
    """The expected outputs from the training side: ``policy.apply`` on a Batch, then the unit
    conversions in NumPy (independent of the exported function's own)."""
    b = inputs[bundle.OBS_FEATURES].shape[0]
    text = inputs[bundle.TEXT_FEATURE]
    if cfg.train.text_blind:
        text = np.zeros_like(text)
    zeros = np.zeros((b, dims.pred, 2), np.float32)
    batch = Batch(obs=inputs[bundle.OBS_FEATURES], future=None, text=text,
                  past=inputs.get(bundle.PAST_POSES, np.zeros((b, dims.context, 2), np.float32)),
                  waypoints=zeros, arrived=None, goal=None, step_scale=inputs[bundle.STEP_LENGTH_M],
                  weight=np.ones(b, np.float32), index=np.arange(b), image=inputs.get(bundle.IMAGE))
    # Jitted: compiling is a few seconds where running the Flax module op by op is many more.
    out = jax.device_get(jax.jit(lambda v, b: policy.apply(v, b, cfg.model, train=False))(variables, batch))
    waypoints = np.asarray(out.waypoints, np.float32)
    if out.orientation is not None:
        direction = np.asarray(out.orientation, np.float32)
    else:
        direction = waypoints - np.concatenate([np.zeros_like(waypoints[:, :1]), waypoints[:, :-1]], axis=1)
    logit = np.asarray(out.arrival_logit, np.float64)
    return {
        bundle.WAYPOINTS: waypoints,
        bundle.WAYPOINTS_M: waypoints * inputs[bundle.STEP_LENGTH_M][:, None, None],
        bundle.HEADINGS: np.arctan2(direction[..., 0], direction[..., 1]).astype(np.float32),
        bundle.ARRIVAL_PROB: (1.0 / (1.0 + np.exp(-logit))).astype(np.float32),
    }


def _struct(spec: TensorSpec, batch_dim: Any) -> jax.ShapeDtypeStruct:
    return jax.ShapeDtypeStruct(tuple(batch_dim if d == bundle.BATCH else d for d in spec.shape), spec.dtype)


def export_jax(fn, flat: dict[str, np.ndarray], specs: Sequence[TensorSpec], platforms: Sequence[str],
               baked: bool = False) -> bytes:
    """``fn(flat params, *inputs)`` serialized with a symbolic batch dimension "B"; ``baked``: the
    params become constants of the function, which then takes the inputs alone."""
    from jax import export

    (b,) = export.symbolic_shape(bundle.BATCH)
    inputs = [_struct(s, b) for s in specs]
    try:
        if baked:
            exported = export.export(jax.jit(lambda *x: fn(flat, *x)), platforms=list(platforms))(*inputs)
        else:
            flat_structs = {k: jax.ShapeDtypeStruct(v.shape, v.dtype) for k, v in flat.items()}
            exported = export.export(jax.jit(fn), platforms=list(platforms))(flat_structs, *inputs)
    except Exception as e:  # a lowering a platform cannot do: say which, keep the one line
        raise ExportError(f"--platforms {','.join(platforms)}: jax.export failed ({type(e).__name__}: "
                          f"{str(e).splitlines()[0] if str(e) else ''})") from e
    return bytes(exported.serialize())


def _max_diff(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> tuple[str, float]:
    diffs = {k: float(np.max(np.abs(np.asarray(got[k], np.float64) - want[k]))) for k in want}
    worst = max(diffs, key=diffs.get)
    return worst, diffs[worst]


def self_check(kind: str, got: dict[str, np.ndarray], want: dict[str, np.ndarray], atol: float) -> float:
    worst, diff = _max_diff(got, want)
    if not np.isfinite(diff) or diff > atol:
        raise ExportError(f"{kind} export: output {worst} differs from the training-side apply by {diff:.3g} "
                          f"on the example batch (tolerance {atol:g}); not writing the bundle")
    return diff


def _check_request(run_dir: Path, out_dir: Path, platforms: Sequence[str], onnx: bool, precision: str | None,
                   jax_params: str) -> tuple[run_files.RunDir, str, tuple[str, ...]]:
    """Every option and the run checked before any work: (the run, its precision, the platforms)."""
    check_run_dir(run_dir)
    run = run_files.RunDir(run_dir)
    precision = precision or run.config.model.dtype
    platforms = check_options(platforms, precision)
    if jax_params not in JAX_PARAMS:
        raise ExportError(f"--jax-params: expected one of {', '.join(JAX_PARAMS)}, got {jax_params!r}")
    check_out_dir(out_dir)
    if onnx and precision != "float32":
        raise ExportError(f"--precision {precision}: ONNX Runtime's CPU kernels take no {precision} Einsum/MatMul "
                          "(the model would not load); pass --no-onnx, or --precision float32 for the ONNX model")
    if onnx:
        features_lib.require_module("jax2onnx", "--no-onnx")
        features_lib.require_module("onnxruntime", "--no-onnx")
    return run, precision, platforms


def _manifest(run_dir: Path, precision: str, cfg, dims, ins, outs, features, encoder_entries: dict,
              entries: dict, diffs: dict) -> dict[str, Any]:
    """``manifest.json`` but its file hashes and seal: what the bundle holds and how it was made."""
    return {
        "format": bundle.BUNDLE_FORMAT,
        "schema_version": bundle.SCHEMA_VERSION,
        "project_version": urbannav_jax.__version__,
        "exported_with": {"jax": jax.__version__, "python": platform.python_version()},
        "source_run": str(run_dir.resolve()),
        "precision": precision,
        "config": config_lib.to_dict(cfg),
        "model": {"fusion": cfg.model.fusion, **dims._asdict(), "text_blind": cfg.train.text_blind},
        "inputs": [s.to_json() for s in ins],
        "outputs": [s.to_json() for s in outs],
        "step_length_m": {"input": bundle.STEP_LENGTH_M, "typical": features.typical_step_length_m,
                          "note": "per-sample input; 'typical' is the training store's median walk step"},
        "features": features.to_json(),
        "encoders": encoder_entries,
        "policy": entries,
        "example": {"file": bundle.EXAMPLE_FILE, "batch": EXAMPLE_BATCH,
                    "max_abs_diff_at_export": diffs,
                    "note": "outputs/* computed by the training-side policy.apply"},
    }


# ----------------------------------------------------------------------------- the entry point


def export_bundle(run_dir: str | os.PathLike, out_dir: str | os.PathLike, platforms: Sequence[str] = ("cpu",),
                  onnx: bool = True, precision: str | None = None, vision_encoder: str | os.PathLike | None = None,
                  text_encoder: str | os.PathLike | None = None, jax_params: str = "arguments") -> ExportResult:
    """Write the policy bundle of ``run_dir`` to ``out_dir`` (see the module docstring).

    ``precision``: "float32" or "bfloat16" params and compute; None = the run's ``model.dtype``.
    ``vision_encoder`` / ``text_encoder``: checkpoint directories to export beside the policy;
    None = those the training store's extraction recorded, where they are still on disk
    (urbannav_jax/export/encoders.py). Features from the synthetic benchmark have none.
    ``jax_params``: "arguments" (policy.jaxexport takes params.safetensors as its first argument)
    or "baked" (the weights are constants inside it and it takes the inputs alone; the file then
    holds the weights a second time).
    """
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    run, precision, platforms = _check_request(run_dir, out_dir, platforms, onnx, precision, jax_params)
    cfg_trained = run.config
    cfg, variables = with_precision(cfg_trained, run.load_variables(), precision)
    dims = infer_dims(variables["params"], cfg)
    check_params_fit(variables, cfg, dims)
    ins, outs = input_specs(cfg, dims), output_specs(dims)
    fn = inference_fn(cfg, ins)
    features = features_lib.describe_features(cfg)
    vision_dir, text_dir = encoders_lib.resolve(features, features.extraction, vision_encoder, text_encoder)
    flat = run_files.flatten_variables(variables)

    example = example_inputs(ins, EXAMPLE_BATCH, features.typical_step_length_m)
    expected = reference_outputs(variables, cfg, example, dims)
    atol = SELF_CHECK_ATOL if precision == "float32" else 1e-2

    def fn_flat(flat_params, *inputs):
        return fn(run_files.unflatten_variables(flat_params), *inputs)

    baked = jax_params == "baked"
    serialized = export_jax(fn_flat, flat, ins, platforms, baked=baked)
    got = _run_serialized(serialized, None if baked else flat, example, ins, outs)
    diffs = {"jax": self_check("jax", got, expected, atol)}

    with atomic.replacing_dir(out_dir) as tmp:
        atomic.write_bytes(tmp / bundle.JAX_FILE, serialized)
        with atomic.replacing(tmp / bundle.PARAMS_FILE) as p:
            save_file(flat, str(p), metadata={"sha256": run_files.params_digest(flat)})
        entries: dict[str, Any] = {"jax": {"file": bundle.JAX_FILE, "platforms": list(platforms),
                                           "params": jax_params, "jax_version": jax.__version__}}
        if onnx:
            from urbannav_jax.export import onnx_export

            onnx_export.write_onnx(tmp / bundle.ONNX_FILE, lambda *a: fn(variables, *a), ins, outs)
            got = onnx_export.run_onnx(tmp / bundle.ONNX_FILE, example)
            diffs["onnx"] = self_check("onnx", got, expected, ONNX_SELF_CHECK_ATOL)
            entries["onnx"] = {"file": bundle.ONNX_FILE, "params": "baked", "opset": onnx_export.OPSET}
        encoder_entries = encoders_lib.export_encoders(tmp, features, features.extraction, vision_dir, text_dir,
                                                       platforms)
        with atomic.replacing(tmp / bundle.EXAMPLE_FILE) as p:
            with open(p, "wb") as f:
                np.savez(f, **{bundle.EXAMPLE_INPUT_PREFIX + k: v for k, v in example.items()},
                         **{bundle.EXAMPLE_OUTPUT_PREFIX + k: v for k, v in expected.items()})
        manifest = _manifest(run_dir, precision, cfg, dims, ins, outs, features, encoder_entries, entries, diffs)
        manifest["files"] = {str(p.relative_to(tmp)): bundle.sha256_file(p)
                             for p in sorted(tmp.rglob("*")) if p.is_file()}
        manifest = bundle.seal_manifest(manifest)
        atomic.write_text(tmp / bundle.MANIFEST_FILE, json.dumps(manifest, indent=2, allow_nan=False) + "\n")
    return ExportResult(out_dir, manifest)


def _run_serialized(serialized: bytes, flat: dict | None, example: dict, ins, outs) -> dict[str, np.ndarray]:
    from jax import export

    exported = export.deserialize(bytearray(serialized))
    args = [example[s.name] for s in ins]
    values = exported.call(*args) if flat is None else exported.call(flat, *args)
    return {s.name: np.asarray(v) for s, v in zip(outs, values)}


