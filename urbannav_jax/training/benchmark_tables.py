"""``urbannav tables RUN_DIR... --out DIR``: score finished runs and write Table 1 and Table 3.

Each run is re-evaluated from its saved params and resolved config on the fixed evaluation
sets stored beside its data, so every row of a table is scored on the same samples.
"""

from __future__ import annotations

from pathlib import Path

from urbannav_jax import tables
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.training import distributed, experiment, loop, run_files


def evaluate_run(run_path: Path) -> tuple[run_files.RunDir, dict]:
    run = run_files.RunDir(run_path)
    cfg = run.config
    root = Path(cfg.data.root) / cfg.data.dataset
    stores = {s: (FeatureStore.open(root / s), root / s) for s in cfg.data.eval_splits}
    return run, loop.evaluate_variables(run.load_variables(), cfg, distributed.make_mesh(), stores)


def main(run_paths: list[Path], out: Path, baselines: list[str], published: bool) -> list[Path]:
    split_results, ablation = {}, {}
    for path in run_paths:
        run, res = evaluate_run(path)
        cfg = run.config
        name = cfg.train.name
        if name in split_results:
            raise ValueError(f"{path}: two runs are named {name!r}; rename one with train.name=...")
        split_results[name] = res
        if "test_unseen" in res and not cfg.train.text_blind:
            ablation[name] = {"film": cfg.model.film, "hallucination": cfg.model.hallucination,
                              "metrics": res["test_unseen"]["exact"]}
    first_cfg = run_files.RunDir(run_paths[0]).config
    for b in baselines:
        split_results[b.replace("_", " ")] = experiment.baseline_results(first_cfg, b)
    rows = experiment.table_rows(split_results)
    written = tables.write_tables(out, rows, ablation or None, include_published=published)
    print(tables.to_markdown(tables.table1(rows, include_published=published)))
    if ablation:
        print()
        print(tables.to_markdown(tables.table3(ablation, include_published=published)))
    print("\nwrote " + ", ".join(str(p) for p in written))
    return written
