"""VLM annotation throughput against the local fake endpoint (tests/fake_vlm.py), by concurrency.

    python -m benchmarks.annotation_throughput                        # from the repo root
    python -m benchmarks.annotation_throughput --latency 0.2 --concurrency 1 8 32 --trajectories 4

Each trajectory is a 40-frame straight walk of 90x160 JPEGs (tests/test_curate_vlm.py), asked the
annotation's questions: 11 landmark questions (frames 19, 21, .., 39) and 7 instruction questions,
18 requests. The fake answers after ``--latency`` seconds per request (a served 72B model takes
seconds; 0 measures the client's own overhead: JSON, base64, HTTP on localhost, the cache writes).
Every run starts from an empty cache. Requests/s is all requests over the wall time of
``annotate_dataset``. It measures this client's scheduling, not a VLM: a real server's throughput is
its own (tokens/s, batch size), and concurrency only helps up to what it batches.

Measured on the shared 2-core CPU, load average 15.4 (other jobs running), 8 trajectories, 144 requests:

    python -m benchmarks.annotation_throughput --trajectories 8 --latency 0.1 --concurrency 1 8 32
    concurrency 1: 8.6 requests/s, 8: 68.9 requests/s, 32: 79.4 requests/s (16.65, 2.09, 1.81 s)
    python -m benchmarks.annotation_throughput --trajectories 8 --latency 0 --concurrency 1 8   (load 13.9)
    concurrency 1: 105.1 requests/s, 8: 428.2 requests/s

With 0.1 s a request, 8 in flight reach 86% of the 80 requests/s that 8 ideal workers would; past that
a frame's two questions (landmarks, then the instruction) run one after the other and the last
trajectory's tail limits it. The client's own cost is under 10 ms a request here.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from fake_vlm import FakeVlm  # noqa: E402
from test_curate_vlm import write_walk  # noqa: E402

from urbannav_jax.config import CurateConfig  # noqa: E402
from urbannav_jax.curate.annotate import annotate_dataset  # noqa: E402


def run(trajectories: int, concurrency: int, latency: float, root: Path) -> tuple[int, float]:
    data = root / f"c{concurrency}"
    for i in range(trajectories):
        write_walk(data / f"walk_{i:04d}", seed=i)
    cfg = dataclasses.replace(CurateConfig(), vlm_concurrency=concurrency, vlm_retries=0)
    with FakeVlm() as vlm:
        vlm.delay_s = latency
        start = time.perf_counter()
        report = annotate_dataset(data, cfg, url=vlm.url, log=lambda _: None)
        elapsed = time.perf_counter() - start
    assert report.failures == 0
    shutil.rmtree(data)
    return report.requests, elapsed


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trajectories", type=int, default=4)
    p.add_argument("--latency", type=float, default=0.1, help="seconds the fake takes per request")
    p.add_argument("--concurrency", type=int, nargs="+", default=[1, 8])
    args = p.parse_args()
    with open("/proc/loadavg") as f:
        print(f"load average: {f.read().strip()}")
    with tempfile.TemporaryDirectory() as tmp:
        for c in args.concurrency:
            requests, elapsed = run(args.trajectories, c, args.latency, Path(tmp))
            print(f"concurrency {c:3d}, latency {args.latency:.3f} s: {requests} requests in {elapsed:.2f} s = "
                  f"{requests / elapsed:.1f} requests/s")


if __name__ == "__main__":
    main()
