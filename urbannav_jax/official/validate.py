"""Validate an official-layout dataset against a split, trajectory by trajectory.

Every problem is reported with the trajectory id, the file and the line or field
(``layout.Problem``). A trajectory with any error is skipped and listed with all of its
reasons; warnings (NaN truncation, goals cut off by it, frame/pose count mismatch, unordered
bbox corners, duplicate ids in the split) are listed and the trajectory stays good. Nothing is
dropped silently: ``good + bad`` is exactly the set of ids asked for.

Image checks (``check_images``):
- ``"header"`` (the default, also ``True``): the file is non-empty, starts with the JPEG SOI
  marker and ends with EOI. Entropy-coded JPEG data byte-stuffs 0xFF, so a file cut short
  cannot end in FF D9 by chance: this catches empty, foreign and truncated files in a few
  microseconds a frame, without decoding.
- ``"decode"``: the header check plus ``cv2.imread``, which returns None for a file libjpeg
  cannot decode (it decodes a truncated file with a warning, hence the header check too).
  Measured on 360x640 frames, one thread: header about 50-75 us a frame, decode about 0.4 ms
  (a full-size colour decode is 1.9 ms); the release's 5.6 M frames take minutes in header
  mode and about 40 minutes a core in decode mode (``workers`` runs threads).
- ``False`` / ``"none"``: frames are only listed (names, contiguity).

``strict=True`` raises :class:`ValidationError` at the first error, in split order and within a
trajectory in the order folder, traj_data.txt, label.json, frames, goals, images.

CLI::

    urbannav validate DATA_DIR --split train.pkl [--strict]
        [--report out.json] [--images header|decode|none] [--workers 8]

writes ``out.json`` (the full report) and ``out.txt`` (the summary) atomically; exit status 0
when every trajectory is good, 1 when some were skipped, 2 for a strict-mode failure or bad input.
"""

from __future__ import annotations

import collections
import functools
import json
import os
import sys
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from urbannav_jax import atomic
from urbannav_jax.errors import ArgumentParser
from urbannav_jax.official.layout import (
    DEFAULT_POSE_STRIDE,
    Kind,
    LayoutError,
    Problem,
    inspect_trajectory,
    is_valid_traj_id,
    list_trajectory_ids,
    scan_frames,
)
from urbannav_jax.official.splits import SplitFileError, load_split

ImageCheck = Literal["header", "decode", "none"]
REPORT_SCHEMA = "urbannav-official-validation/1"
_EOI_WINDOW = 32  # bytes at the end searched for EOI: some writers pad after it


class ValidationError(LayoutError):
    """Strict mode: the first error found, with the same message the report gives."""


