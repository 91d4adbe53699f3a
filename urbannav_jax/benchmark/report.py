"""The benchmark's tables with 95% intervals, the ordering check and ``OUT/benchmark.md``.

Every cell is the mean over seeds of the metric in ``eval.mode`` (``rescore.table_rows``, as the
main job fills its Table 1) with its Student-t interval (``intervals.estimate``). Constant
velocity is deterministic and scored once, so its cells are plain numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from urbannav_jax import atomic, tables
from urbannav_jax.benchmark import intervals
from urbannav_jax.benchmark import plan as plan_lib
from urbannav_jax.benchmark.plan import Job, Plan
from urbannav_jax.benchmark.seeds import seed_metrics
from urbannav_jax.tables import Estimate

BENCHMARK_MD = "benchmark.md"
TABLES_DIR = "tables"
SECTIONS_FILE = "report_sections.json"  # the Markdown of every part reported so far, for benchmark.md
ORDER_SPLIT = "test_unseen"


def aggregate(by_seed: dict[int, dict]) -> dict[str, dict[str, Estimate]]:
    """{seed: {split: metrics}} -> {split: {metric: Estimate over seeds}}."""
    splits = dict.fromkeys(s for rows in by_seed.values() for s in rows)
    return {s: {m: intervals.estimate([rows[s].get(m, math.nan) for rows in by_seed.values() if s in rows])
                for m in tables.METRICS} for s in splits}


def table1_rows(per_variant: dict[str, dict[int, dict]], constant_velocity: dict | None) -> dict[str, dict]:
    rows = {v.label: aggregate(per_variant[v.key]) for v in plan_lib.TABLE1 if v.key in per_variant}
    if constant_velocity is not None:
        rows[plan_lib.CONSTANT_VELOCITY] = constant_velocity
    return rows


def table3_rows(per_variant: dict[str, dict[int, dict]]) -> dict[str, dict]:
    out = {}
    for v in plan_lib.TABLE3:
        if v.key in per_variant:
            unseen = aggregate(per_variant[v.key]).get(ORDER_SPLIT)
            if unseen is not None:
                out[v.label] = {"film": v.film, "hallucination": v.hallucination, "metrics": unseen}
    return out


def _mean(cell: Any) -> float:
    return cell.mean if isinstance(cell, Estimate) else float(cell) if cell is not None else math.nan


def ordering_lines(rows: dict[str, dict], split: str = ORDER_SPLIT, metric: str = "AOE") -> list[str]:
    """Does the paper's ordering hold for the means, and which neighbours' intervals overlap?"""
    names = [n for n in plan_lib.ORDERING if split in rows.get(n, {})]
    if len(names) < 2:
        return [f"ordering on {split} {metric}: fewer than two of {', '.join(plan_lib.ORDERING)} were run"]
    cells = [rows[n][split][metric] for n in names]
    means = [_mean(c) for c in cells]
    holds = all(a < b for a, b in zip(means, means[1:]))
    shown = ", ".join(f"{m:.2f}" for m in means)
    lines = [f"paper's ordering {' < '.join(names)} on {split} {metric} (means {shown}): "
             + ("holds" if holds else "does NOT hold")]
    overlapping, unknown = [], []
    for (a, ca), (b, cb) in zip(zip(names, cells), zip(names[1:], cells[1:])):
        o = intervals.overlap(ca, cb) if isinstance(ca, Estimate) and isinstance(cb, Estimate) else None
        (unknown if o is None else overlapping if o else []).append(f"{a} / {b}")
    lines.append("neighbouring pairs whose 95% intervals overlap: " + (", ".join(overlapping) or "none"))
    if unknown:
        lines.append("no interval (one seed) for: " + ", ".join(unknown))
    return lines


def paired_seed_tests(per_variant: dict[str, dict[int, dict]], split: str = ORDER_SPLIT,
                      metric: str = "AOE") -> tuple[list[str], list[dict]]:
    """The ordering's neighbours compared seed by seed: every method trains on the same seeds, so the
    per-seed differences are paired; a two-sided paired t-test (SciPy) on those. Lines and records."""
    from scipy import stats

    label_key = {v.label: v.key for v in plan_lib.TABLE1}
    names = [n for n in plan_lib.ORDERING if label_key.get(n) in per_variant]
    lines, records = [], []
    for a, b in zip(names, names[1:]):
        va, vb = per_variant[label_key[a]], per_variant[label_key[b]]
        seeds = sorted(s for s in va if s in vb and split in va[s] and split in vb[s])
        x = [va[s][split].get(metric, math.nan) for s in seeds]
        y = [vb[s][split].get(metric, math.nan) for s in seeds]
        pairs = [(u, w) for u, w in zip(x, y) if math.isfinite(u) and math.isfinite(w)]
        record = {"a": a, "b": b, "split": split, "metric": metric, "seeds": len(pairs)}
        if len(pairs) < 2:
            lines.append(f"{a} vs {b} on {split} {metric}: {len(pairs)} shared seed(s), no paired test")
        else:
            diff = [u - w for u, w in pairs]
            p = float(stats.ttest_rel([u for u, _ in pairs], [w for _, w in pairs]).pvalue) if any(diff) else 1.0
            record |= {"mean_difference": sum(diff) / len(diff), "paired_t_p": p}
            lines.append(f"{a} vs {b} on {split} {metric}: mean difference {record['mean_difference']:+.2f} over "
                         f"{len(pairs)} shared seeds, paired t-test p = {p:.3g}")
        records.append(record)
    return lines, records


def _write_table(out_dir: Path, name: str, table: tables.Table) -> list[Path]:
    rendered = {out_dir / f"{name}.{ext}": render(table)
                for ext, render in (("md", tables.to_markdown), ("csv", tables.to_csv), ("tex", tables.to_latex))}
    for path, text in rendered.items():
        atomic.write_text(path, text)
    return list(rendered)


def captions(plan: Plan) -> dict[str, str]:
    from urbannav_jax.evaluation import rescore

    e = plan.base.eval
    seeds = f" Mean ± 95% Student-t interval over {plan.seeds} seed(s), {plan.steps:,} steps each."
    return {"table1": rescore.caption(e.mode, e.official_batch_size, published=False) + seeds
            + f" {plan_lib.CONSTANT_VELOCITY}: deterministic, scored once.",
            "table3": rescore.caption(e.mode, e.official_batch_size, published=False, what="Test-unseen") + seeds}


def constant_velocity_rows(plan: Plan) -> dict:
    from urbannav_jax.evaluation import baselines, rescore, scoring

    res = baselines.baseline_results(plan.base, "constant_velocity", scoring.open_eval_stores(plan.base))
    return rescore.table_rows({plan_lib.CONSTANT_VELOCITY: res}, plan.base.eval.mode)[plan_lib.CONSTANT_VELOCITY]


def write_report(plan: Plan, jobs: list[Job], parts: tuple[str, ...], results: dict[str, dict],
                 episodes: int) -> list[Path]:
    """Tables, ordering, scaling, closed loop: every output but benchmark.md. Returns the paths."""
    from urbannav_jax.benchmark import closed_loop, figures, scaling

    per_variant = seed_metrics(jobs, results, plan.base.eval.mode)
    cap = captions(plan)
    written: list[Path] = []
    out = plan.out / TABLES_DIR
    sections: dict[str, Any] = {}
    if not figures.available() and ({"table1", "table3"} & set(parts)):
        sections["figures_note"] = "no table figures: matplotlib is not installed (pip install -e '.[plots]')"
        print(f"warning: {sections['figures_note']}", flush=True)
    if "table1" in parts:
        rows = table1_rows(per_variant, constant_velocity_rows(plan))
        t1 = tables.table1(rows, caption=cap["table1"])
        written += _write_table(out, "table1", t1)
        if figures.available():
            written.append(figures.table1_figure(out / figures.TABLE1_FILE, rows))
        sections["table1"] = tables.to_markdown(t1)
        tests, sections["ordering_tests"] = paired_seed_tests(per_variant)
        sections["ordering"] = ordering_lines(rows) + tests
        for line in sections["ordering"]:
            print(line, flush=True)
        print("\n" + sections["table1"], flush=True)
    if "table3" in parts:
        rows3 = table3_rows(per_variant)
        t3 = tables.table3(rows3, caption=cap["table3"])
        written += _write_table(out, "table3", t3)
        if figures.available() and rows3:
            written.append(figures.table3_figure(out / figures.TABLE3_FILE, rows3))
        sections["table3"] = tables.to_markdown(t3)
        print(sections["table3"], flush=True)
    if "scaling" in parts:
        records = scaling.records(plan, jobs, results, plan.base.eval.mode)
        paths, note = scaling.write(plan.out, records, plan.seeds)
        written += paths
        sections["scaling"] = {"paths": [str(p) for p in paths], "note": note,
                               "table": scaling.markdown(records)}
    if "closed_loop" in parts and episodes > 0:
        cl = closed_loop.run(plan, jobs, episodes)
        written += cl["paths"]
        sections["closed_loop"] = {k: v for k, v in cl.items() if k != "paths"}
    # benchmark.md keeps what earlier invocations reported of the parts this one did not run (--only)
    path = plan.out / SECTIONS_FILE
    try:
        earlier = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        earlier = {}
    atomic.write_text(path, json.dumps({**earlier, **sections}, indent=2, default=str) + "\n")
    return written


def write_markdown(plan: Plan, parts: tuple[str, ...], summary: dict) -> Path:
    """``OUT/benchmark.md``: every table, the figure, the plan, wall times and the machine."""
    sections = json.loads((plan.out / SECTIONS_FILE).read_text(encoding="utf-8"))
    m = summary["machine"]
    lines = ["# UrbanNav benchmark", "",
             f"Plan: `{plan.out / plan_lib.PLAN_FILE}`: config `{plan.config_path or '(defaults)'}`, overrides "
             f"`{' '.join(plan.overrides) or '(none)'}`, {plan.steps:,} steps per job, {plan.seeds} seed(s), "
             f"baselines at {plan.baseline_size} sizes, metrics in `{plan.base.eval.mode}` mode.", ""]
    if "table1" in sections:
        lines += ["## Table 1", "", sections["table1"], *[f"- {x}" for x in sections["ordering"]], ""]
        if (plan.out / TABLES_DIR / "table1.png").is_file():
            lines += [f"![Table 1]({TABLES_DIR}/table1.png)", ""]
    if "table3" in sections:
        lines += ["## Table 3 (ablation, test unseen)", "", sections["table3"], ""]
        if (plan.out / TABLES_DIR / "table3.png").is_file():
            lines += [f"![Table 3]({TABLES_DIR}/table3.png)", ""]
    if sections.get("figures_note"):
        lines += [sections["figures_note"], ""]
    if "scaling" in sections:
        s = sections["scaling"]
        lines += ["## Data scaling", "", s["table"], "",
                  "Files: " + ", ".join(f"`{p}`" for p in s["paths"]) + (f". {s['note']}" if s["note"] else ""), ""]
    if "closed_loop" in sections:
        c = sections["closed_loop"]
        lines += ["## Closed loop (seed 0 of each method)", "", c["note"], ""]
        for text in c["tables"]:
            lines += [text, ""]
        if (plan.out / "closed_loop" / "success.png").is_file():
            lines += ["![Closed-loop success](closed_loop/success.png)", ""]
    lines += ["## Wall time", ""]
    for inv in summary["invocations"]:
        lines.append(f"- invocation {inv['started_utc']}: {inv.get('wall_s', 0):.0f} s, {inv.get('stopped', '?')}, "
                     f"{len(inv.get('trained', []))} job(s) trained")
    lines += ["", "| job | how (last run) | training wall s (all runs) | last run s |", "|---|---|---:|---:|"]
    for job_id, r in summary["jobs"].items():
        lines.append(f"| {job_id} | {r.get('how', r.get('status', ''))} | {r.get('train_wall_s', 0):.0f} | "
                     f"{r.get('last_wall_s', 0):.0f} |")
    lines += ["", f"Machine: {m['cpu_count']} CPUs (`os.cpu_count()`), {m['platform']}, Python {m['python']}.", ""]
    return atomic.write_text(plan.out / BENCHMARK_MD, "\n".join(lines))
