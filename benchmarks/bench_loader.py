"""Samples per second of the training pipeline on a feature store.

    python benchmarks/bench_loader.py STORE [--batch-size 64] [--steps 200] [--workers 0]
    python benchmarks/bench_loader.py /tmp/bench_store --make 200x120x384   # random store first

Reports the best of ``--repeats`` timed windows (the machine has slow phases) and the spread.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from urbannav_jax.config import SamplerConfig
from urbannav_jax.data.pipeline import GoalSource, train_dataset
from urbannav_jax.data.store import FeatureStore, StoreWriter, Target


def make_random_store(path: Path, n_traj: int, frames: int, d_v: int, d_t: int = 512, seed: int = 0) -> None:
    """Wandering 0.28 m/s walks, random features, ~60 landmark instructions per trajectory."""
    rng = np.random.default_rng(seed)
    with StoreWriter(path, d_v=d_v, d_t=d_t, encoders={"visual": "random", "text": "random"},
                     source={"benchmark": "bench_loader.py"}, overwrite=True) as w:
        for i in range(n_traj):
            n = 5 * frames
            yaw = np.cumsum(rng.normal(0, 0.02, n))
            poses = np.zeros((n, 7))
            poses[:, 0], poses[:, 2] = np.cumsum(0.056 * np.sin(yaw)), np.cumsum(0.056 * np.cos(yaw))
            poses[:, 4], poses[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
            targets = [Target(int(t), f"walk to landmark {rng.integers(5000)}", float(rng.uniform(0, 20)),
                              (0.0, 0.0, 10.0, 10.0)) for t in rng.integers(0, frames, 60)]
            w.add_trajectory(f"bench_{i:05d}", poses, rng.normal(size=(frames, d_v)).astype(np.float32), targets)
        w.finish(text_features=lambda s: rng.normal(size=(len(s), d_t)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("store", type=Path)
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=200, help="batches per timed window")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=0, help="Grain multiprocessing workers")
    ap.add_argument("--make", metavar="TxFxD", help="first write a random store: trajectories x frames x d_v")
    args = ap.parse_args()

    if args.make:
        n_traj, frames, d_v = (int(x) for x in args.make.split("x"))
        t0 = time.perf_counter()
        make_random_store(args.store, n_traj, frames, d_v)
        print(f"wrote {args.store} ({args.make}) in {time.perf_counter() - t0:.1f} s")

    store, cfg = FeatureStore.open(args.store), SamplerConfig()
    print(f"{store}: {len(GoalSource(store, cfg))} usable goals")
    it = iter(train_dataset(store, cfg, seed=0, batch_size=args.batch_size, num_workers=args.workers))
    next(it)  # warm up: threads, workers, page cache
    rates = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        for _ in range(args.steps):
            next(it)
        rates.append(args.steps * args.batch_size / (time.perf_counter() - t0))
    print(f"batch {args.batch_size}, workers {args.workers}: {max(rates):,.0f} samples/s "
          f"(best of {args.repeats} windows of {args.steps} batches; all: "
          f"{', '.join(f'{r:,.0f}' for r in rates)})")


if __name__ == "__main__":
    main()
