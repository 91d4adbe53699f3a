"""``urbannav tables RUN_DIR... --out DIR``: score finished runs and write Table 1 and Table 3.

Each run is re-evaluated from its saved params and resolved config on the fixed evaluation
sets stored beside its data, so every row of a table is scored on the same samples.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from urbannav_jax import tables
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.training import distributed, experiment, loop, run_files


def evaluate_run(run_path: Path, samples_per_goal: int | None = None):
    """(run, results per split, the config it was scored under)."""
    run = run_files.RunDir(run_path)
    cfg = run.config
    if samples_per_goal is not None:  # score every run on one evaluation set, however it was trained
        cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, samples_per_goal=samples_per_goal))
    root = Path(cfg.data.root) / cfg.data.dataset
    stores = {s: (FeatureStore.open(root / s), root / s) for s in cfg.data.eval_splits}
    return run, loop.evaluate_variables(run.load_variables(), cfg, distributed.make_mesh(), stores), cfg


def main(run_paths: list[Path], out: Path, baselines: list[str], published: bool,
         samples_per_goal: int | None = None) -> list[Path]:
    split_results, ablation, cfg = {}, {}, None
    for path in run_paths:
        run, res, cfg = evaluate_run(path, samples_per_goal)
        name = cfg.train.name
        if name in split_results:
            raise ValueError(f"{path}: two runs are named {name!r}; rename one with train.name=...")
        split_results[name] = res
        if "test_unseen" in res and not cfg.train.text_blind:
            ablation[name] = {"film": cfg.model.film, "hallucination": cfg.model.hallucination,
                              "metrics": res["test_unseen"]["exact"]}
    for b in baselines:  # on the last run's data and evaluation set
        split_results[b.replace("_", " ")] = experiment.baseline_results(cfg, b)
    rows = experiment.table_rows(split_results)
    written = tables.write_tables(out, rows, ablation or None, include_published=published)
    print(tables.to_markdown(tables.table1(rows, include_published=published)))
    if ablation:
        print()
        print(tables.to_markdown(tables.table3(ablation, include_published=published)))
    print("\nwrote " + ", ".join(str(p) for p in written))
    return written
