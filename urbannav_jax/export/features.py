"""Where a run's features came from: the training store's manifest records the encoders extraction used.

The embedded synthetic benchmark has no image or text encoder (its features are fixed
projections of a scene vector and of the instruction, urbannav_jax.synth): a bundle of such a
run says its features come from elsewhere. A store built by ``urbannav_jax.extract`` names the
DINOv2 and CLIP checkpoints it ran; those can be exported beside the policy
(urbannav_jax/export/encoders.py) when their directories are given.
"""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from urbannav_jax.config import Config
from urbannav_jax.runtime.bundle import BundleError

SYNTH_PREFIX = "synth-"


class FeatureSource(NamedTuple):
    kind: str  # "synthetic" | "extracted" | "unknown"
    store: str
    visual: str | None
    text: str | None
    typical_step_length_m: float | None
    note: str
    extraction: dict[str, Any] | None = None  # the store manifest's source.extraction (encoder paths, preprocessing)

    def to_json(self) -> dict[str, Any]:
        d = self._asdict()
        d.pop("typical_step_length_m")
        d.pop("extraction")
        return d


def require_module(name: str, flag: str) -> None:
    if importlib.util.find_spec(name) is None:
        raise BundleError(f"{name} is not installed: pip install 'urbannav-jax[export]' (or pass {flag})")


def _median_step(split_dir: Path, manifest: dict[str, Any]) -> float | None:
    entry = manifest.get("arrays", {}).get("traj_step_scale")
    if not entry:
        return None
    try:
        values = np.fromfile(split_dir / entry["file"], dtype=entry["dtype"])
    except OSError:
        return None
    values = values[np.isfinite(values) & (values > 0)]
    return float(np.median(values)) if values.size else None


def describe_features(cfg: Config) -> FeatureSource:
    split_dir = Path(cfg.data.root) / cfg.data.dataset / cfg.data.train_split
    path = split_dir / "manifest.json"
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return FeatureSource("unknown", str(split_dir), None, None, None,
                             f"{path} not found at export time: the encoders that made the training features are "
                             "not recorded here; feed features from the same encoders the run was trained on")
    encoders = manifest.get("encoders", {})
    visual, text = encoders.get("visual"), encoders.get("text")
    step = _median_step(split_dir, manifest)
    if all(str(e).startswith(SYNTH_PREFIX) for e in (visual, text)):
        return FeatureSource("synthetic", str(split_dir), visual, text, step,
                             "features come from elsewhere: the embedded synthetic benchmark's fixed projections "
                             "(urbannav_jax.synth), no image or text encoder; this bundle takes features only")
    return FeatureSource("extracted", str(split_dir), visual, text, step,
                         "features from the encoders named here (urbannav_jax.extract): feed the same encoders' "
                         "outputs, or use the encoders exported in this bundle where 'encoders' lists them",
                         manifest.get("source", {}).get("extraction"))
