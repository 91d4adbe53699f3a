"""Reviewing the VLM's labels by eye: static HTML pages, and the decisions applied back to label.json.

``urbannav review DATA_DIR --out HTML_DIR`` writes ``index.html`` and one page a labelled trajectory:
every goal frame with its landmark boxes drawn over it (SVG), each instruction with its distance and
accept / reject buttons, and the bird's-eye path from ``traj_data.txt`` (inline SVG, the goals
marked). Frames are linked by relative path, not copied. "Save decisions" downloads
``decisions-<id>.json`` (a Blob); nothing is sent anywhere. Only rejections change anything.

``urbannav apply-review DATA_DIR DECISIONS.json...`` drops the rejected entries (and goals left with
none) from the labels, atomically per file. Each decision names its trajectory, goal, entry index and
the instruction text; a decision for an unknown trajectory, goal or entry, or whose text no longer
matches the label (relabelled since the page was made), is a one-line error before anything is
written. Decisions file (``DECISIONS_SCHEMA``)::

    {"schema": "urbannav-review/1", "decisions": [
        {"traj": "walk_0000", "goal": "0019", "index": 0, "prompt": "...", "decision": "reject"}, ...]}

Opening a page with ``#selftest`` accepts the first instruction, rejects the second, and writes the
resulting decisions into ``<pre id="selftest">``: the hook a headless-browser test reads.
"""

from __future__ import annotations

import html
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from urbannav_jax import atomic
from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.official.layout import (
    DEFAULT_POSE_STRIDE,
    LABELS,
    TRAJ_DATA,
    frame_name,
    list_trajectory_ids,
    parse_traj_data,
)

DECISIONS_SCHEMA = "urbannav-review/1"
REVIEW_SCHEMA = "urbannav-review-pages/1"
DECISIONS = ("accept", "reject")


class ReviewError(UserError, ValueError):
    """A review input that does not fit: a missing folder, a decisions file naming what is not there."""


@dataclass(frozen=True)
class Decision:
    traj: str
    goal: str  # the label key, 4 digits
    index: int  # position in label[goal]
    prompt: str
    decision: str  # accept | reject
    source: str = "decisions"  # the file it came from, for errors


def _labels(data_dir: Path, traj_id: str) -> dict[str, list[dict]]:
    path = data_dir / traj_id / LABELS
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReviewError(f"{path}: no label.json (annotate the trajectory first)") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ReviewError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or not all(isinstance(v, list) and k.isdigit() for k, v in data.items()):
        raise ReviewError(f"{path}: expected an object of goal frame (digits) -> list of entries")
    return data


# ----------------------------------------------------------------------------- pages


def _path_svg(data_dir: Path, traj_id: str, goals: Sequence[int]) -> str:
    """Bird's-eye view (world x right, z up the page) of the 1 Hz poses, goals as dots."""
    table, _ = parse_traj_data(data_dir / traj_id / TRAJ_DATA, traj_id)
    if table is None:
        return "<p>(no readable traj_data.txt)</p>"
    xz = table.poses[::DEFAULT_POSE_STRIDE][:, [0, 2]]
    finite = np.isfinite(xz).all(axis=1)
    if finite.sum() < 2:
        return "<p>(fewer than two valid poses)</p>"
    lo, hi = xz[finite].min(axis=0), xz[finite].max(axis=0)
    span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-6))
    size, pad = 300.0, 12.0

    def point(i: int) -> tuple[float, float]:
        x, z = (xz[i] - lo) / span * (size - 2 * pad) + pad
        return round(float(x), 1), round(float(size - z), 1)

    points = " ".join("{},{}".format(*point(i)) for i in range(len(xz)) if finite[i])
    dots = "".join(f'<circle class="goal" data-goal="{g:04d}" cx="{point(g)[0]}" cy="{point(g)[1]}" r="4">'
                   f"<title>goal {g:04d}</title></circle>" for g in goals if g < len(xz) and finite[g])
    sx, sy = point(int(np.argmax(finite)))
    start = f'<circle cx="{sx}" cy="{sy}" r="5" fill="green"><title>start</title></circle>'
    return (f'<svg id="path" viewBox="0 0 {size:.0f} {size:.0f}" width="{size:.0f}" height="{size:.0f}">'
            f'<rect width="100%" height="100%" fill="#f4f4f4"/><polyline points="{points}" fill="none" '
            f'stroke="#333" stroke-width="2"/>{start}{dots}</svg>')


