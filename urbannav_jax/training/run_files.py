"""The run directory: resolved config, metrics JSONL, final params, results, tables.

    <run_dir>/<name>/config.yaml        the resolved config (what actually ran)
                     metrics.jsonl      one JSON object per log/validation event
                     params.safetensors final params and BatchNorm statistics, "/"-joined keys
                     results.json       metrics per split + SHA-256 digest of the final params
                     checkpoints/       orbax: train state + Grain iterator state
                     tables/            Table 1 / Table 3 as Markdown, CSV, LaTeX
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np
from flax import traverse_util
from safetensors.numpy import load_file, save_file

from urbannav_jax import atomic
from urbannav_jax import config as config_lib

PARAMS_FILE = "params.safetensors"


def flatten_variables(variables: dict) -> dict[str, np.ndarray]:
    flat = traverse_util.flatten_dict(jax.device_get(variables))
    return {"/".join(map(str, k)): np.ascontiguousarray(np.asarray(v)) for k, v in flat.items()}


def unflatten_variables(flat: dict[str, np.ndarray]) -> dict:
    return traverse_util.unflatten_dict({tuple(k.split("/")): v for k, v in flat.items()})


def params_digest(flat: dict[str, np.ndarray]) -> str:
    """SHA-256 over sorted (name, dtype, shape, bytes): equal iff two runs' params are bit-equal."""
    h = hashlib.sha256()
    for name in sorted(flat):
        a = flat[name]
        h.update(f"{name}|{a.dtype.str}|{a.shape}|".encode())
        h.update(a.tobytes())
    return h.hexdigest()


class RunDir:
    def __init__(self, path: Path):
        self.path = Path(path)

    @classmethod
    def create(cls, path: Path, cfg: config_lib.Config) -> "RunDir":
        run = cls(path)
        run.path.mkdir(parents=True, exist_ok=True)
        atomic.write_text(run.path / "config.yaml", config_lib.dump_yaml(cfg))
        return run

    @property
    def config(self) -> config_lib.Config:
        return config_lib.load_config(self.path / "config.yaml")

    def log(self, record: dict[str, Any]) -> None:
        with open(self.path / "metrics.jsonl", "a", encoding="utf-8") as f:
            f.write(json.dumps(record, allow_nan=True) + "\n")

    def save_params(self, variables: dict) -> str:
        flat = flatten_variables(variables)
        digest = params_digest(flat)
        tmp = self.path / f".{PARAMS_FILE}.tmp"
        save_file(flat, str(tmp), metadata={"sha256": digest})
        tmp.replace(self.path / PARAMS_FILE)
        return digest

    def load_variables(self) -> dict:
        path = self.path / PARAMS_FILE
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no final params; did the run finish?")
        return unflatten_variables(load_file(str(path)))

    def write_results(self, results: dict) -> None:
        atomic.write_text(self.path / "results.json", json.dumps(results, indent=2, allow_nan=True))

    def results(self) -> dict:
        path = self.path / "results.json"
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no results; did the run finish?")
        return json.loads(path.read_text())


class _NoBar:
    def update(self, n: int = 1) -> None: ...
    def set_postfix(self, **kw) -> None: ...
    def close(self) -> None: ...


def progress_bar(*, total: int, initial: int, enabled: bool, desc: str):
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, file=sys.stderr, dynamic_ncols=True, mininterval=1.0)
