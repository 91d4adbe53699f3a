"""The paper's benchmark tables as Markdown, CSV and LaTeX. Standard library only (no NumPy).

Table 1: methods x {Test Seen, Test Unseen} x {AOE, MAOE, ADE, MADE}.
Table 3 (ablation, test-unseen): variants with FiLM / Hallucination checkmark columns.

Inputs are the ``dict[str, float]`` that :func:`urbannav_jax.metrics.trajectory_metrics` returns;
only AOE, MAOE, ADE and MADE are read, a missing or NaN value prints as a gap ("–" in Markdown,
"--" in LaTeX, empty in CSV). Numbers have 2 decimals. With ``include_published=True`` the
published anchors (docs/REFERENCE.md, 'Published numbers') follow the measured rows, each method
named "<name> (published)"; a ``caption`` (the metric mode, what the anchors are) goes under the
Markdown and into a LaTeX ``table`` float.
The LaTeX needs ``\\usepackage{amssymb}`` for ``\\checkmark`` (Table 3 only).

A metric may also be an :class:`Estimate` (a mean over seeds and the half-width of its 95%
interval): Markdown "8.88 ± 0.12", LaTeX "$8.88 \\pm 0.12$", and in the CSV two columns, the
mean under the metric's key and the half-width under ``<key>_ci95`` (only for a column that
holds an Estimate, so a table of plain floats is unchanged). A NaN half-width (one seed) is a gap.
"""

from __future__ import annotations

import csv
import io
import math
import numbers
import os
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from urbannav_jax import atomic

METRICS = ("AOE", "MAOE", "ADE", "MADE")
SPLITS = {"test_seen": "Test Seen", "test_unseen": "Test Unseen"}
PUBLISHED_SUFFIX = " (published)"


def _m(aoe: float, maoe: float, ade: float, made: float) -> dict[str, float]:
    return dict(zip(METRICS, (aoe, maoe, ade, made)))


# UrbanNav paper (AAAI 2026, arXiv 2512.09607), Tables 1 and 3 (docs/REFERENCE.md, 'Published numbers').
PUBLISHED_TABLE1: dict[str, dict[str, dict[str, float]]] = {
    "NoMaD + CLIP": {"test_seen": _m(22.85, 39.10, 3.61, 6.89), "test_unseen": _m(22.77, 39.12, 3.65, 6.96)},
    "ViNT + CLIP": {"test_seen": _m(13.37, 19.58, 1.32, 2.37), "test_unseen": _m(13.69, 20.08, 1.39, 2.50)},
    "LeLaN": {"test_seen": _m(10.14, 16.25, 0.93, 1.77), "test_unseen": _m(10.36, 16.49, 0.98, 1.84)},
    "UrbanNav": {"test_seen": _m(8.88, 14.62, 0.83, 1.57), "test_unseen": _m(9.22, 14.99, 0.88, 1.67)},
}
PUBLISHED_TABLE3: dict[str, dict] = {
    "Hallucination only": {"film": False, "hallucination": True, "metrics": _m(11.35, 17.54, 1.07, 1.94)},
    "FiLM only": {"film": True, "hallucination": False, "metrics": _m(9.56, 15.51, 0.92, 1.71)},
    "UrbanNav": {"film": True, "hallucination": True, "metrics": PUBLISHED_TABLE1["UrbanNav"]["test_unseen"]},
}


@dataclass(frozen=True)
class Estimate:
    """A metric over seeds: the mean and the half-width of its 95% interval (NaN: no interval)."""

    mean: float
    half_width: float


CI_SUFFIX = "_ci95"  # CSV column of an Estimate's half-width
Cell = str | float | bool | Estimate | None  # str: a name; float: a metric (None/NaN = gap); bool: a checkmark


@dataclass(frozen=True)
class Column:
    key: str  # CSV header
    label: str  # Markdown / LaTeX header
    group: str = ""  # spanning header over consecutive columns (LaTeX); prefixes the Markdown label


@dataclass(frozen=True)
class Table:
    columns: tuple[Column, ...]
    rows: tuple[tuple[Cell, ...], ...]  # measured
    reference_rows: tuple[tuple[Cell, ...], ...] = ()  # published, set apart in LaTeX by a rule
    caption: str = ""  # what the numbers are (metric mode, published anchors); not in the CSV