def _frame_size(path: Path) -> tuple[int, int]:
    """(w, h) of a frame from its JPEG header; the release's 640x360 when unreadable (the page still shows)."""
    from urbannav_jax.curate.annotate import jpeg_header_size

    try:
        hw = jpeg_header_size(path.read_bytes())
    except OSError:
        hw = None
    return (hw[1], hw[0]) if hw else (640, 360)


_SCRIPT = """
const TRAJ = document.body.dataset.traj;
function decide(button) {
  const entry = button.closest('.entry');
  entry.dataset.decision = button.dataset.decision;
  entry.querySelectorAll('button').forEach(b => b.classList.toggle('on', b === button));
  document.querySelectorAll('rect.box[data-entry="' + entry.id + '"]').forEach(r =>
      r.classList.toggle('rejected', entry.dataset.decision === 'reject'));
}
function decisions() {
  const out = [];
  document.querySelectorAll('.entry[data-decision]').forEach(e => out.push({traj: TRAJ, goal: e.dataset.goal,
      index: Number(e.dataset.index), prompt: e.querySelector('.prompt').textContent,
      decision: e.dataset.decision}));
  return {schema: 'urbannav-review/1', decisions: out};
}
function save() {
  const blob = new Blob([JSON.stringify(decisions(), null, 1)], {type: 'application/json'});
  const a = document.createElement('a');
  a.href = URL.createObjectURL(blob);
  a.download = 'decisions-' + TRAJ + '.json';
  document.body.appendChild(a);
  a.click();
  a.remove();
}
document.querySelectorAll('.entry button').forEach(b => b.addEventListener('click', () => decide(b)));
document.getElementById('save').addEventListener('click', save);
if (location.hash === '#selftest') {
  const entries = document.querySelectorAll('.entry');
  if (entries[0]) entries[0].querySelector('button[data-decision=accept]').click();
  if (entries[1]) entries[1].querySelector('button[data-decision=reject]').click();
  const pre = document.createElement('pre');
  pre.id = 'selftest';
  pre.textContent = JSON.stringify(decisions());
  document.body.appendChild(pre);
}
"""

_STYLE = """
body { font-family: sans-serif; margin: 1em; } .goal-block { display: flex; gap: 1em; margin: 1em 0;
border-top: 1px solid #ccc; padding-top: 1em; } .frame { position: relative; } .frame svg { position: absolute;
left: 0; top: 0; } rect.box { fill: none; stroke: #ff0; stroke-width: 2; } rect.box.rejected { stroke: #f00;
stroke-dasharray: 4 3; } .entry { margin-bottom: .8em; } .entry button.on[data-decision=accept] {
background: #8d8; } .entry button.on[data-decision=reject] { background: #e88; } circle.goal { fill: #d33; }
#save { font-size: 1.1em; margin: .5em 0; }
"""


def trajectory_page(data_dir: Path, traj_id: str, html_dir: Path) -> str:
    labels = _labels(data_dir, traj_id)
    goals = sorted(labels, key=int)
    blocks = []
    for goal in goals:
        frame = data_dir / traj_id / f"{goal}.jpg"
        if not frame.is_file():
            frame = data_dir / traj_id / frame_name(int(goal))
        w, h = _frame_size(frame)
        src = html.escape(Path(os.path.relpath(frame, html_dir)).as_posix(), quote=True)
        boxes, entries = [], []
        for i, entry in enumerate(labels[goal]):
            eid = f"e{goal}-{i}"
            x1, y1, x2, y2 = (float(v) for v in entry.get("bbox", (0, 0, 0, 0)))
            boxes.append(f'<rect class="box" data-entry="{eid}" x="{x1}" y="{y1}" width="{x2 - x1}" '
                         f'height="{y2 - y1}"><title>{i}</title></rect>')
            entries.append(f'<div class="entry" id="{eid}" data-goal="{goal}" data-index="{i}">'
                           f'<div class="prompt">{html.escape(str(entry.get("prompt", "")))}</div>'
                           f'<small>entry {i}, distance {float(entry.get("distance", float("nan"))):.1f} m, '
                           f'box [{x1:.0f}, {y1:.0f}, {x2:.0f}, {y2:.0f}]</small><br>'
                           '<button data-decision="accept">accept</button>'
                           '<button data-decision="reject">reject</button></div>')
        blocks.append(f'<div class="goal-block" id="goal-{goal}"><div class="frame"><img src="{src}" width="{w}" '
                      f'height="{h}" alt="frame {goal}"><svg viewBox="0 0 {w} {h}" width="{w}" height="{h}">'
                      f'{"".join(boxes)}</svg></div><div><h3>goal {goal}</h3>{"".join(entries)}</div></div>')
    n = sum(len(v) for v in labels.values())
    title = html.escape(traj_id)
    path_svg = _path_svg(data_dir, traj_id, [int(g) for g in goals])
    return (f'<!DOCTYPE html><html><head><meta charset="utf-8"><title>review {title}</title>'
            f'<style>{_STYLE}</style></head><body data-traj="{title}"><p><a href="index.html">index</a></p>'
            f"<h1>{title}</h1><p>{n} instructions at {len(goals)} goals. Undecided entries are kept.</p>"
            f'<p><button id="save">save decisions</button></p><div>{path_svg}</div>'
            f'{"".join(blocks)}<script>{_SCRIPT}</script></body></html>')


