"""Training throughput of the small config: the compiled step alone, and the whole loop (Grain
sampling + host->device + step), on the embedded benchmark.

    python benchmarks/bench_train_step.py [--steps 200] [--repeats 3] [key=value ...]

Prints samples/s (best of --repeats, with the spread) for both, so a change to the loader or the
model can be measured before and after.
"""

from __future__ import annotations

import argparse
import functools
import time
from pathlib import Path

import jax
import jax.numpy as jnp

from urbannav_jax import config as config_lib
from urbannav_jax.data import pipeline
from urbannav_jax.training import distributed, experiment, loop, optim

ROOT = Path(__file__).resolve().parent.parent


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("overrides", nargs="*")
    args = p.parse_args()
    cfg = config_lib.load_config(ROOT / "configs" / "small.yaml", args.overrides)
    experiment.ensure_data(cfg)
    data = loop.open_datasets(cfg)
    mesh = distributed.make_mesh()
    repl, dsh = distributed.replicated(mesh), distributed.batch_sharded(mesh)
    bs = distributed.check_batch_size(cfg.train.batch_size, mesh)
    tx = optim.make_optimizer(cfg.optim, 10_000)
    example = pipeline.example_batch(data.train, cfg.sampler, bs)
    state = loop.create_train_state(jax.random.key(0), example, cfg.model, tx)
    state = jax.device_put(state, repl)
    # As the training loop runs it, but the batch is not donated: the step-only timing reuses one.
    step = jax.jit(functools.partial(loop.train_step, cfg=cfg, tx=tx), in_shardings=(repl, dsh, repl, repl),
                   out_shardings=(repl, repl), donate_argnums=(0,))
    key = jax.random.key(1)
    batch = distributed.to_global(example, dsh)
    quiet = jax.device_put(jnp.asarray(False), repl)  # a step between log boundaries: no param/update norms
    compiled = step.lower(state, batch, key, quiet).compile()

    def run_step_only(state):
        t = time.perf_counter()
        for _ in range(args.steps):
            state, m = compiled(state, batch, key, quiet)
        jax.block_until_ready(m)
        return state, args.steps * cfg.train.batch_size / (time.perf_counter() - t)

    def run_loop(state):
        it = iter(pipeline.train_dataset(data.train, cfg.sampler, seed=0, batch_size=bs,
                                         trajectories=data.train_trajectories))
        t = time.perf_counter()
        for _ in range(args.steps):
            state, m = compiled(state, distributed.to_global(next(it), dsh), key, quiet)
        jax.block_until_ready(m)
        return state, args.steps * cfg.train.batch_size / (time.perf_counter() - t)

    def run_loader_only():
        it = iter(pipeline.train_dataset(data.train, cfg.sampler, seed=0, batch_size=bs,
                                         trajectories=data.train_trajectories))
        t = time.perf_counter()
        for _ in range(args.steps):
            next(it)
        return args.steps * cfg.train.batch_size / (time.perf_counter() - t)

    state, _ = run_step_only(state)  # warm
    rates = {"step only": [], "loader only": [], "loop (loader + step)": []}
    for _ in range(args.repeats):
        state, r = run_step_only(state)
        rates["step only"].append(r)
        rates["loader only"].append(run_loader_only())
        state, r = run_loop(state)
        rates["loop (loader + step)"].append(r)
    print(f"small config, batch {cfg.train.batch_size}, {jax.device_count()} device(s), "
          f"{args.steps} steps x {args.repeats}")
    for name, r in rates.items():
        print(f"  {name:<22} best {max(r):8,.0f} samples/s  (spread {min(r):,.0f}-{max(r):,.0f})")


if __name__ == "__main__":
    main()
