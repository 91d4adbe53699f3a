"""``urbannav tables RUN_DIR... --out DIR``: re-score finished runs and write Table 1 and Table 3.

Each run is re-evaluated from its saved params (``params.safetensors``; checkpoints are never
read) and resolved config, on the fixed evaluation sets stored beside its data, so every row of
a table is scored on the same samples. ``eval.mode`` picks the metrics that fill the tables;
with ``--published`` Table 1 shows the official mode (the authors' per-batch metric, the one
the published numbers were computed with) and says so in its caption.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from urbannav_jax import distributed, run_files, tables
from urbannav_jax.config import Config
from urbannav_jax.errors import UserError
from urbannav_jax.evaluation import baselines as baselines_lib
from urbannav_jax.evaluation.scoring import evaluate_variables, open_eval_stores, table_metrics

MODE_TEXT = {
    "exact": "exact metrics (per-sample means)",
    "official": "official metrics (the authors' per-batch means, batch {batch}, last ragged batch dropped)",
}


class DuplicateRunNameError(UserError, ValueError):
    pass


def table_rows(named_results: dict[str, dict], mode: str) -> dict[str, dict[str, dict]]:
    """{method: {split: scores}} -> {method: {split: metrics in ``mode``}} for tables.py."""
    return {m: {s: table_metrics(r[s], mode, f"{m}, {s}") for s in r if s in tables.SPLITS}
            for m, r in named_results.items()}


def caption(mode: str, official_batch_size: int, published: bool, what: str = "Measured rows") -> str:
    text = f"{what}: {MODE_TEXT[mode].format(batch=official_batch_size)}."
    if published:
        text += " Rows marked (published) are the paper's numbers, in the authors' official mode."
    return text


def evaluate_run(run_path: Path, samples_per_goal: int | None = None) -> tuple[run_files.RunDir, dict, Config]:
    """(run, scores per split, the config it was scored under), from the final params only."""
    run = run_files.RunDir(run_path)
    cfg = run.config
    if samples_per_goal is not None:  # score every run on one evaluation set, however it was trained
        cfg = dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, samples_per_goal=samples_per_goal))
    variables = run.load_variables()
    return run, evaluate_variables(variables, cfg, distributed.make_mesh(), open_eval_stores(cfg)), cfg


def main(run_paths: list[Path], out: Path, baselines: list[str], published: bool,
         samples_per_goal: int | None = None, mode: str | None = None) -> list[Path]:
    """Score every run (and the baselines, on the last run's data), write and print the tables.

    ``mode``: "exact" or "official"; default: the official mode with ``published`` (the numbers
    beside the paper's must be computed its way), else the last run's ``eval.mode``.
    """
    split_results, ablation, cfg = {}, {}, None
    scored = []
    for path in run_paths:
        run, res, cfg = evaluate_run(path, samples_per_goal)
        name = cfg.train.name
        if name in split_results:
            raise DuplicateRunNameError(f"{path}: two runs are named {name!r}; rename one with train.name=...")
        split_results[name] = res
        scored.append(cfg)
    mode = mode or ("official" if published else cfg.eval.mode)
    for cfg_i in scored:
        name = cfg_i.train.name
        if "test_unseen" in split_results[name] and not cfg_i.train.text_blind:
            unseen = table_metrics(split_results[name]["test_unseen"], mode, f"{name}, test_unseen")
            ablation[name] = {"film": cfg_i.model.film, "hallucination": cfg_i.model.hallucination, "metrics": unseen}
    stores = open_eval_stores(cfg) if baselines else {}
    for b in baselines:
        split_results[baselines_lib.display_name(b)] = baselines_lib.baseline_results(cfg, b, stores)
    rows = table_rows(split_results, mode)
    text = caption(mode, cfg.eval.official_batch_size, published)
    captions = {"table1": text, "table3": caption(mode, cfg.eval.official_batch_size, published, "Test-unseen")}
    written = tables.write_tables(out, rows, ablation or None, include_published=published, captions=captions)
    print(tables.to_markdown(tables.table1(rows, include_published=published, caption=text)))
    if ablation:
        print()
        print(tables.to_markdown(tables.table3(ablation, include_published=published, caption=captions["table3"])))
    print("\nwrote " + ", ".join(str(p) for p in written))
    return written
