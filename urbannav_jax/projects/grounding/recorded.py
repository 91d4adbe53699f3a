"""Whole samples recorded elsewhere, mixed into the training stream (``train.dagger_samples``,
``train.dagger_share``): a policy's own closed-loop states labelled with the walkers' way
(``projects/grounding/dagger.py`` writes them; docs/research/grounding.md). They are a
``MixedSource`` of the training stream (``data/extensions.py``)."""

from __future__ import annotations

import dataclasses
import json
import os
import zipfile
from pathlib import Path

import numpy as np

from urbannav_jax.config import Config, SamplerConfig
from urbannav_jax.data.extensions import MIXED_INDEX, MixedSource
from urbannav_jax.data.store import FeatureStore, StoreError

RECORDED_INDEX = MIXED_INDEX  # Batch.index of a recorded sample (-1 is padding)
# The synth keys the recorded samples' cities, features and noise depend on (not the walk counts).
RECORDED_SYNTH_KEYS = ("seed", "train_cities", "d_v", "d_t", "city_blocks", "landmark_spacing",
                       "pedestrians_per_block", "feature_noise", "text_noise")


class RecordedSamples(MixedSource):
    """Whole samples recorded elsewhere (a policy's own closed-loop states, ``urbannav dagger``),
    held in memory, taking ``share`` of the training stream's rows (``with_share``).

    ``open`` checks the file against the training config before any work starts: every field of
    ``batch.SAMPLE_FIELDS`` with the store's widths and the sampler's context and horizon, and, for
    the embedded benchmark, the synth config its cities and encoders came from."""

    def __init__(self, path: Path, arrays: dict[str, np.ndarray], share: float = 0.0):
        self.path, self.arrays, self.share = path, arrays, float(share)
        self.where = f"train.dagger_samples={path}"

    def with_share(self, share: float) -> RecordedSamples:
        return RecordedSamples(self.path, self.arrays, share)

    def rows(self, order: np.ndarray) -> dict[str, np.ndarray]:
        return {k: v[order] for k, v in self.arrays.items()}

    @staticmethod
    def open(path: str | os.PathLike, store: FeatureStore, cfg: SamplerConfig, synth: dict | None) -> RecordedSamples:
        path = Path(path)
        where = f"train.dagger_samples={path}"
        if not path.is_file():
            raise StoreError(f"{where}: no such file; expected the .npz of urbannav dagger")
        try:
            with np.load(path, allow_pickle=False) as f:
                arrays = {k: f[k] for k in f.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise StoreError(f"{where}: not a readable .npz ({e})") from e
        try:
            meta = json.loads(str(arrays.pop("meta")))
        except (KeyError, json.JSONDecodeError) as e:
            raise StoreError(f"{where}: field 'meta': expected the recorder's JSON metadata") from e
        if synth is not None:
            ours = json.loads(json.dumps({k: synth[k] for k in RECORDED_SYNTH_KEYS}))
            theirs = meta.get("synth") or {}
            differ = [k for k in RECORDED_SYNTH_KEYS if theirs.get(k) != ours[k]]
            if differ:
                raise StoreError(f"{path}: field 'meta.synth': recorded in other cities or with other encoders "
                                 f"({', '.join(f'{k}={theirs.get(k)!r}' for k in differ)}); expected this "
                                 f"config's {', '.join(f'synth.{k}={ours[k]!r}' for k in differ)}")
        t, h, d_v, d_t = cfg.context, cfg.pred, store.d_v, store.d_t
        n = len(arrays["obs"]) if "obs" in arrays else 0
        want = {"obs": (n, t, d_v), "future": (n, h, d_v), "text": (n, d_t), "past": (n, t, 2),
                "waypoints": (n, h, 2), "arrived": (n,), "goal": (n, 2), "step_scale": (n,)}
        for key, shape in want.items():
            got = arrays.get(key)
            if got is None or got.shape != shape or not np.issubdtype(got.dtype, np.floating):
                raise StoreError(f"{path}: field {key!r}: expected float {shape} (context {t}, pred {h}, "
                                 f"d_v {d_v}, d_t {d_t}), got {None if got is None else (got.dtype.name, got.shape)}")
            if not np.isfinite(got).all():
                raise StoreError(f"{path}: field {key!r}: expected finite values")
        if n == 0:
            raise StoreError(f"{path}: field 'obs': expected at least one sample, got none")
        half = ("obs", "future", "text")  # the store's dtypes, so a batch's dtypes never depend on the mix
        return RecordedSamples(path, {k: arrays[k].astype(np.float16 if k in half else np.float32) for k in want})

    def __len__(self) -> int:
        return int(self.arrays["obs"].shape[0])

    def __repr__(self) -> str:
        return f"RecordedSamples({str(self.path)!r}, samples={len(self)})"


def mixed_source(cfg: Config, store: FeatureStore) -> RecordedSamples | None:
    """The stream extension of ``train.dagger_samples`` / ``train.dagger_share`` (None without them)."""
    if not cfg.train.dagger_samples:
        return None
    synth = dataclasses.asdict(cfg.synth) if cfg.data.dataset == "urbannav_synth" else None
    return RecordedSamples.open(cfg.train.dagger_samples, store, cfg.sampler, synth).with_share(cfg.train.dagger_share)
