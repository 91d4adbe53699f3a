"""Policy step time on this machine: forward (eval) and forward+backward (train loss + grads).

    python benchmarks/bench_policy.py                      # film and mlp, official and small dims
    python benchmarks/bench_policy.py --dims small --variants film --repeats 7
    python benchmarks/bench_policy.py --dtype bfloat16 --json /tmp/bench.json
    python benchmarks/bench_policy.py --dims official --variants film film_image --batch 4 16 --iters 2 --repeats 3

Dims: ``official`` = attn 1024, 4 layers, 8 heads, D_v 1024, D_t 512, B 16 (the authors' run);
``small`` = attn 256, 2 layers, 4 heads, D_v 384, D_t 512, B 64 (the CPU configuration).
``--batch`` replaces the dims' batch size by one or more sizes; every row also gives samples/s.
``film_image`` (the authors' CNN on the 224 x 224 current frame) gets uint8 pixels; the other
variants ignore them. Each timing is the best over ``--repeats`` rounds of ``--iters`` jitted steps (after a compile
and warm-up call); the median is printed beside it, since a shared CPU has slow phases.
Also prints every variant's parameter count at the official dims (no weights allocated).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from urbannav_jax.config import LossConfig, ModelConfig  # noqa: E402
from urbannav_jax.data.batch import Batch  # noqa: E402
from urbannav_jax.models import policy  # noqa: E402
from urbannav_jax.training import losses  # noqa: E402

DIMS = {
    "official": dict(model=dict(attn_dim=1024, num_layers=4, num_heads=8), d_v=1024, d_t=512, batch=16),
    "small": dict(model=dict(attn_dim=256, num_layers=2, num_heads=4), d_v=384, d_t=512, batch=64),
}
VARIANTS = {
    "film": dict(fusion="film"),
    "film_off": dict(fusion="film", film=False),
    "hallucination_off": dict(fusion="film", hallucination=False),
    "film_pose_token": dict(fusion="film", pose_token=True),
    "mlp": dict(fusion="mlp"),
    "mlp_authors (no orientation head)": dict(fusion="mlp", orientation_head=False),
    "cross_attention": dict(fusion="cross_attention"),
    "cross_attention_pose_token": dict(fusion="cross_attention", pose_token=True),
    "film_image": dict(fusion="film_image"),
    "film_image_authors (no orientation head)": dict(fusion="film_image", orientation_head=False),
}
IMAGE_SIZE = 224


def make_batch(b: int, d_v: int, d_t: int, context: int = 8, pred: int = 8, seed: int = 0) -> Batch:
    r = np.random.default_rng(seed)
    return Batch(
        obs=r.normal(size=(b, context, d_v)).astype(np.float16),
        future=r.normal(size=(b, pred, d_v)).astype(np.float16),
        text=r.normal(size=(b, d_t)).astype(np.float16),
        past=np.cumsum(r.normal(size=(b, context, 2)), axis=1).astype(np.float32),
        waypoints=np.cumsum(r.normal(size=(b, pred, 2)) + [1.0, 0.0], axis=1).astype(np.float32),
        arrived=(r.random(b) < 0.3).astype(np.float32),
        goal=np.zeros((b, 2), np.float32),
        step_scale=np.ones(b, np.float32),
        weight=np.ones(b, np.float32),
        index=np.arange(b, dtype=np.int64),
        image=r.integers(0, 256, (b, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8),
    )


def build(dims: str, variant: str, dtype: str, batch_size: int | None = None) -> dict:
    """The jitted forward and forward+backward of one configuration, compiled and warmed up."""
    d = DIMS[dims]
    cfg = ModelConfig(**d["model"], **VARIANTS[variant], dtype=dtype)
    batch_size = batch_size or d["batch"]
    batch = make_batch(batch_size, d["d_v"], d["d_t"])
    if not policy.reads_pixels(cfg):
        batch = batch._replace(image=None)
    batch = jax.device_put(batch)
    variables = policy.init(jax.random.key(0), batch, cfg)
    loss_cfg = LossConfig()

    def loss_fn(params, stats, b):
        out = policy.apply({"params": params, "batch_stats": stats}, b, cfg, train=True)
        return losses.compute_losses(out, b, loss_cfg)[0], out.batch_stats

    forward = jax.jit(lambda v, b: policy.apply(v, b, cfg, train=False).waypoints)
    grad_step = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))
    calls = {"forward": (forward, (variables, batch)),
             "fwd_bwd": (grad_step, (variables["params"], variables["batch_stats"], batch))}
    for fn, args in calls.values():
        jax.block_until_ready(fn(*args))  # compile + warm-up
    return {"dims": dims, "variant": variant, "dtype": dtype, "batch": batch_size,
            "params": policy.count_params(variables["params"]), "calls": calls}


def time_all(benches: list[dict], iters: int, repeats: int) -> list[dict]:
    """Best and median ms per call; rounds interleave the configurations, so a slow phase of a
    shared machine hits all of them rather than one."""
    runs = {(i, k): [] for i, b in enumerate(benches) for k in b["calls"]}
    for _ in range(repeats):
        for i, b in enumerate(benches):
            for k, (fn, args) in b["calls"].items():
                t0 = time.perf_counter()
                for _ in range(iters):
                    out = fn(*args)
                jax.block_until_ready(out)
                runs[i, k].append(1e3 * (time.perf_counter() - t0) / iters)
    rows = []
    for i, b in enumerate(benches):
        row = {k: v for k, v in b.items() if k != "calls"}
        for k in b["calls"]:
            row[f"{k}_ms"], row[f"{k}_median_ms"] = min(runs[i, k]), statistics.median(runs[i, k])
            row[f"{k}_samples_s"] = 1e3 * b["batch"] / row[f"{k}_ms"]
        rows.append(row)
    return rows


def official_param_counts() -> dict[str, int]:
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), make_batch(2, 1024, 512))
    counts = {}
    for name, overrides in VARIANTS.items():
        cfg = ModelConfig(**overrides)
        shapes = jax.eval_shape(lambda k, b, cfg=cfg: policy.init(k, b, cfg), jax.random.key(0), batch)
        counts[name] = policy.count_params(shapes["params"])
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dims", nargs="+", default=list(DIMS), choices=list(DIMS))
    ap.add_argument("--variants", nargs="+", default=["film", "mlp"], choices=list(VARIANTS))
    ap.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    ap.add_argument("--batch", type=int, nargs="+", default=None, help="batch sizes (default: the dims' own)")
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", type=Path, help="also write the results here (atomically)")
    args = ap.parse_args()

    print(f"jax {jax.__version__} on {jax.devices()[0].platform}, {os.cpu_count()} CPU cores")
    counts = official_param_counts()
    print("\nparameters at official dims (D_v 1024, D_t 512, C = P = 8):")
    for name, n in counts.items():
        print(f"  {name:36s} {n:>12,d}")

    benches = [build(dims, variant, args.dtype, b) for dims in args.dims for variant in args.variants
               for b in (args.batch or [None])]
    rows = time_all(benches, args.iters, args.repeats)
    print(f"\nbest of {args.repeats} x {args.iters} steps (median):")
    print("| dims | variant | dtype | B | params | forward ms | fwd+bwd ms | fwd+bwd samples/s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dims']} | {r['variant']} | {r['dtype']} | {r['batch']} | {r['params']:,} | "
              f"{r['forward_ms']:.1f} ({r['forward_median_ms']:.1f}) | "
              f"{r['fwd_bwd_ms']:.1f} ({r['fwd_bwd_median_ms']:.1f}) | {r['fwd_bwd_samples_s']:,.1f} |")
    if args.json:
        payload = {"jax": jax.__version__, "platform": jax.devices()[0].platform, "param_counts": counts,
                   "results": rows}
        fd, tmp = tempfile.mkstemp(dir=args.json.parent, prefix=args.json.name + ".")
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=2)
        os.replace(tmp, args.json)


if __name__ == "__main__":
    main()
