"""Each benchmark job's metrics, by variant and seed: what the tables (``report.py``) and the
data-scaling curve (``scaling.py``) both aggregate."""

from __future__ import annotations

from urbannav_jax.benchmark.plan import Job
from urbannav_jax.evaluation import rescore


def seed_metrics(jobs: list[Job], results: dict[str, dict], mode: str) -> dict[str, dict[int, dict]]:
    """{variant: {seed: {split: metrics in ``mode``}}} of the jobs that have results."""
    out: dict[str, dict[int, dict]] = {}
    for j in jobs:
        if j.job_id in results and "splits" in results[j.job_id]:
            rows = rescore.table_rows({j.job_id: results[j.job_id]["splits"]}, mode)[j.job_id]
            out.setdefault(j.variant, {})[j.seed] = rows
    return out
