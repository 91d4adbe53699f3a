"""``label.json`` of an official-layout trajectory: ``{"<t_g:04d>": [{"prompt": str, "bbox": [x1,
y1, x2, y2], "distance": m}]}``, parsed strictly (every departure is a ``Problem``)."""

from __future__ import annotations

import collections
import json
import math
import re
from pathlib import Path
from typing import Any, NamedTuple

from urbannav_jax.official.problems import Kind, Problem, Severity

LABELS = "label.json"
_LABEL_KEY_RE = re.compile(r"\d{4,}")


class LabelEntry(NamedTuple):
    """One instruction of ``label.json``: reachable at goal frame ``t_g`` (1 Hz index).

    Field order matches ``data.store.Target`` (t_g, instruction, distance, bbox), so
    ``Target(*entry)`` is the conversion.
    """

    t_g: int
    prompt: str
    distance: float  # metres from the walker to the landmark at t_g
    bbox: tuple[float, float, float, float]  # x1 y1 x2 y2, pixels of the frame


def parse_labels(path: Path, traj_id: str) -> tuple[list[LabelEntry], list[Problem]]:
    """Parse ``label.json`` into entries sorted by goal frame; every bad field is a problem."""
    problems: list[Problem] = []

    def problem(kind: Kind, where: str, message: str, severity: Severity = "error") -> None:
        problems.append(Problem(kind, traj_id, LABELS, where, message, severity))

    duplicates: list[str] = []

    def no_duplicates(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
        counts = collections.Counter(k for k, _ in pairs)
        duplicates.extend(sorted(k for k, n in counts.items() if n > 1))
        return dict(pairs)

    try:
        data = json.loads(path.read_bytes().decode("utf-8"), object_pairs_hook=no_duplicates)
    except UnicodeDecodeError as e:
        problem(Kind.INVALID_JSON, f"byte {e.start}", f"not UTF-8 ({e.reason})")
        return [], problems
    except json.JSONDecodeError as e:
        problem(Kind.INVALID_JSON, f"line {e.lineno} column {e.colno}", f"invalid JSON: {e.msg}")
        return [], problems
    except OSError as e:
        problem(Kind.UNREADABLE_FILE, "", f"cannot read: {e.strerror or e}")
        return [], problems

    for key in duplicates:  # json keeps the last value: earlier instructions would vanish
        problem(Kind.BAD_LABEL_STRUCTURE, f"key {key!r}", "key appears more than once in an object")
    if not isinstance(data, dict):
        problem(Kind.BAD_LABEL_STRUCTURE, "top level",
                f"expected an object {{\"<frame:04d>\": [entries]}}, got {_json_type(data)}")
        return [], problems
    if not data:
        problem(Kind.EMPTY_LABELS, "top level", "no goal frames")
        return [], problems

    entries: list[LabelEntry] = []
    for key, items in data.items():
        # The authors look labels up by str(t_g).zfill(4): any other spelling is a KeyError there.
        if not _LABEL_KEY_RE.fullmatch(key) or f"{int(key):04d}" != key:
            problem(Kind.BAD_LABEL_KEY, f"key {key!r}",
                    "expected a frame index zero-padded to 4 digits, e.g. '0042'")
            continue
        t_g = int(key)
        if not isinstance(items, list):
            problem(Kind.BAD_LABEL_STRUCTURE, f"key {key!r}",
                    f"expected a list of entries, got {_json_type(items)}")
            continue
        if not items:
            problem(Kind.EMPTY_LABELS, f"key {key!r}", "empty list of instructions")
            continue
        for i, item in enumerate(items):
            entry = _parse_entry(t_g, item, f"key {key!r} entry {i}", problem)
            if entry is not None:
                entries.append(entry)
    entries.sort(key=lambda e: e.t_g)  # stable: file order within a goal
    return entries, problems


def _parse_entry(t_g: int, item: Any, where: str, problem) -> LabelEntry | None:
    if not isinstance(item, dict):
        problem(Kind.BAD_LABEL_ENTRY, where, f"expected an object, got {_json_type(item)}")
        return None
    ok = True
    for name in ("prompt", "bbox", "distance"):
        if name not in item:
            problem(Kind.BAD_LABEL_ENTRY, f"{where} field {name!r}", "missing")
            ok = False
    if not ok:
        return None

    prompt, bbox, distance = item["prompt"], item["bbox"], item["distance"]
    if not isinstance(prompt, str) or not prompt.strip():
        problem(Kind.BAD_LABEL_ENTRY, f"{where} field 'prompt'",
                f"expected a non-empty string, got {_json_type(prompt)}")
        ok = False
    if not (isinstance(bbox, list) and len(bbox) == 4 and all(_is_finite_number(v) for v in bbox)):
        problem(Kind.BAD_LABEL_ENTRY, f"{where} field 'bbox'",
                f"expected [x1, y1, x2, y2] of 4 finite numbers, got {_short(bbox)}")
        ok = False
    if not (_is_finite_number(distance) and distance >= 0):
        problem(Kind.BAD_LABEL_ENTRY, f"{where} field 'distance'",
                f"expected a finite number >= 0 (metres), got {_short(distance)}")
        ok = False
    if not ok:
        return None
    x1, y1, x2, y2 = (float(v) for v in bbox)
    if x1 > x2 or y1 > y2:
        problem(Kind.BBOX_UNORDERED, f"{where} field 'bbox'",
                f"corners not ordered as x1 <= x2, y1 <= y2: {bbox}", "warning")
    return LabelEntry(t_g, prompt, float(distance), (x1, y1, x2, y2))


def _is_finite_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _json_type(v: Any) -> str:
    names = {dict: "an object", list: "a list", str: "a string", bool: "a boolean",
             int: "a number", float: "a number", type(None): "null"}
    return names.get(type(v), type(v).__name__)


def _short(v: Any, limit: int = 60) -> str:
    text = json.dumps(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."