@dataclass
class ValidationReport:
    """Outcome of :func:`validate_dataset`; ``good`` and ``bad`` keep the split's order."""

    root: str
    split: str | None  # where the ids came from (a file name), None for a plain list
    n_requested: int  # ids in the split, duplicates included
    good: list[str]
    bad: dict[str, list[Problem]]  # trajectory id -> its errors
    warnings: list[Problem]
    options: dict[str, object] = field(default_factory=dict)

    @property
    def errors(self) -> list[Problem]:
        return [p for problems in self.bad.values() for p in problems]

    def counts(self) -> dict[str, dict[str, int]]:
        """Per kind: ``{"errors": {kind: n}, "error_trajectories": {kind: n}, "warnings": {..}}``."""
        errors = collections.Counter(str(p.kind) for p in self.errors)
        trajectories = collections.Counter(
            kind for problems in self.bad.values() for kind in {str(p.kind) for p in problems})
        warnings = collections.Counter(str(p.kind) for p in self.warnings)
        return {"errors": dict(sorted(errors.items())),
                "error_trajectories": dict(sorted(trajectories.items())),
                "warnings": dict(sorted(warnings.items()))}

    def summary(self, max_listed: int = 20) -> str:
        counts = self.counts()
        unique = len(self.good) + len(self.bad)
        lines = [f"UrbanNav official-layout validation of {self.root}"
                 + (f" (split {self.split})" if self.split else ""),
                 f"trajectories: {self.n_requested} requested, {unique} unique, "
                 f"{len(self.good)} good, {len(self.bad)} bad (skipped)",
                 "options: " + ", ".join(f"{k}={v}" for k, v in self.options.items())]
        width = max(map(len, [*counts["errors"], *counts["warnings"]]), default=0)
        if counts["errors"]:
            lines.append("errors by kind: problems (trajectories skipped for it)")
            lines += [f"  {kind:<{width}} {n:6d} ({counts['error_trajectories'][kind]})"
                      for kind, n in counts["errors"].items()]
        if counts["warnings"]:
            lines.append("warnings by kind: problems (a warning alone skips nothing)")
            lines += [f"  {kind:<{width}} {n:6d}" for kind, n in counts["warnings"].items()]
        if self.bad:
            lines.append("skipped trajectories (first reason; all reasons in the JSON report):")
            for problems in list(self.bad.values())[:max_listed]:
                more = f" (+{len(problems) - 1} more)" if len(problems) > 1 else ""
                lines.append(f"  {problems[0]}{more}")
            if len(self.bad) > max_listed:
                lines.append(f"  ... and {len(self.bad) - max_listed} more")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, object]:
        return {"schema": REPORT_SCHEMA, "root": self.root, "split": self.split,
                "n_requested": self.n_requested, "n_good": len(self.good), "n_bad": len(self.bad),
                "options": self.options, "counts": self.counts(), "good": self.good,
                "bad": {t: [p.to_dict() for p in ps] for t, ps in self.bad.items()},
                "warnings": [p.to_dict() for p in self.warnings]}

    def write(self, path: str | os.PathLike[str]) -> tuple[Path, Path]:
        """Write ``path`` (JSON) and the summary beside it (``.txt``), each atomically."""
        path = Path(path)
        summary_path = path.with_suffix(".txt")
        atomic.write_text(path, json.dumps(self.to_dict(), indent=1) + "\n")
        atomic.write_text(summary_path, self.summary(max_listed=10**9) + "\n")
        return path, summary_path


# --------------------------------------------------------------------------- images


def _normalise_image_check(check_images: bool | str) -> ImageCheck:
    if check_images is True:
        return "header"
    if check_images is False or check_images == "none":
        return "none"
    if check_images in ("header", "decode"):
        return check_images  # type: ignore[return-value]
    raise ValueError(f"check_images: expected True, False, 'header', 'decode' or 'none', "
                     f"got {check_images!r}")


def jpeg_header_problem(path: Path) -> str | None:
    """Why ``path`` is not a complete JPEG file (SOI first, EOI last), or None."""
    try:
        size = path.stat().st_size
        if size == 0:
            return "empty file (0 bytes)"
        with open(path, "rb") as f:
            head = f.read(3)
            f.seek(max(0, size - _EOI_WINDOW))
            tail = f.read()
    except OSError as e:
        return f"cannot read: {e.strerror or e}"
    if head != b"\xff\xd8\xff":
        return f"not a JPEG file (starts with {head.hex()}, expected ffd8ff)"
    if b"\xff\xd9" not in tail:
        return f"truncated JPEG: no end-of-image marker in the last {_EOI_WINDOW} bytes ({size} bytes)"
    return None


def _decode_problem(path: Path) -> str | None:
    import cv2  # only decode mode pays for OpenCV

    # A 1/8-scale grey decode still entropy-decodes the whole file (what can fail) but skips
    # most of the IDCT and colour work: about 3x faster than a full decode, same verdict.
    if cv2.imread(str(path), cv2.IMREAD_REDUCED_GRAYSCALE_8) is None:
        return "cv2.imread could not decode the image"
    return None


def _image_problems(frame_paths: Iterable[Path], traj_id: str, mode: ImageCheck) -> list[Problem]:
    problems = []
    for path in frame_paths:
        reason = jpeg_header_problem(path)
        if reason is None and mode == "decode":
            reason = _decode_problem(path)
        if reason is not None:
            problems.append(Problem(Kind.UNREADABLE_IMAGE, traj_id, path.name, "", reason))
    return problems


# --------------------------------------------------------------------------- the dataset


def _check_one(root: Path, traj_id: str, *, pose_stride: int, mode: ImageCheck,
               strict: bool) -> list[Problem]:
    trajectory, problems = inspect_trajectory(root, traj_id, pose_stride=pose_stride)
    structural_error = any(p.severity == "error" for p in problems)
    if mode != "none" and not (strict and structural_error):
        # Images are checked even when the structure is bad, so a report lists every reason.
        if trajectory is not None:
            frames = list(trajectory.frame_paths)
        elif is_valid_traj_id(traj_id) and (root / traj_id).is_dir():
            frames, _ = scan_frames(root / traj_id, traj_id)
        else:
            frames = []
        problems += _image_problems(frames, traj_id, mode)
    return problems


