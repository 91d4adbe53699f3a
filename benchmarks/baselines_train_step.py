"""Train-step time of the paper's baselines beside UrbanNav, at the small CPU config's dims.

    python benchmarks/baselines_train_step.py                 # configs/small.yaml + baselines.SMALL_OVERRIDES
    python benchmarks/baselines_train_step.py --published     # the baselines at their published sizes

Each policy's step is the training program's own (``loop.init_train_state``,
``loop.compile_train_step``) on a random batch of ``train.batch_size`` rows with the embedded
benchmark's feature widths (``synth.d_v`` / ``synth.d_t``). Compilation is timed once; then
``--repeats`` rounds of ``--iters`` steps visit every policy in turn (a shared CPU has slow
phases) and the best round's mean step is reported with the worst, beside ``/proc/loadavg``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import numpy as np

from urbannav_jax import config as config_lib
from urbannav_jax import distributed
from urbannav_jax.data.batch import Batch
from urbannav_jax.models import baselines, policy
from urbannav_jax.training import loop, optim

SMALL = Path(__file__).resolve().parents[1] / "configs" / "small.yaml"


def random_batch(b: int, c: int, p: int, d_v: int, d_t: int) -> Batch:
    rng = np.random.default_rng(0)
    way = np.cumsum(rng.normal([0.0, 1.0], 0.2, (b, p, 2)), axis=1).astype(np.float32)
    return Batch(obs=rng.normal(size=(b, c, d_v)).astype(np.float16),
                 future=rng.normal(size=(b, p, d_v)).astype(np.float16),
                 text=rng.normal(size=(b, d_t)).astype(np.float16), past=rng.normal(size=(b, c, 2)).astype(np.float32),
                 waypoints=way, arrived=(np.arange(b) % 2).astype(np.float32), goal=np.zeros((b, 2), np.float32),
                 step_scale=np.ones(b, np.float32), weight=np.ones(b, np.float32), index=np.arange(b))


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--published", action="store_true", help="the baselines at their published sizes")
    ap.add_argument("--policies", nargs="+", default=["urbannav", *baselines.BASELINES])
    ap.add_argument("--iters", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    mesh = distributed.make_mesh(1)
    steps = {}
    print(f"loadavg before: {loadavg()}")
    for name in args.policies:
        extra = [] if args.published or name == "urbannav" else list(baselines.SMALL_OVERRIDES)
        cfg = config_lib.load_config(SMALL, [f"model.policy={name}", *extra])
        batch = random_batch(cfg.train.batch_size, cfg.sampler.context, cfg.sampler.pred, cfg.synth.d_v, cfg.synth.d_t)
        tx = optim.make_optimizer(cfg.optim, 1000)
        with loop.one_off_setup():
            state = loop.init_train_state(jax.random.key(0), batch, cfg.model, tx, mesh)
            t = time.perf_counter()
            step = loop.compile_train_step(cfg, tx, mesh, state, batch, jax.random.key(1))
            compile_s = time.perf_counter() - t
        n = policy.count_params(state.params)
        steps[name] = [step, state, batch, cfg]
        print(f"{name:<11} params {n:>10,d}  compile {compile_s:6.1f} s")
    sharding = distributed.batch_sharded(mesh)
    best = {k: float("inf") for k in steps}
    worst = {k: 0.0 for k in steps}
    key = jax.random.key(1)
    for _ in range(args.repeats):
        for name, entry in steps.items():
            step, state, batch, _ = entry
            with loop.one_off_setup():
                batches = [distributed.to_global(batch, sharding) for _ in range(args.iters + 1)]
                state, m = step(state, batches[0], key)  # warm
                jax.block_until_ready(m)
                t = time.perf_counter()
                for i in range(args.iters):
                    state, m = step(state, batches[i + 1], key)
                jax.block_until_ready((state, m))
                dt = (time.perf_counter() - t) / args.iters
            entry[1] = state
            best[name], worst[name] = min(best[name], dt), max(worst[name], dt)
    for name in steps:
        print(f"{name:<11} step {1e3 * best[name]:8.1f} ms (worst round {1e3 * worst[name]:8.1f} ms)  "
              f"batch {steps[name][3].train.batch_size}")
    print(f"loadavg after: {loadavg()}")


if __name__ == "__main__":
    main()
