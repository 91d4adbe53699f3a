"""Table 1 / Table 3 formatters: values survive a CSV round trip, layouts match the paper's."""

import csv
import io
import math
import re
import subprocess
import sys

import pytest

from urbannav_jax import tables
from urbannav_jax.tables import table1, table3, to_csv, to_latex, to_markdown, write_tables

OURS = {
    "AOE": 9.123,
    "MAOE": 15.0,
    "ADE": 0.876,
    "MADE": 1.6649,
    "WF": 3.0,  # extra keys are ignored
}
TABLE1_ROWS = {
    "UrbanNav (ours)": {"test_seen": OURS, "test_unseen": {**OURS, "ADE": math.nan}},
    "Const. velocity & co": {"test_unseen": {"AOE": 30.0, "MAOE": 45.5, "ADE": 2.0}},  # seen missing
}
TABLE3_ROWS = {
    "no FiLM, no hall.": {"film": False, "hallucination": False, "metrics": {**OURS, "AOE": 12.0}},
    "full": {"film": True, "hallucination": True, "metrics": OURS},
}


def _csv_rows(text: str) -> list[dict[str, str]]:
    return list(csv.DictReader(io.StringIO(text)))


def test_table1_csv_round_trip():
    rows = _csv_rows(to_csv(table1(TABLE1_ROWS)))
    splits = ("test_seen", "test_unseen")
    assert list(rows[0]) == ["method"] + [f"{s}_{m}" for s in splits for m in tables.METRICS]
    ours, cv = rows
    assert ours["method"] == "UrbanNav (ours)"
    assert ours["test_seen_AOE"] == "9.12" and ours["test_seen_MADE"] == "1.66"
    assert ours["test_unseen_ADE"] == ""  # NaN -> gap
    assert cv["test_seen_AOE"] == "" and cv["test_unseen_MAOE"] == "45.50" and cv["test_unseen_MADE"] == ""


def test_table1_markdown_header_layout():
    lines = to_markdown(table1(TABLE1_ROWS)).splitlines()
    assert lines[0] == (
        "| Method | Test Seen AOE | Test Seen MAOE | Test Seen ADE | Test Seen MADE "
        "| Test Unseen AOE | Test Unseen MAOE | Test Unseen ADE | Test Unseen MADE |"
    )
    assert lines[1] == "| :--- |" + " ---: |" * 8
    assert lines[2].startswith("| UrbanNav (ours) | 9.12 | 15.00 | 0.88 | 1.66 | 9.12 | 15.00 | – |")
    assert len(lines) == 2 + len(TABLE1_ROWS)


def _latex_rows(tex: str) -> list[str]:
    return [ln for ln in tex.splitlines() if ln.endswith(r"\\")]


def test_table1_latex_is_tabular_shaped():
    tex = to_latex(table1(TABLE1_ROWS))
    lines = tex.splitlines()
    assert lines[0] == r"\begin{tabular}{lcccccccc}" and lines[-1] == r"\end{tabular}"
    group, header, *body = _latex_rows(tex)
    assert group == r" & \multicolumn{4}{c}{Test Seen} & \multicolumn{4}{c}{Test Unseen} \\"
    assert r"\cline{2-5} \cline{6-9}" in lines
    for row in [header, *body]:
        assert row.count(" & ") == 8
    assert body[1].startswith(r"Const. velocity \& co & -- & -- & -- & -- & 30.00 & 45.50 & 2.00 & --")
    assert tex.count(r"\begin{") == tex.count(r"\end{")


def test_published_anchors_only_when_asked_and_labelled():
    assert "published" not in to_csv(table1(TABLE1_ROWS))
    rows = _csv_rows(to_csv(table1(TABLE1_ROWS, include_published=True)))
    published = {r["method"]: r for r in rows if r["method"].endswith(tables.PUBLISHED_SUFFIX)}
    assert set(published) == {m + " (published)" for m in ("NoMaD + CLIP", "ViNT + CLIP", "LeLaN", "UrbanNav")}
    urbannav = published["UrbanNav (published)"]
    assert [urbannav[f"test_unseen_{m}"] for m in tables.METRICS] == ["9.22", "14.99", "0.88", "1.67"]
    assert [published["NoMaD + CLIP (published)"][f"test_seen_{m}"] for m in tables.METRICS] == [
        "22.85", "39.10", "3.61", "6.89"
    ]
    # measured rows first, then a rule, then the references
    tex = to_latex(table1(TABLE1_ROWS, include_published=True)).splitlines()
    first_ref = next(i for i, ln in enumerate(tex) if "(published)" in ln)
    assert tex[first_ref - 1] == r"\hline" and "Const. velocity" in tex[first_ref - 2]


