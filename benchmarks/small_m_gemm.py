"""Batch-1 policy latency's floor: how fast XLA:CPU streams 268 MB of float32 weights at M rows.

    python benchmarks/small_m_gemm.py              # M = 1 and 10 (the policy runs about ten tokens)
    python benchmarks/small_m_gemm.py --rows 1 4 10 16

A chain of (M, 1024) @ (1024, 4096) products over 16 weights (the official policy's 268 MB),
each formulation jitted alone, best of ``--iters`` calls; GB/s is weight bytes over time. At M = 1
it is a matvec, bound by memory; at M = 10 the 1.34 GFLOP of arithmetic is no longer free, and
the table shows which formulation of the same product XLA runs fastest (docs/performance.md,
"Batch-1 latency").
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

YNN = "xla_cpu_experimental_ynn_fusion_type"
EIGEN = {YNN: "LIBRARY_FUSION_TYPE_ELTWISE"}  # YNNPACK's dots off: Eigen's GEMM / GEMV


def xw(x, ws):
    return sum(jnp.sum(jnp.dot(x, w)) for w in ws)


def wt_x(x, wts):  # the weight stored transposed, (N, K) x (M, K) -> (N, M)
    return sum(jnp.sum(jax.lax.dot_general(w, x, (((1,), (1,)), ((), ())))) for w in wts)


def per_row(x, ws):  # one matvec per row; the barrier keeps XLA from merging them into a GEMM
    return sum(jnp.sum(jnp.stack([jnp.dot(jax.lax.optimization_barrier(x[i]), w) for i in range(x.shape[0])]))
               for w in ws)


def broadcast_reduce(x, wts):  # no dot at all: a loop fusion over contiguous rows of W^T
    return sum(jnp.sum(jnp.sum(w[None, :, :] * x[:, None, :], axis=-1)) for w in wts)


CASES = (("x @ W (default)", xw, False, {}), ("x @ W, Eigen", xw, False, EIGEN),
         ("W^T stored, dot_general", wt_x, True, {}), ("W^T stored, Eigen", wt_x, True, EIGEN),
         ("a matvec per row", per_row, False, {}), ("broadcast-multiply-reduce", broadcast_reduce, True, {}))


def best_ms(fn, *args, iters: int) -> float:
    for _ in range(3):
        jax.block_until_ready(fn(*args))
    times = []
    for _ in range(iters):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, nargs="+", default=[1, 10])
    ap.add_argument("--iters", type=int, default=20)
    args = ap.parse_args()
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown CPU")
    print(f"jax {jax.__version__}, {cpu}, {jax.local_device_count()} device(s); loadavg "
          f"{Path('/proc/loadavg').read_text().split()[:3]}")
    r = np.random.default_rng(0)
    ws = [jnp.asarray(r.standard_normal((1024, 4096)).astype(np.float32)) for _ in range(16)]
    wts = [jnp.asarray(np.ascontiguousarray(np.asarray(w).T)) for w in ws]
    mb = sum(w.nbytes for w in ws) / 1e6
    print(f"| formulation | {' | '.join(f'M = {m}' for m in args.rows)} |")
    print("|---|" + "---|" * len(args.rows))
    xs = {m: jnp.asarray(r.standard_normal((m, 1024)).astype(np.float32)) for m in args.rows}
    for name, fn, transposed, options in CASES:
        cells = []
        for m in args.rows:
            weights = wts if transposed else ws
            compiled = jax.jit(fn).lower(xs[m], weights).compile(compiler_options=options)
            ms = best_ms(compiled, xs[m], weights, iters=args.iters)
            cells.append(f"{ms:.2f} ms ({mb / ms:.1f} GB/s)")
        print(f"| {name} | {' | '.join(cells)} |", flush=True)
    print(f"loadavg after {Path('/proc/loadavg').read_text().split()[:3]}")


if __name__ == "__main__":
    main()