REVIEW_MARKER = "review.json"  # what marks a folder as a review's own: only such a folder is replaced


def is_review(html_dir: Path) -> bool:
    try:
        return json.loads((html_dir / REVIEW_MARKER).read_text(encoding="utf-8")).get("schema") == REVIEW_SCHEMA
    except (OSError, ValueError, AttributeError):
        return False


def write_review(data_dir: str | Path, html_dir: str | Path, traj_ids: Sequence[str] | None = None) -> list[Path]:
    """One page a trajectory with a label.json (or ``traj_ids``), and ``index.html``; returns the pages.

    ``html_dir`` is new, empty or an earlier review; the pages are made in a staging folder that
    replaces it at the end, so a trajectory that fails midway leaves an earlier review whole.
    """
    data_dir, html_dir = Path(data_dir), Path(html_dir)
    if not data_dir.is_dir():
        raise ReviewError(f"{data_dir}: data folder is not a directory")
    atomic.check_replaceable_dir(html_dir, is_review, what="a review", option="--out", error=ReviewError)
    ids = list(traj_ids) if traj_ids is not None else [
        t for t in list_trajectory_ids(data_dir) if (data_dir / t / LABELS).is_file()]
    rows, names = [], []
    with atomic.replacing_dir(html_dir) as staging:
        for traj_id in ids:
            # links are made relative to html_dir, where the pages end up, not to the staging folder
            page = atomic.write_text(staging / f"{traj_id}.html", trajectory_page(data_dir, traj_id, html_dir))
            names.append(page.name)
            labels = _labels(data_dir, traj_id)
            rows.append(f'<tr><td><a href="{html.escape(page.name, quote=True)}">{html.escape(traj_id)}</a></td>'
                        f"<td>{len(labels)}</td><td>{sum(len(v) for v in labels.values())}</td></tr>")
        atomic.write_text(staging / "index.html",
                          '<!DOCTYPE html><html><head><meta charset="utf-8"><title>review</title></head><body>'
                          f"<h1>Review: {html.escape(str(data_dir))}</h1><p>{len(ids)} trajectories. Save each "
                          "page's decisions, then run <code>urbannav apply-review DATA_DIR decisions-*.json</code>."
                          "</p><table><tr><th>trajectory</th><th>goals</th><th>instructions</th></tr>"
                          f'{"".join(rows)}</table></body></html>')
        atomic.write_text(staging / REVIEW_MARKER, json.dumps({"schema": REVIEW_SCHEMA, "data_dir": str(data_dir),
                                                               "trajectories": ids}, indent=1))
    return [html_dir / name for name in names]


# ----------------------------------------------------------------------------- apply


