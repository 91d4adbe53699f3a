"""What ``FeatureStore.check_integrity`` costs: SHA-256 plus the NaN/inf scan, in MB/s.

    python -m benchmarks.bench_store_verify                      # a 3 GB store under /tmp
    python -m benchmarks.bench_store_verify --gb 6 --dir /data/tmp --keep

Builds a store whose ``visual`` array holds ``--gb`` GB of float16 features (d_v 1024, the
DINOv2-L width; random bytes drawn from finite float16 values), written through ``StoreWriter``
as extraction writes it, then times three passes over the same files:

  warm  ``check_integrity("always")`` right after writing (the files in the page cache)
  cold  the same after ``posix_fadvise(DONTNEED)`` drops this store's pages (disk speed)
  skip  ``check_integrity("first_use")`` with a current record: stat calls only

and ``hashlib.sha256`` alone over the warm files, to separate hashing from the scan. The
first-use cost of a real store is its size over the cold (or warm) rate.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from urbannav_jax.data.store import FeatureStore, Target
from urbannav_jax.data.store_writer import StoreWriter

D_V, D_T, FRAMES_PER_TRAJ = 1024, 512, 120


def build(path: Path, gb: float) -> FeatureStore:
    n_traj = max(1, int(gb * 1e9 / (FRAMES_PER_TRAJ * D_V * 2)))
    rng = np.random.default_rng(0)
    block = rng.normal(size=(FRAMES_PER_TRAJ, D_V)).astype(np.float16)
    poses = np.zeros((5 * FRAMES_PER_TRAJ, 7), np.float32)
    poses[:, 2], poses[:, 6] = np.arange(5 * FRAMES_PER_TRAJ) * 0.2, 1.0
    with StoreWriter(path, d_v=D_V, d_t=D_T) as w:
        for i in range(n_traj):
            visual = np.roll(block, i, axis=0)  # not one repeated block: no compressible pattern
            w.add_trajectory(f"clip_{i:06d}", poses, visual, [Target(60, f"goal {i % 500}", 3.0, (0, 0, 1, 1))])
        w.finish(text_features=lambda s: rng.normal(size=(len(s), D_T)))
    return FeatureStore.open(path)


def drop_cache(store: FeatureStore) -> None:
    for meta in store.manifest["arrays"].values():
        fd = os.open(store.path / meta["file"], os.O_RDONLY)
        try:
            os.fsync(fd)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)


def sha_only(store: FeatureStore) -> float:
    t0 = time.perf_counter()
    for meta in store.manifest["arrays"].values():
        h = hashlib.sha256()
        with open(store.path / meta["file"], "rb", buffering=0) as f:
            while chunk := f.read(1 << 24):
                h.update(chunk)
    return time.perf_counter() - t0


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--gb", type=float, default=3.0)
    p.add_argument("--dir", type=Path, default=None, help="where to build it (default: a temp dir)")
    p.add_argument("--keep", action="store_true")
    args = p.parse_args()
    root = Path(tempfile.mkdtemp(prefix="bench_verify_", dir=args.dir))
    try:
        t0 = time.perf_counter()
        store = build(root / "store", args.gb)
        size = sum((store.path / m["file"]).stat().st_size for m in store.manifest["arrays"].values())
        print(f"built {size / 1e9:.2f} GB in {time.perf_counter() - t0:.1f} s ({store})")
        rates = {}
        for name in ("warm", "cold"):
            if name == "cold":
                drop_cache(store)
            r = store.check_integrity("always")
            rates[name] = size / 1e6 / r.seconds
            print(f"{name:5s} check_integrity('always'): {r}  -> {rates[name]:.0f} MB/s")
        s = sha_only(store)
        print(f"sha256 alone (warm): {size / 1e6 / s:.0f} MB/s")
        r = FeatureStore.open(store.path).check_integrity("first_use")
        print(f"skip  check_integrity('first_use') with a current record: {r.seconds * 1e3:.1f} ms ({r})")
        real = 11.5e9
        print(f"first use of an 11.5 GB store: {real / 1e6 / rates['cold']:.0f} s cold, "
              f"{real / 1e6 / rates['warm']:.0f} s warm")
    finally:
        if not args.keep:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