def validate_dataset(root: str | os.PathLike[str], split_ids: Sequence[str] | str | os.PathLike[str]
                     | None, *, strict: bool = False, check_images: bool | str = True,
                     pose_stride: int = DEFAULT_POSE_STRIDE, workers: int = 1,
                     report_path: str | os.PathLike[str] | None = None,
                     progress: bool = False) -> ValidationReport:
    """Check every trajectory of a split; see the module docstring for what is checked.

    ``split_ids``: a list of ids, a split file (pickle or text, ``splits.load_split``) or None
    for every trajectory folder under ``root``. ``workers`` > 1 checks trajectories in threads
    (file I/O and OpenCV release the GIL); results keep the split's order either way.
    ``report_path``: also write the JSON report and its ``.txt`` summary there.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: dataset root is not a directory")
    mode = _normalise_image_check(check_images)
    split_name = None
    if split_ids is None:
        ids = list_trajectory_ids(root)
    elif isinstance(split_ids, (str, os.PathLike)):
        split_name = os.fspath(split_ids)
        ids = load_split(split_ids)
    else:
        ids = list(split_ids)

    warnings: list[Problem] = []
    unique: list[str] = []
    seen: set[str] = set()
    for position, traj_id in enumerate(ids):
        if traj_id in seen:
            warnings.append(Problem(Kind.DUPLICATE_ID, str(traj_id), "", f"split item {position}",
                                    "listed more than once; checked once", "warning"))
        else:
            seen.add(traj_id)
            unique.append(traj_id)

    good: list[str] = []
    bad: dict[str, list[Problem]] = {}
    check = functools.partial(_check_one, root, pose_stride=pose_stride, mode=mode, strict=strict)
    with ThreadPoolExecutor(max_workers=max(1, workers)) as pool:
        results = pool.map(check, unique) if workers > 1 else map(check, unique)
        if progress:
            from tqdm import tqdm
            results = tqdm(results, total=len(unique), desc="validate", unit="traj")
        for traj_id, problems in zip(unique, results):
            errors = [p for p in problems if p.severity == "error"]
            if errors and strict:
                pool.shutdown(wait=False, cancel_futures=True)
                raise ValidationError(errors[0], root)
            warnings += [p for p in problems if p.severity == "warning"]
            if errors:
                bad[str(traj_id)] = errors
            else:
                good.append(traj_id)

    report = ValidationReport(
        root=str(root), split=split_name, n_requested=len(ids), good=good, bad=bad,
        warnings=warnings,
        options={"check_images": mode, "pose_stride": pose_stride, "strict": strict})
    if report_path is not None:
        report.write(report_path)
    return report


def main(argv: Sequence[str] | None = None) -> int:
    parser = ArgumentParser(
        prog="urbannav validate",
        description="Validate an official-layout UrbanNav dataset; bad trajectories are listed.")
    parser.add_argument("data_dir", help="folder holding one sub-folder per trajectory")
    parser.add_argument("--split", help="split file (pickle or text); default: every folder")
    parser.add_argument("--strict", action="store_true", help="stop at the first error")
    parser.add_argument("--report", help="write the JSON report here and the summary beside it")
    parser.add_argument("--images", choices=("header", "decode", "none"), default="header",
                        help="image check (default: header, fast; decode: cv2.imread every frame)")
    parser.add_argument("--pose-stride", type=int, default=DEFAULT_POSE_STRIDE,
                        help="pose rows per frame (5 Hz poses / 1 FPS frames = 5)")
    parser.add_argument("--workers", type=int, default=1, help="threads checking trajectories")
    parser.add_argument("--progress", action="store_true", help="show a progress bar")
    args = parser.parse_args(argv)
    try:
        report = validate_dataset(args.data_dir, args.split, strict=args.strict,
                                  check_images=args.images, pose_stride=args.pose_stride,
                                  workers=args.workers, report_path=args.report,
                                  progress=args.progress)
    except (ValidationError, SplitFileError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(report.summary())
    if args.report:
        print(f"report: {args.report} (summary: {Path(args.report).with_suffix('.txt')})")
    return 0 if not report.bad else 1


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main)
