"""Batch-1 step latency of the exported policy on this CPU, beside the weight-read bound.

    python benchmarks/latency.py                                  # official + small dims, jax + onnx, f32 + bf16
    python benchmarks/latency.py --dims small --backends jax --repeats 5
    python benchmarks/latency.py --encoders s l                   # + DINOv2-S/-L frame -> feature -> policy path
    python benchmarks/latency.py --json /tmp/latency.json

For each dims x precision, a run directory with random params is exported to a bundle
(``urbannav_jax.export.export_bundle``) and loaded with ``urbannav_jax.runtime.load``; a step is
one ``policy(**inputs)`` call at batch 1, NumPy in and out (checks, transfer and all).

The bound: a batch-1 step must read every weight once, so it takes at least
params bytes / memory bandwidth. Bandwidth is measured in the same run: the best of a
multi-threaded XLA sum and a NumPy copy (read + write bytes) over a 512 MiB array.

``--encoders``: the per-frame latency of a Navigator-like path, ``encode_image`` (a 360 x 640
uint8 frame, centre crop 350 x 630, DINOv2 with random weights in Hugging Face layout at the real
S/14 or L/14 size, built in a temp dir) then the policy at D_v = the encoder's width.

Beside it, a concrete reference: a jitted chain of batch-1 matmuls over the same number of
weight bytes (what XLA streams on this machine at that moment). On a loaded shared CPU the
bandwidth measured by a copy and what matmuls reach diverge; both are printed.

The machine is shared: each number is the best of ``--repeats`` rounds of ``--iters`` calls, with
the median and the spread (max - min over rounds) beside it, and /proc/loadavg before and after.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

DIMS = {
    # the authors' model (docs/REFERENCE.md, "Architecture"): DINOv2-L features, CLIP B/32 text
    "official": dict(model=dict(attn_dim=1024, num_layers=4, num_heads=8, ff_factor=4, decoder_dims=(256, 128, 64, 32)),
                     d_v=1024, d_t=512),
    # configs/small.yaml on the embedded benchmark's features
    "small": dict(model=dict(attn_dim=128, num_layers=2, num_heads=4, ff_factor=4, pose_token=True,
                             decoder_dims=(256, 128, 64, 32)), d_v=768, d_t=512),
}
ENCODERS = {"s": dict(hidden=384, layers=12, heads=6), "l": dict(hidden=1024, layers=24, heads=16)}
FRAME, CROP = (360, 640), (350, 630)


def loadavg() -> str:
    return Path("/proc/loadavg").read_text().split(" tok")[0].strip()


def rounds(fn, iters: int, repeats: int) -> dict[str, float]:
    """Per-call seconds: best, median and spread over ``repeats`` rounds of ``iters`` calls."""
    fn()
    fn()  # compile and warm up
    per_call = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(iters):
            fn()
        per_call.append((time.perf_counter() - t) / iters)
    return {"best_ms": 1e3 * min(per_call), "median_ms": 1e3 * statistics.median(per_call),
            "spread_ms": 1e3 * (max(per_call) - min(per_call))}


def bandwidth_gbps(mib: int = 512, repeats: int = 5) -> dict[str, float]:
    import jax
    import jax.numpy as jnp

    n = mib * 2**20 // 4
    host = np.ones(n, np.float32)
    dst = np.empty_like(host)
    dev = jax.device_put(host)
    total = jax.jit(jnp.sum)
    total(dev).block_until_ready()
    t_sum, t_copy = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        total(dev).block_until_ready()
        t_sum.append(time.perf_counter() - t)
        t = time.perf_counter()
        np.copyto(dst, host)
        t_copy.append(time.perf_counter() - t)
    nbytes = host.nbytes
    return {"xla_sum_read_GBps": nbytes / min(t_sum) / 1e9, "numpy_copy_rw_GBps": 2 * nbytes / min(t_copy) / 1e9}


def matvec_reference(nbytes: int, precision: str, iters: int, repeats: int) -> dict[str, float]:
    """A jitted chain of batch-1 matmuls, (1, 1024) @ (1024, 4096), over as many weight bytes as the
    policy: what XLA achieves streaming those weights on this machine now (the bound made concrete)."""
    import jax
    import jax.numpy as jnp

    dtype = jnp.bfloat16 if precision == "bfloat16" else jnp.float32
    block = 1024 * 4096 * jnp.dtype(dtype).itemsize
    rng = np.random.default_rng(0)
    ws = [jax.device_put(rng.standard_normal((1024, 4096), np.float32).astype(dtype))
          for _ in range(max(1, round(nbytes / block)))]
    x = jnp.ones((1, 1024), dtype)

    @jax.jit
    def chain(x, ws):
        return sum(jnp.sum(jnp.dot(x, w, preferred_element_type=jnp.float32)) for w in ws)

    return rounds(lambda: chain(x, ws).block_until_ready(), iters, repeats)


def inputs_for(policy, batch: int = 1) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    out = {}
    for s in policy.spec.inputs:
        shape = tuple(batch if d == "B" else d for d in s.shape)
        out[s.name] = (rng.integers(0, 256, shape, dtype=np.uint8) if s.dtype == "uint8"
                       else rng.standard_normal(shape).astype(s.dtype))
    if "step_length_m" in out:
        out["step_length_m"] = np.ones_like(out["step_length_m"])
    return out


def time_policy(policy, iters: int, repeats: int) -> dict[str, float]:
    x = inputs_for(policy)
    return rounds(lambda: policy(**x), iters, repeats)


def time_frame_path(policy, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """(encode_image alone, encode_image + shift the feature window + policy), one call per round."""
    x = inputs_for(policy)
    frame = np.random.default_rng(1).integers(0, 256, (1, *FRAME, 3), dtype=np.uint8)

    def step():
        x["obs_features"] = np.concatenate([x["obs_features"][:, 1:], policy.encode_image(frame)[:, None]], axis=1)
        return policy(**x)

    return rounds(lambda: policy.encode_image(frame), 1, repeats), rounds(step, 1, repeats)


def params_bytes(bundle_dir: Path) -> int:
    from safetensors.numpy import load_file

    return sum(a.nbytes for a in load_file(str(bundle_dir / "params.safetensors")).values())


def export_policy(tmp: Path, name: str, dims: dict, precision: str, onnx: bool, data_root: Path | None = None,
                  dataset: str = "none", jax_params: str = "arguments") -> Path:
    from export_runs import make_run_dir

    from urbannav_jax.export import export_bundle

    run = make_run_dir(tmp / f"run_{name}_{jax_params}", fusion="film", d_v=dims["d_v"], d_t=dims["d_t"],
                       frame_size=224, data_root=data_root, dataset=dataset, **dims["model"])
    return export_bundle(run.path, tmp / f"bundle_{name}_{precision}_{jax_params}", onnx=onnx, precision=precision,
                         jax_params=jax_params).out_dir


def bench_policies(args, tmp: Path, bound_gbps: float) -> list[dict]:
    from urbannav_jax import runtime

    rows = []
    for dims_name in args.dims:
        for precision in args.precisions:
            want_onnx = "onnx" in args.backends and precision == "float32"
            bundle_dir = export_policy(tmp, dims_name, DIMS[dims_name], precision, want_onnx)
            baked_dir = (export_policy(tmp, dims_name, DIMS[dims_name], precision, False, jax_params="baked")
                         if "jax" in args.backends else None)
            nbytes = params_bytes(bundle_dir)
            bound_ms = 1e3 * nbytes / (bound_gbps * 1e9)
            ref = matvec_reference(nbytes, precision, args.iters, args.repeats)
            print(f"{dims_name:8s} {precision:8s} matvec chain over the same bytes: best {ref['best_ms']:.2f} ms "
                  f"(median {ref['median_ms']:.2f})  load {loadavg()}", flush=True)
            variants = [(b, None, bundle_dir) for b in args.backends if b == "jax" or want_onnx]
            variants += [("onnx", 1, bundle_dir)] if want_onnx else []
            variants += [("jax", "baked", baked_dir)] if baked_dir else []
            for backend, option, directory in variants:
                threads = option if isinstance(option, int) else None
                t = time_policy(runtime.load(directory, backend=backend, threads=threads), args.iters, args.repeats)
                if option:
                    backend = f"{backend}-t{option}" if threads else f"{backend}-{option}"
                row = {"dims": dims_name, "precision": precision, "backend": backend, "params_MB": nbytes / 1e6,
                       "bound_ms": bound_ms, **t, "ratio_to_bound": t["best_ms"] / bound_ms,
                       "matvec_ref_best_ms": ref["best_ms"], "loadavg": loadavg()}
                rows.append(row)
                print(f"{dims_name:8s} {precision:8s} {backend:9s} params {nbytes / 1e6:7.1f} MB  "
                      f"bound {bound_ms:7.2f} ms  best {t['best_ms']:7.2f} ms  median {t['median_ms']:7.2f}  "
                      f"spread {t['spread_ms']:6.2f}"
                      f"  x{row['ratio_to_bound']:.2f} of bound  load {row['loadavg']}", flush=True)
    return rows


def bench_encoders(args, tmp: Path) -> list[dict]:
    """Frame -> DINOv2 (exported) -> policy (exported), the per-frame work of a Navigator."""
    from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

    from urbannav_jax import runtime
    from urbannav_jax.encoders import ImagePreprocess, load_vision_encoder
    from urbannav_jax.extract.runner import directory_sha256

    rows = []
    text_dir = write_tiny_clip_text(tmp / "clip", projection=512)
    for size in args.encoders:
        enc = ENCODERS[size]
        vision_dir = write_tiny_dinov2(tmp / f"dinov2_{size}", patch=14, image_size=518, **enc)
        pre = ImagePreprocess(resize=FRAME, crop=CROP)
        vision_name = load_vision_encoder(vision_dir, preprocess=pre).name
        text_name = f"{text_dir.name}/clip-text"
        split = tmp / f"data_{size}" / "real" / "train"
        split.mkdir(parents=True)
        (split / "manifest.json").write_text(json.dumps({
            "encoders": {"visual": vision_name, "text": text_name},
            "source": {"extraction": {
                "vision_encoder": {"path": str(vision_dir), "sha256": directory_sha256(vision_dir)},
                "text_encoder": {"path": str(text_dir), "sha256": directory_sha256(text_dir)},
                "preprocess": {"resize": list(FRAME), "crop": list(CROP)}, "pool_grid": None, "dtype": "float32"}}}))
        dims = {**DIMS["official"], "d_v": enc["hidden"]}
        bundle_dir = export_policy(tmp, f"enc_{size}", dims, "float32", onnx=False, data_root=tmp / f"data_{size}",
                                   dataset="real")
        t_enc, t_all = time_frame_path(runtime.load(bundle_dir, backend="jax"), args.repeats)
        row = {"encoder": f"dinov2-{size}", "hidden": enc["hidden"], "layers": enc["layers"],
               "encoder_ms": t_enc, "frame_ms": t_all, "loadavg": loadavg()}
        rows.append(row)
        print(f"dinov2-{size} ({enc['hidden']}-d, {enc['layers']} layers) 360x640 -> crop 350x630: encode best "
              f"{t_enc['best_ms']:.1f} ms (median {t_enc['median_ms']:.1f}, spread {t_enc['spread_ms']:.1f}); "
              f"encode + policy best {t_all['best_ms']:.1f} ms (median {t_all['median_ms']:.1f}, spread "
              f"{t_all['spread_ms']:.1f})  load {row['loadavg']}", flush=True)
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dims", nargs="+", choices=sorted(DIMS), default=["official", "small"])
    p.add_argument("--backends", nargs="+", choices=["jax", "onnx"], default=["jax", "onnx"])
    p.add_argument("--precision", dest="precisions", nargs="+", choices=["float32", "bfloat16"],
                   default=["float32", "bfloat16"])
    p.add_argument("--encoders", nargs="*", choices=sorted(ENCODERS), default=[])
    p.add_argument("--iters", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT / "tests"))

    print(f"loadavg before: {loadavg()}", flush=True)
    bw = bandwidth_gbps()
    bound_gbps = max(bw["xla_sum_read_GBps"], bw["numpy_copy_rw_GBps"])
    print(f"memory bandwidth: XLA sum read {bw['xla_sum_read_GBps']:.1f} GB/s, NumPy copy read+write "
          f"{bw['numpy_copy_rw_GBps']:.1f} GB/s -> bound uses {bound_gbps:.1f} GB/s", flush=True)
    with tempfile.TemporaryDirectory(prefix="latency_") as d:
        tmp = Path(d)
        rows = bench_policies(args, tmp, bound_gbps) if args.dims else []
        enc_rows = bench_encoders(args, tmp) if args.encoders else []
    print(f"loadavg after: {loadavg()}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps({"bandwidth": bw, "policy": rows, "encoders": enc_rows}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