# ----------------------------------------------------------------------------- building


def _metric_cells(metrics: Mapping[str, float], where: str) -> tuple[float | Estimate | None, ...]:
    if not isinstance(metrics, Mapping):
        raise ValueError(f"tables: {where} is {type(metrics).__name__}, expected a metrics mapping")
    cells: list[float | Estimate | None] = []
    for key in METRICS:
        v = metrics.get(key)
        if isinstance(v, Estimate):
            cells.append(None if math.isnan(v.mean) else v)
            continue
        if v is not None and (isinstance(v, bool) or not isinstance(v, numbers.Real)):
            raise ValueError(f"tables: {where}[{key!r}] = {v!r}, expected a number")
        cells.append(None if v is None or math.isnan(v) else float(v))
    return tuple(cells)


def table1(rows: Mapping[str, Mapping[str, Mapping[str, float]]], include_published: bool = False,
           caption: str = "") -> Table:
    """``rows``: method -> {"test_seen" | "test_unseen": metrics dict}; a missing split is a gap."""

    def build(src: Mapping, suffix: str) -> tuple[tuple[Cell, ...], ...]:
        out = []
        for method, splits in src.items():
            unknown = set(splits) - set(SPLITS)
            if unknown:
                raise ValueError(
                    f"tables: table1 row {method!r} has split(s) {sorted(unknown)}, expected {sorted(SPLITS)}"
                )
            cells: list[Cell] = [method + suffix]
            for split in SPLITS:
                cells += _metric_cells(splits.get(split, {}), f"table1[{method!r}][{split!r}]")
            out.append(tuple(cells))
        return tuple(out)

    columns = (Column("method", "Method"),) + tuple(
        Column(f"{split}_{m}", m, group) for split, group in SPLITS.items() for m in METRICS
    )
    reference = build(PUBLISHED_TABLE1, PUBLISHED_SUFFIX) if include_published else ()
    return Table(columns, build(rows, ""), reference, caption)


def table3(rows: Mapping[str, Mapping], include_published: bool = False, caption: str = "") -> Table:
    """``rows``: variant -> {"film": bool, "hallucination": bool, "metrics": test-unseen metrics}."""

    def build(src: Mapping, suffix: str) -> tuple[tuple[Cell, ...], ...]:
        out = []
        for variant, row in src.items():
            for flag in ("film", "hallucination"):
                if not isinstance(row.get(flag), bool):
                    got = row.get(flag)
                    raise ValueError(f"tables: table3[{variant!r}][{flag!r}] = {got!r}, expected a bool")
            if "metrics" not in row:
                raise ValueError(f"tables: table3[{variant!r}] has no 'metrics'")
            metrics = _metric_cells(row["metrics"], f"table3[{variant!r}]['metrics']")
            out.append((variant + suffix, row["film"], row["hallucination"]) + metrics)
        return tuple(out)

    columns = (
        Column("variant", "Variant"),
        Column("film", "FiLM"),
        Column("hallucination", "Hallucination"),
    ) + tuple(Column(m, m, SPLITS["test_unseen"]) for m in METRICS)
    reference = build(PUBLISHED_TABLE3, PUBLISHED_SUFFIX) if include_published else ()
    return Table(columns, build(rows, ""), reference, caption)


# ----------------------------------------------------------------------------- rendering


def _cell(v: Cell, *, gap: str, yes: str, no: str, text=lambda s: s,
          interval: tuple[str, str] = ("{mean} ± {half}", "{mean} ± {gap}")) -> str:
    if isinstance(v, bool):  # before numbers: bool is an int
        return yes if v else no
    if isinstance(v, str):
        return text(v)
    if isinstance(v, Estimate):  # a NaN half-width (one seed) prints as a gap
        fmt = interval[1] if math.isnan(v.half_width) else interval[0]
        return fmt.format(mean=f"{v.mean:.2f}", half=f"{v.half_width:.2f}", gap=gap)
    return gap if v is None else f"{v:.2f}"


def to_markdown(t: Table) -> str:
    def esc(s: str) -> str:
        return s.replace("|", r"\|")

    header = [f"{c.group} {c.label}" if c.group else c.label for c in t.columns]
    align = [":---" if i == 0 else "---:" for i in range(len(t.columns))]
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(align) + " |"]
    for row in t.rows + t.reference_rows:
        lines.append("| " + " | ".join(_cell(v, gap="–", yes="✓", no="✗", text=esc) for v in row) + " |")
    if t.caption:
        lines += ["", t.caption]
    return "\n".join(lines) + "\n"


