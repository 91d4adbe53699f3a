"""A small random-walk feature store for tests that need data but not the synth city."""

from pathlib import Path

import numpy as np

from urbannav_jax.data.store import FeatureStore, Target
from urbannav_jax.data.store_writer import StoreWriter


def make_random_store(path: Path, *, n_traj: int = 12, frames: int = 80, d_v: int = 16, d_t: int = 8,
                      seed: int = 0, step: float = 0.2, first_goal: int = 20) -> FeatureStore:
    """Smooth random walks (``step`` metres per 5 Hz pose) with random landmark goals."""
    rng = np.random.default_rng(seed)
    with StoreWriter(path, d_v=d_v, d_t=d_t, encoders={"visual": "random", "text": "random"}) as w:
        for i in range(n_traj):
            n = 5 * frames
            yaw = np.cumsum(rng.normal(0, 0.03, n))
            poses = np.zeros((n, 7))
            poses[:, 0], poses[:, 2] = np.cumsum(step * np.sin(yaw)), np.cumsum(step * np.cos(yaw))
            poses[:, 4], poses[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
            targets = [Target(int(t), f"landmark {rng.integers(30)}", float(rng.uniform(0, 10)), (0, 0, 1, 1))
                       for t in rng.integers(first_goal, frames, 10)]
            w.add_trajectory(f"traj_{i:02d}", poses, rng.normal(size=(frames, d_v)), targets)
        w.finish(text_features=lambda s: rng.normal(size=(len(s), d_t)))
    return FeatureStore.open(path)


# Overrides for a tiny training run on make_dataset's store: seconds per run on two cores.
TINY_TRAIN = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
              "train.batch_size=8", "train.log_every=2", "eval.batch_size=32", "train.progress=false",
              "optim.lr=1e-3", "train.controls=[]", "eval.baselines=[]", "data.eval_splits=[test_unseen]"]


def make_dataset(root: Path, splits=("train", "test_seen", "test_unseen"), **kw) -> Path:
    for i, split in enumerate(splits):
        make_random_store(root / split, seed=kw.pop("seed", 0) + i, **kw)
    return root
