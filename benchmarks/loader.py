"""Does the Grain loader keep the train step fed? Loader samples/s against the step's, and the
whole loop (loader + host->device + step) as training runs it.

    python benchmarks/loader.py                                        # random store at official dims
    python benchmarks/loader.py --store data/urbannav_synth/train --dims small --batch 64
    python benchmarks/loader.py --batch 16 --precision bf16 --workers 0 2 --json /tmp/loader.json
    python benchmarks/loader.py --store data/urbannav_synth/train --fusion film --dims main --batch 64 \
        --precision f32 --per-element        # the main job's loader beside Grain's per-element composition

The loader is ``pipeline.train_dataset`` (the training program's), timed alone over ``--steps``
batches; the step is ``benchmarks/train_step.py``'s (the compiled training step, fed a device
batch per step); the loop feeds the step from the loader with no host sync until the end of the
window, as ``loop.train_and_evaluate`` does. The loader should deliver at least ``--target`` (20)
times what the step consumes, so that it costs the loop a few percent of one core at most.
Without ``--store`` a random store at the dims' feature widths is written to a temporary
directory (``--make`` trajectories x frames). Best of ``--repeats`` windows, spread and
``/proc/loadavg`` printed: the machine may be shared.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import jax
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_step as step_bench  # noqa: E402

from urbannav_jax import (
    atomic,  # noqa: E402
    distributed,  # noqa: E402
)
from urbannav_jax.config import SamplerConfig  # noqa: E402
from urbannav_jax.data import pipeline, sampling  # noqa: E402
from urbannav_jax.data.batch import Batch  # noqa: E402
from urbannav_jax.data.store import FeatureStore, Target  # noqa: E402
from urbannav_jax.data.store_writer import StoreWriter  # noqa: E402


def make_random_store(path: Path, n_traj: int, frames: int, d_v: int, d_t: int, seed: int = 0) -> None:
    """Wandering 0.28 m/s walks, random features, ~60 landmark instructions per trajectory."""
    rng = np.random.default_rng(seed)
    with StoreWriter(path, d_v=d_v, d_t=d_t, encoders={"visual": "random", "text": "random"},
                     source={"benchmark": "benchmarks/loader.py"}, overwrite=True) as w:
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


class _PerElementDraws(pipeline.grain.transforms.RandomMap):
    """The composition ``pipeline.TrainBatches`` replaced: each sample's draws in Grain's
    per-element map (its RNG keyed by the element), the arrays then built a batch at a time. The
    same stream, batch for batch (``main`` checks the first ones)."""

    def __init__(self, store, cfg):
        self.store, self.cfg = store, cfg

    def random_map(self, goal, rng):
        spec = sampling.draw_spec(self.store, int(goal), rng, self.cfg)
        return {"spec": spec, "noise": sampling.input_noise(rng, self.cfg), "index": np.int64(goal)}


def per_element_dataset(store, cfg, batch: int, seed: int = 0):
    def collate(elements):
        noise = [e["noise"] for e in elements]
        fields = sampling.build_samples(store, sampling.specs_of([e["spec"] for e in elements]),
                                        None if noise[0] is None else np.stack(noise), cfg)
        return Batch(**fields, weight=np.ones(len(elements), np.float32),
                     index=np.array([e["index"] for e in elements], np.int64), image=None)

    sample_seed = int(np.random.SeedSequence([seed, 0]).generate_state(1)[0])  # train_dataset's
    ds = (pipeline.grain.MapDataset.source(pipeline.GoalSource(store, cfg)).shuffle(seed=seed).repeat(None)
          .random_map(_PerElementDraws(store, cfg), seed=sample_seed)
          .batch(batch, drop_remainder=True, batch_fn=collate))
    return ds.to_iter_dataset(pipeline.DEFAULT_READ_OPTIONS)


def loader_window(it, steps: int, batch: int) -> float:
    t0 = time.perf_counter()
    for _ in range(steps):
        next(it)
    return steps * batch / (time.perf_counter() - t0)


def loop_window(it, step: step_bench.OurStep, steps: int) -> float:
    t0 = time.perf_counter()
    state = step.state
    for _ in range(steps):
        state, metrics = step.compiled(state, distributed.to_global(next(it), step.data_sharding), step.key)
    jax.block_until_ready((state, metrics))
    step.state = state
    return steps * step.batch / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--store", type=Path, help="a feature store (default: a random one at the dims' widths)")
    ap.add_argument("--make", default="40x300", metavar="TxF", help="random store: trajectories x frames")
    ap.add_argument("--fusion", default="mlp", choices=step_bench.FUSIONS)
    ap.add_argument("--dims", default="official", choices=list(step_bench.DIMS))
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--cpu-fusions", choices=["default", "dots"], help="train.cpu_fusions (default: the config's)")
    ap.add_argument("--precision", default="bf16", choices=["f32", "bf16"])
    ap.add_argument("--workers", type=int, nargs="+", default=[0], help="Grain multiprocessing workers")
    ap.add_argument("--steps", type=int, default=20, help="steps (batches) per timed window")
    ap.add_argument("--loader-steps", type=int, default=200, help="batches per loader-only window")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--target", type=float, default=20.0, help="required loader / step ratio")
    ap.add_argument("--per-element", action="store_true",
                    help="also time Grain's per-element composition, which TrainBatches replaced, alone and "
                         "feeding the step, alternated with the loader")
    ap.add_argument("--json", type=Path)
    args = ap.parse_args(argv)

    load_before = step_bench.loadavg()
    with tempfile.TemporaryDirectory(prefix="loader_bench_") as tmp:
        store_path = args.store
        if store_path is None:
            _, d_v, d_t = step_bench.DIMS[args.dims]
            n_traj, frames = (int(x) for x in args.make.split("x"))
            store_path = Path(tmp) / "store"
            make_random_store(store_path, n_traj, frames, d_v, d_t)
        store, sampler = FeatureStore.open(store_path), SamplerConfig()
        print(f"{store_path}: {len(pipeline.GoalSource(store, sampler))} usable goals, D_v {store.d_v}, "
              f"D_t {store.d_t}; loadavg {load_before}")
        step = step_bench.build_ours(args.fusion, args.dims, args.batch, args.precision, (store.d_v, store.d_t),
                                     cpu_fusions=args.cpu_fusions)
        rows = []
        for workers in args.workers:
            it = iter(pipeline.train_dataset(store, sampler, seed=0, batch_size=args.batch, num_workers=workers))
            next(it)  # threads, workers, page cache
            rates = {"loader": [], "step": [], "loop": []}
            reference = iter(per_element_dataset(store, sampler, args.batch)) if args.per_element else None
            if reference is not None:
                rates["per_element"], rates["per_element_loop"] = [], []
                first = iter(pipeline.train_dataset(store, sampler, seed=0, batch_size=args.batch))
                for _ in range(3):  # the same stream: what is timed is the composition alone
                    a, b = next(first), next(reference)
                    if not all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("index", "past", "obs")):
                        raise SystemExit("the per-element composition no longer gives train_dataset's stream")
            for _ in range(args.repeats):  # alternate, so a slow phase hits all of them
                rates["loader"].append(loader_window(it, args.loader_steps, args.batch))
                if reference is not None:
                    rates["per_element"].append(loader_window(reference, args.loader_steps, args.batch))
                rates["step"].append(args.steps * args.batch / step.window(args.steps))
                rates["loop"].append(loop_window(it, step, args.steps))
                if reference is not None:
                    rates["per_element_loop"].append(loop_window(reference, step, args.steps))
            best = {k: max(v) for k, v in rates.items()}
            row = {"workers": workers, **{f"{k}_samples_s": v for k, v in best.items()},
                   **{f"{k}_samples_s_worst": min(v) for k, v in rates.items()},
                   "ratio": best["loader"] / best["step"], "loop_fraction_of_step": best["loop"] / best["step"]}
            rows.append(row)
            del it
    load_after = step_bench.loadavg()
    print(f"jax {jax.__version__}, {step_bench.cpu_model()}; {args.fusion} {args.dims} B={args.batch} "
          f"{args.precision}; best of {args.repeats} windows (worst); loadavg before {load_before}, after {load_after}")
    print("| workers | loader samples/s | step samples/s | loop samples/s | loader / step | loop / step |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "per_element_samples_s" in r:
            print(f"Grain's per-element composition (workers 0): loader {r['per_element_samples_s']:,.0f} "
                  f"({r['per_element_samples_s_worst']:,.0f}) samples/s, this loader "
                  f"{r['loader_samples_s'] / r['per_element_samples_s']:.2f}x it; the loop fed by it "
                  f"{r['per_element_loop_samples_s']:.1f} ({r['per_element_loop_samples_s_worst']:.1f}) samples/s, "
                  f"this loop {r['loop_samples_s'] / r['per_element_loop_samples_s']:.2f}x it")
        ok = "ok" if r["ratio"] >= args.target else f"BELOW {args.target:g}x"
        print(f"| {r['workers']} | {r['loader_samples_s']:,.0f} ({r['loader_samples_s_worst']:,.0f}) | "
              f"{r['step_samples_s']:.1f} ({r['step_samples_s_worst']:.1f}) | {r['loop_samples_s']:.1f} "
              f"({r['loop_samples_s_worst']:.1f}) | {r['ratio']:.0f}x {ok} | {r['loop_fraction_of_step']:.2f} |")
    if args.json:
        payload = {"jax": jax.__version__, "cpu": step_bench.cpu_model(),
                   "store": str(args.store or f"random {args.make}"), "fusion": args.fusion, "dims": args.dims,
                   "batch": args.batch, "precision": args.precision, "loadavg_before": load_before,
                   "loadavg_after": load_after, "target_ratio": args.target, "results": rows}
        atomic.write_text(args.json, json.dumps(payload, indent=2))


if __name__ == "__main__":
    main()