def to_csv(t: Table) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    rows = t.rows + t.reference_rows
    with_ci = [any(isinstance(r[i], Estimate) for r in rows) for i in range(len(t.columns))]
    w.writerow(k for c, ci in zip(t.columns, with_ci) for k in ((c.key, c.key + CI_SUFFIX) if ci else (c.key,)))

    def cells(v: Cell, ci: bool) -> tuple[str, ...]:
        if not ci:
            return (_cell(v, gap="", yes="1", no="0"),)
        if isinstance(v, Estimate):
            return f"{v.mean:.2f}", "" if math.isnan(v.half_width) else f"{v.half_width:.2f}"
        return _cell(v, gap="", yes="1", no="0"), ""

    for row in rows:
        w.writerow(s for v, ci in zip(row, with_ci) for s in cells(v, ci))
    return buf.getvalue()


_LATEX_SPECIAL = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
    "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
}


def _latex_escape(s: str) -> str:
    return "".join(_LATEX_SPECIAL.get(ch, ch) for ch in s)


def to_latex(t: Table) -> str:
    def line(cells) -> str:
        return " & ".join(cells) + r" \\"

    def body(rows) -> list[str]:
        fmt = dict(gap="--", yes=r"$\checkmark$", no=r"$\times$", text=_latex_escape,
                   interval=("${mean} \\pm {half}$", "${mean} \\pm$ {gap}"))
        return [line(_cell(v, **fmt) for v in row) for row in rows]

    # Runs of consecutive columns sharing a group become one \multicolumn with a \cline under it.
    spans: list[tuple[str, int, int]] = []  # (group, first column 1-based, last)
    for i, c in enumerate(t.columns, start=1):
        if spans and spans[-1][0] == c.group:
            spans[-1] = (c.group, spans[-1][1], i)
        else:
            spans.append((c.group, i, i))
    out = [r"\begin{tabular}{l" + "c" * (len(t.columns) - 1) + "}", r"\hline"]
    if any(g for g, _, _ in spans):
        out.append(line(
            rf"\multicolumn{{{b - a + 1}}}{{c}}{{{_latex_escape(g)}}}" if g else " & ".join([""] * (b - a + 1))
            for g, a, b in spans
        ))
        out.append(" ".join(rf"\cline{{{a}-{b}}}" for g, a, b in spans if g))
    out += [line(_latex_escape(c.label) for c in t.columns), r"\hline"]
    out += body(t.rows)
    if t.reference_rows:
        out += [r"\hline"] + body(t.reference_rows)
    out += [r"\hline", r"\end{tabular}"]
    if t.caption:  # a float only when there is something to caption
        out = [r"\begin{table}[t]", r"\centering", *out, rf"\caption{{{_latex_escape(t.caption)}}}", r"\end{table}"]
    return "\n".join(out) + "\n"


# ----------------------------------------------------------------------------- writing


def write_tables(
    out_dir: str | os.PathLike,
    table1_rows: Mapping[str, Mapping[str, Mapping[str, float]]],
    table3_rows: Mapping[str, Mapping] | None = None,
    include_published: bool = False,
    captions: Mapping[str, str] | None = None,
) -> list[Path]:
    """Write table1.{md,csv,tex} (and table3.* when given) into ``out_dir``; returns the paths.
    ``captions``: {"table1": ..., "table3": ...}, printed under the Markdown and as the LaTeX caption.
    Every table is rendered before the first file is written, so bad input writes nothing."""
    out = Path(out_dir)
    captions = captions or {}
    tables = {"table1": table1(table1_rows, include_published, captions.get("table1", ""))}
    if table3_rows is not None:
        tables["table3"] = table3(table3_rows, include_published, captions.get("table3", ""))
    rendered = {
        out / f"{name}.{ext}": render(t)
        for name, t in tables.items()
        for ext, render in (("md", to_markdown), ("csv", to_csv), ("tex", to_latex))
    }
    for path, text in rendered.items():
        atomic.write_text(path, text)
    return list(rendered)
