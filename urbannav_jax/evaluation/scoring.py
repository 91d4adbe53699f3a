"""Predictions -> metrics: exact (step units and metres) and the authors' official per-batch mode.

``results[split]`` (what ``results.json`` and the tables hold) is
``{"exact": {...}, "exact_metres": {...}, "official": {...}, "num_samples": N}``; "official" is
absent when a split has fewer samples than one official batch (the authors' loader drops the
ragged last batch, so such a split has no official score).

The policy is scored across processes (``across_processes=True``): each process samples only its
rows of every global batch of ``eval.batch_size`` and the model runs on all devices, so neither
the sampling nor the forward pass is repeated anywhere; the predictions are then gathered so every
process computes the same table. Host predictors (the baselines) are cheap and run everywhere.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import jax

from urbannav_jax import distributed
from urbannav_jax import metrics as metrics_lib
from urbannav_jax.config import Config
from urbannav_jax.data import pipeline
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.errors import UserError
from urbannav_jax.evaluation.predictions import Predictions, Predictor, collect_predictions, policy_predictor

EvalStores = dict[str, tuple[FeatureStore, Path]]  # split -> (opened store, its directory)
TABLE_KEYS = ("AOE", "MAOE", "ADE", "MADE", "arrival_acc", "WF")


class MissingScoreError(UserError, KeyError):
    """A table asked for a metric mode that a run's results do not hold."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


def score(preds: Predictions, official_batch_size: int) -> dict[str, Any]:
    """Exact metrics (steps and metres) and the authors' official per-batch metrics."""
    logits = preds.arrival_logit
    labels = preds.arrived if logits is not None else None
    scale = preds.step_scale[:, None, None]
    out: dict[str, Any] = {
        "exact": metrics_lib.trajectory_metrics(preds.waypoints, preds.gt, logits, labels, mode="exact"),
        "exact_metres": metrics_lib.trajectory_metrics(
            preds.waypoints * scale, preds.gt * scale, logits, labels, mode="exact"
        ),
    }
    if len(preds.waypoints) >= official_batch_size:
        out["official"] = metrics_lib.trajectory_metrics(
            preds.waypoints, preds.gt, logits, labels, mode="official", batch_size=official_batch_size
        )
    out["num_samples"] = int(len(preds.waypoints))
    return out


def open_eval_stores(cfg: Config) -> EvalStores:
    root = Path(cfg.data.root) / cfg.data.dataset
    stores = {s: (FeatureStore.open(root / s), root / s) for s in cfg.data.eval_splits}
    for store, _ in stores.values():
        store.check_integrity(cfg.data.verify)
    return stores


def pixel_kwargs(cfg: Config, store: FeatureStore) -> dict[str, Any]:
    """Pipeline arguments that add ``Batch.image``: only the pixel policy reads frames, every
    other variant trains and evaluates on features alone (and needs no frame source)."""
    if cfg.model.fusion != "film_image":
        return {}
    from urbannav_jax.data import frames

    return {"with_image": True, "frames": frames.frame_source(cfg.data, store)}


def score_eval_set(predictor: Predictor, store: FeatureStore, eval_set: pipeline.EvalSet, cfg: Config, *,
                   across_processes: bool = False) -> dict:
    """Score ``predictor`` on ``eval_set``; ``across_processes``: a device predictor (the policy)
    whose global batch the processes of a multi-process job share (see the module docstring)."""
    processes = jax.process_count() if across_processes else 1
    if processes > 1 and cfg.eval.batch_size % jax.device_count():
        raise distributed.BatchSizeError(f"eval.batch_size={cfg.eval.batch_size} must be a multiple of the "
                                         f"{jax.device_count()} devices of a multi-process job")
    rows = dict(process_index=jax.process_index(), process_count=processes) if processes > 1 else {}
    batches = pipeline.eval_batches(store, eval_set, cfg.sampler, cfg.eval.batch_size // processes, **rows,
                                    **pixel_kwargs(cfg, store))
    return score(collect_predictions(predictor, batches, gather=processes > 1), cfg.eval.official_batch_size)


def evaluate_predictor(predictor: Predictor, store: FeatureStore, store_dir: Path, cfg: Config, *,
                       across_processes: bool = False) -> dict:
    """Score a predictor on the fixed evaluation set stored beside ``store``."""
    eval_set = pipeline.ensure_eval_set(store, store_dir, cfg.sampler, seed=cfg.data.eval_seed,
                                        samples_per_goal=cfg.eval.samples_per_goal)
    return score_eval_set(predictor, store, eval_set, cfg, across_processes=across_processes)


def evaluate_variables(variables: dict, cfg: Config, mesh, eval_stores: EvalStores) -> dict[str, dict]:
    predictor = policy_predictor(variables, cfg, mesh)
    return {split: evaluate_predictor(predictor, store, store_dir, cfg, across_processes=True)
            for split, (store, store_dir) in eval_stores.items()}


def table_metrics(split_result: dict, mode: str, where: str) -> dict[str, float]:
    """The metrics of one split in ``mode`` ("exact" or "official"), or a clear error."""
    if mode not in split_result:
        n = split_result.get("num_samples", "?")
        raise MissingScoreError(f"{where}: no {mode!r} scores ({n} samples; official mode needs at least "
                                "eval.official_batch_size samples)")
    return split_result[mode]


def headline(split_result: dict, mode: str = "exact") -> dict[str, float]:
    """The metrics logged per validation: AOE, MAOE, ADE, MADE, arrival accuracy, WF."""
    return {k: v for k, v in split_result[mode].items() if k in TABLE_KEYS}
