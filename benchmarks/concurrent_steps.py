"""Two models' train steps one after the other against both at once in two Python threads: how much
of a 2-core CPU one small step leaves idle (the main job trains the policy and its control).

    python benchmarks/concurrent_steps.py                  # the main job's dims, batch 64, f32
    python benchmarks/concurrent_steps.py --dims official --fusion mlp --batch 16 --steps 10

Each model is ``train_step.py``'s own step (``build_ours``), fed pre-placed batches; a round
times ``--steps`` steps of model A then of model B, then both in two threads, started together.
"""

from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import train_step as ts  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fusion", default="film")
    ap.add_argument("--dims", default="main")
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--precision", default="f32")
    ap.add_argument("--steps", type=int, default=150)
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), "unknown CPU")
    print(f"{cpu}; loadavg {Path('/proc/loadavg').read_text().split()[:3]}")
    a, b = (ts.build_ours(args.fusion, args.dims, args.batch, args.precision) for _ in range(2))
    for s in (a, b):
        s.window(min(10, args.steps))
    n = args.steps
    print("| round | one after the other | in two threads | ratio |\n|---|---|---|---|")
    for r in range(args.rounds):
        t = time.perf_counter()
        a.window(n)
        b.window(n)
        seq = time.perf_counter() - t
        threads = [threading.Thread(target=s.window, args=(n,)) for s in (a, b)]
        t = time.perf_counter()
        for th in threads:
            th.start()
        for th in threads:
            th.join()
        par = time.perf_counter() - t
        print(f"| {r} | {seq:.2f} s ({2 * n / seq:.1f} steps/s) | {par:.2f} s ({2 * n / par:.1f} steps/s) | "
              f"{par / seq:.2f} |", flush=True)
    print(f"loadavg after {Path('/proc/loadavg').read_text().split()[:3]}")


if __name__ == "__main__":
    main()
