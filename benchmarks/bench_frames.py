"""Cost of the current-frame pixels: drawing the embedded benchmark's pictures, and the training
pipeline's samples per second with and without them (0 and N Grain workers).

    python benchmarks/bench_frames.py                     # builds a benchmark in /tmp first
    python benchmarks/bench_frames.py --root data/urbannav_synth --workers 0 2

Reports the best of ``--repeats`` timed windows (the machine has slow phases) and the spread.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from urbannav_jax.config import SamplerConfig, SynthConfig
from urbannav_jax.data.pipeline import train_dataset
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.synth import ensure_benchmark
from urbannav_jax.synth.frames import SynthFrames


def bench_drawing(store: FeatureStore, size: int, n: int, repeats: int) -> None:
    src = SynthFrames(store, size)
    rng = np.random.default_rng(0)
    traj = rng.integers(0, store.num_trajectories, n)
    frame = rng.integers(0, store.traj_len[traj])
    t0 = time.perf_counter()
    for t in np.unique(traj):
        src.camera(int(t))  # regenerate the cities and walks once, as a worker does
    setup = time.perf_counter() - t0
    cities = len(src._cities)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for t, f in zip(traj, frame):
            src(int(t), int(f))
        times.append((time.perf_counter() - t0) / n * 1e3)
    print(f"draw {size}x{size}: {min(times):.3f} ms/frame (best of {repeats} windows of {n} frames; all: "
          f"{', '.join(f'{x:.3f}' for x in times)}); scene setup {setup:.2f} s for "
          f"{len(np.unique(traj))} walks in {cities} cities")


def bench_loader(store: FeatureStore, batch_size: int, steps: int, repeats: int, workers: int,
                 with_image: bool, size: int) -> None:
    cfg = SamplerConfig()
    frames = SynthFrames(store, size) if with_image else None
    it = iter(train_dataset(store, cfg, seed=0, batch_size=batch_size, num_workers=workers,
                            with_image=with_image, frames=frames))
    t0 = time.perf_counter()
    next(it)  # warm up: workers, page cache
    warm = time.perf_counter() - t0
    rates = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            next(it)
        rates.append(steps * batch_size / (time.perf_counter() - t0))
    it.close()
    print(f"loader batch {batch_size}, workers {workers}, image {'yes' if with_image else 'no'}: "
          f"{max(rates):,.0f} samples/s (best of {repeats} windows of {steps} batches; all: "
          f"{', '.join(f'{r:,.0f}' for r in rates)}; first batch {warm:.1f} s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--root", type=Path, default=Path("/tmp/bench_frames_synth"),
                    help="embedded benchmark root (built with the default SynthConfig if absent)")
    ap.add_argument("--size", type=int, default=224)
    ap.add_argument("--frames", type=int, default=2000, help="pictures per timed drawing window")
    ap.add_argument("--batch-size", type=int, default=64)
    ap.add_argument("--steps", type=int, default=20, help="batches per timed loader window")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 2])
    args = ap.parse_args()

    t0 = time.perf_counter()
    paths = ensure_benchmark(args.root, SynthConfig())
    print(f"benchmark at {args.root} ready in {time.perf_counter() - t0:.1f} s")
    store = FeatureStore.open(paths["train"])
    bench_drawing(store, args.size, args.frames, args.repeats)
    bench_loader(store, args.batch_size, args.steps, args.repeats, 0, False, args.size)
    for w in args.workers:
        bench_loader(store, args.batch_size, args.steps, args.repeats, w, True, args.size)


if __name__ == "__main__":
    main()
