"""The run directory: resolved config, metrics JSONL, final params, results, tables.

    <run_dir>/<name>/config.yaml        the resolved config (what actually ran)
                     metrics.jsonl      one JSON object per log/validation event
                     params.safetensors final params and BatchNorm statistics, "/"-joined keys
                     results.json       metrics per split + SHA-256 digest of the final params
                     checkpoints/       orbax: train state + Grain iterator state
                     tables/            Table 1 / Table 3 as Markdown, CSV, LaTeX

In a multi-process job every process computes the same values and process 0 alone writes them:
``primary_only`` is that rule, applied to every write here (and to the main job's tables).
"""

from __future__ import annotations

import functools
import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import jax
import numpy as np
import yaml
from flax import traverse_util
from safetensors.numpy import load_file, save_file

from urbannav_jax import atomic, distributed
from urbannav_jax import config as config_lib
from urbannav_jax.errors import UserError

PARAMS_FILE = "params.safetensors"
RESULTS_FILE = "results.json"
METRICS_FILE = "metrics.jsonl"
CONFIG_FILE = "config.yaml"


class ParamsFileError(UserError, ValueError):
    """A run's params file that exists but cannot be read."""


def primary_only(write):
    """A write that runs on process 0 only; elsewhere a no-op returning None.

    The processes of a job hold the same results (evaluation is gathered, params are global
    arrays), so one writer suffices and no two processes race for a file on shared storage.
    """

    @functools.wraps(write)
    def on_primary(*args, **kwargs):
        if jax.process_index() == 0:
            return write(*args, **kwargs)
        return None

    return on_primary


def flatten_variables(variables: dict) -> dict[str, np.ndarray]:
    """Host numpy copies, "/"-joined keys. Collective in a multi-process job (every process calls it)."""
    flat = traverse_util.flatten_dict(distributed.to_host(variables))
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


def config_changes(saved: dict, cfg: config_lib.Config) -> list[str]:
    """Dotted keys, other than the resumable ones, whose value differs between ``saved`` and ``cfg``."""
    resumable = config_lib.resumable_keys()
    now = {k: v for k, v, _ in config_lib.flat_items(cfg)}
    before = {k: v for k, v, _ in config_lib.flat_items(config_lib.from_dict(saved, "checkpoint"))}
    return sorted(k for k in now if k not in resumable and now[k] != before.get(k))


class RunDir:
    def __init__(self, path: Path):
        self.path = Path(path)
        self.event_writers: list = []  # more sinks for ``log`` (training/event_writers.py)

    @primary_only
    def write_config(self, cfg: config_lib.Config) -> None:
        """Record the resolved config. Called only once the resume check has passed and training
        is about to start, so a rejected command leaves an existing run directory untouched."""
        self.path.mkdir(parents=True, exist_ok=True)
        atomic.write_text(self.path / CONFIG_FILE, config_lib.dump_yaml(cfg))

    @property
    def config(self) -> config_lib.Config:
        return config_lib.load_config(self.path / CONFIG_FILE)

    @property
    def finished(self) -> bool:
        """The run wrote its final params and results: it is scored from those, never from checkpoints."""
        return (self.path / PARAMS_FILE).is_file() and (self.path / RESULTS_FILE).is_file()

    def config_changes(self, cfg: config_lib.Config) -> list[str]:
        """Non-resumable keys in which ``cfg`` differs from the recorded config (none for a new run)."""
        path = self.path / CONFIG_FILE
        if not path.is_file():
            return []
        saved = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
        return config_changes(saved, cfg)

    @primary_only
    def log(self, record: dict[str, Any]) -> None:
        with open(self.path / METRICS_FILE, "a", encoding="utf-8") as f:
            f.write(json.dumps(record, allow_nan=True) + "\n")
        for writer in self.event_writers:
            writer.write(record)

    def close_event_writers(self) -> None:
        writers, self.event_writers = self.event_writers, []
        for writer in writers:
            writer.close()

    def log_bytes(self) -> int:
        """The metrics log's size now: what a checkpoint saved now records (``rewind_log``)."""
        path = self.path / METRICS_FILE
        return path.stat().st_size if path.is_file() else 0

    @primary_only
    def rewind_log(self, size: int) -> None:
        """Cut the metrics log back to its first ``size`` bytes, atomically.

        A run killed after a checkpoint logged the steps past it, and its resume logs them again;
        cut back to the size recorded with the restored checkpoint (0 for a run that starts over),
        the log holds every step once.
        """
        path = self.path / METRICS_FILE
        if not path.is_file() or path.stat().st_size <= size:
            return
        with open(path, "rb") as f:
            kept = f.read(size)
        atomic.write_bytes(path, kept)

    def save_params(self, variables: dict) -> str:
        """Write the final params (process 0); every process calls it and gets the digest."""
        flat = flatten_variables(variables)
        digest = params_digest(flat)
        self._write_params(flat, digest)
        return digest

    @primary_only
    def _write_params(self, flat: dict[str, np.ndarray], digest: str) -> None:
        with atomic.replacing(self.path / PARAMS_FILE) as tmp:
            save_file(flat, str(tmp), metadata={"sha256": digest})

    def load_variables(self) -> dict:
        path = self.path / PARAMS_FILE
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no final params; did the run finish?")
        try:
            flat = load_file(str(path))
        except Exception as e:  # safetensors' own error names neither the file nor the fix
            raise ParamsFileError(f"{path}: not a readable safetensors file ({e}): the final "
                                  "params were cut short or overwritten") from None
        return unflatten_variables(flat)

    @primary_only
    def write_results(self, results: dict) -> None:
        atomic.write_text(self.path / RESULTS_FILE, json.dumps(results, indent=2, allow_nan=True))

    def results(self) -> dict:
        path = self.path / RESULTS_FILE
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