def test_table3_layout_and_checkmarks():
    t = table3(TABLE3_ROWS, include_published=True)
    rows = _csv_rows(to_csv(t))
    assert list(rows[0]) == ["variant", "film", "hallucination", "AOE", "MAOE", "ADE", "MADE"]
    assert (rows[0]["film"], rows[0]["hallucination"], rows[0]["AOE"]) == ("0", "0", "12.00")
    hall = next(r for r in rows if r["variant"] == "Hallucination only (published)")
    assert (hall["film"], hall["hallucination"], hall["AOE"], hall["MADE"]) == ("0", "1", "11.35", "1.94")
    md = to_markdown(t).splitlines()
    assert md[0] == (
        "| Variant | FiLM | Hallucination "
        "| Test Unseen AOE | Test Unseen MAOE | Test Unseen ADE | Test Unseen MADE |"
    )
    assert md[3].startswith("| full | ✓ | ✓ | 9.12 |")
    tex = to_latex(t)
    group, header, *body = _latex_rows(tex)
    assert group == r" &  &  & \multicolumn{4}{c}{Test Unseen} \\"
    assert header == r"Variant & FiLM & Hallucination & AOE & MAOE & ADE & MADE \\"
    assert body[0].startswith(r"no FiLM, no hall. & $\times$ & $\times$ & 12.00")
    assert body[1].startswith(r"full & $\checkmark$ & $\checkmark$")


@pytest.mark.parametrize(
    "call, match",
    [
        (lambda: table1({"m": {"unseen": OURS}}), "split"),
        (lambda: table1({"m": {"test_seen": {"AOE": "9.1"}}}), r"table1\['m'\]\['test_seen'\]\['AOE'\]"),
        (lambda: table1({"m": {"test_seen": [1, 2]}}), "expected a metrics mapping"),
        (lambda: table3({"v": {"film": 1, "hallucination": True, "metrics": OURS}}), r"\['film'\]"),
        (lambda: table3({"v": {"film": True, "hallucination": False}}), "no 'metrics'"),
    ],
)
def test_bad_rows_raise_naming_the_field(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_write_tables_atomic_and_complete(tmp_path):
    out = tmp_path / "results" / "tables"
    paths = write_tables(out, TABLE1_ROWS, TABLE3_ROWS, include_published=True)
    assert sorted(p.name for p in paths) == sorted(f"table{n}.{e}" for n in (1, 3) for e in ("md", "csv", "tex"))
    assert sorted(p.name for p in out.iterdir()) == sorted(p.name for p in paths)  # no temp files left
    assert (out / "table1.csv").read_text() == to_csv(table1(TABLE1_ROWS, include_published=True))
    assert re.search(r"9\.22 & 14\.99 & 0\.88 & 1\.67", (out / "table3.tex").read_text())
    # rewriting replaces in place; bad input writes nothing
    write_tables(out, {"only": {"test_seen": OURS}})
    assert "only" in (out / "table1.md").read_text()
    before = (out / "table1.md").read_text()
    with pytest.raises(ValueError):
        write_tables(out, {"m": {"test_seen": OURS}}, {"v": {"film": "yes"}})
    assert (out / "table1.md").read_text() == before
    assert len(list(out.iterdir())) == 6


def test_tables_imports_stdlib_only():
    code = "import sys, urbannav_jax.tables; print([m for m in sys.modules if m.split('.')[0] in ('numpy', 'jax')])"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_caption_under_markdown_and_in_a_latex_float_not_in_csv():
    t = table1(TABLE1_ROWS, include_published=True, caption="Measured rows: official metrics (5% off)")
    md = to_markdown(t).splitlines()
    assert md[-2:] == ["", "Measured rows: official metrics (5% off)"]
    tex = to_latex(t).splitlines()
    assert tex[:3] == [r"\begin{table}[t]", r"\centering", r"\begin{tabular}{lcccccccc}"]
    assert tex[-2:] == [r"\caption{Measured rows: official metrics (5\% off)}", r"\end{table}"]
    assert "Measured" not in to_csv(t)
    assert to_latex(table1(TABLE1_ROWS)).splitlines()[0] == r"\begin{tabular}{lcccccccc}"  # no caption, no float


def test_write_tables_passes_captions(tmp_path):
    write_tables(tmp_path, TABLE1_ROWS, TABLE3_ROWS, captions={"table1": "one", "table3": "three"})
    assert (tmp_path / "table1.md").read_text().endswith("\none\n")
    assert r"\caption{three}" in (tmp_path / "table3.tex").read_text()