def read_decisions(path: str | Path) -> list[Decision]:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ReviewError(f"{path}: no such decisions file") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ReviewError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(data, dict) or data.get("schema") != DECISIONS_SCHEMA or not isinstance(
            data.get("decisions"), list):
        raise ReviewError(f"{path}: expected {{\"schema\": \"{DECISIONS_SCHEMA}\", \"decisions\": [...]}}")
    out = []
    for i, d in enumerate(data["decisions"]):
        ok = (isinstance(d, dict) and isinstance(d.get("traj"), str) and isinstance(d.get("goal"), str)
              and isinstance(d.get("index"), int) and not isinstance(d.get("index"), bool)
              and isinstance(d.get("prompt"), str) and d.get("decision") in DECISIONS)
        if not ok:
            raise ReviewError(f"{path}: decisions[{i}]: expected traj, goal (str), index (int), prompt (str) "
                              f"and decision ({' or '.join(DECISIONS)}), got {json.dumps(d)[:120]}")
        out.append(Decision(d["traj"], d["goal"], d["index"], d["prompt"], d["decision"], str(path)))
    return out


def apply_decisions(data_dir: str | Path, decisions: Sequence[Decision]) -> dict[str, int]:
    """Drop the rejected entries; returns entries removed per trajectory. Checks everything first.

    Several decisions on one entry (a page saved twice, files given in order): the last one counts.
    """
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise ReviewError(f"{data_dir}: data folder is not a directory")
    labels: dict[str, dict[str, list[dict]]] = {}
    for d in decisions:
        where = d.source
        if d.traj not in labels:
            if not (data_dir / d.traj).is_dir():
                raise ReviewError(f"{where}: trajectory {d.traj!r} is not in {data_dir}")
            labels[d.traj] = _labels(data_dir, d.traj)
        goal = labels[d.traj].get(d.goal)
        if goal is None:
            raise ReviewError(f"{where}: {d.traj} has no goal {d.goal!r} in its label.json")
        if not 0 <= d.index < len(goal):
            raise ReviewError(f"{where}: {d.traj} goal {d.goal} has no entry {d.index} ({len(goal)} entries)")
        if goal[d.index].get("prompt") != d.prompt:
            raise ReviewError(f"{where}: {d.traj} goal {d.goal} entry {d.index} reads {goal[d.index].get('prompt')!r}, "
                              f"not the reviewed {d.prompt!r} (relabelled since review? make the pages again)")
    last = {(d.traj, d.goal, d.index): d.decision for d in decisions}
    rejected: dict[str, set[tuple[str, int]]] = {}
    for (traj, goal, index), decision in last.items():
        if decision == "reject":
            rejected.setdefault(traj, set()).add((goal, index))
    removed = {}
    for traj_id, drop in rejected.items():
        kept = {goal: [e for i, e in enumerate(entries) if (goal, i) not in drop]
                for goal, entries in labels[traj_id].items()}
        atomic.write_text(data_dir / traj_id / LABELS, json.dumps({g: v for g, v in kept.items() if v}, indent=1))
        removed[traj_id] = len(drop)
    return removed


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="urbannav review",
                       description="Static HTML pages to accept / reject the VLM's instructions.")
    p.add_argument("data_dir", type=Path)
    p.add_argument("--out", type=Path, required=True, help="folder for index.html and one page a trajectory")
    p.add_argument("--ids", type=Path, default=None, help="a text file of trajectory ids (default: all labelled)")
    args = p.parse_args(argv)
    ids = None
    if args.ids is not None:
        if not args.ids.is_file():
            raise ReviewError(f"{args.ids}: no such id list")
        try:
            text = args.ids.read_text(encoding="utf-8")
        except UnicodeDecodeError as e:
            raise ReviewError(f"{args.ids}: id list is not UTF-8 text ({e.reason} at byte {e.start})") from None
        ids = [line.strip() for line in text.splitlines() if line.strip()]
    pages = write_review(args.data_dir, args.out, ids)
    print(f"{len(pages)} pages: open {args.out / 'index.html'}")
    return 0


def apply_main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="urbannav apply-review",
                       description="Drop the instructions rejected in review from label.json.")
    p.add_argument("data_dir", type=Path)
    p.add_argument("decisions", type=Path, nargs="+", help="decisions-*.json files saved from the review pages")
    args = p.parse_args(argv)
    decisions = [d for path in args.decisions for d in read_decisions(path)]
    removed = apply_decisions(args.data_dir, decisions)
    print(f"{len(decisions)} decisions: removed {sum(removed.values())} entries from {len(removed)} trajectories")
    return 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main, sys.argv[1:])
