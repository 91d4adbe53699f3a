"""The robot-compatible filter (docs/REFERENCE.md, "Data construction"), with a report.

Each trajectory folder (``traj_data.txt`` at 5 Hz, 1 FPS frames) passes the rules in the paper's
order; the first it fails is its reason. Every threshold is a ``curate.*`` config key.

1. **pitch** (``pitch_max_deg`` = 15): the camera's pitch, per pose, is the angle between its
   forward axis (camera +z; x right, y down as DPVO and COLMAP use) and the level plane. The
   level plane is estimated from the clip's own camera axes (:func:`level_up`), not taken as the
   first frame's x-z plane: a first frame that looks down would make every later turn read as
   pitch (a camera pitched 20 degrees down that turns round would "vary" by 40). A trajectory
   is rejected when its pitch spread, ``max - min`` of the valid poses (``pitch_quantile=q``:
   the ``1 - q`` quantile minus the ``q`` quantile, to ignore VO spikes), exceeds the limit.
2. **view_motion** (``view_motion_max_deg`` = 60, ``view_motion_window_s`` = 4): a window slides
   along the poses one row at a time; in it the view direction (the mean of the forward axes
   projected on the level plane) and the motion direction (the window's displacement projected
   on it) make an angle. Windows that move less than ``view_motion_min_move`` times the clip's
   median window displacement are skipped (standing still has no motion direction; VO scale is
   arbitrary, so the bound is relative), as are windows holding a NaN pose. Windows over the
   limit are merged into segments, and a trajectory with any segment is rejected whole: the
   release is whole 120 s clips (47,008 trajectories, 1,566 h is 120 s each, as is 106,603 for
   3,553 h), so a bad segment cost its clip, it was not cut out. The segments are reported.
3. **crowd** (``crowd_people`` = 5, ``crowd_frames`` = 3): a person detector (curate/detectors.py)
   looks at every frame; a frame with more than ``crowd_people`` boxes scoring at least
   ``detector_score_min`` is crowded; more than ``crowd_frames`` crowded frames rejects the
   trajectory. Detections are cached per trajectory in ``<data>/.curate/detections/<id>.json``
   with the detector's identity, so a rerun (or a new threshold) does not detect again. Only
   trajectories that passed rules 1 and 2 are looked at.

A trajectory whose ``traj_data.txt`` is missing or unreadable, or holds fewer than two valid
poses, is rejected first (reason ``poses``). The report lists every trajectory with its reason
and measurements, and the statistics of the paper: trajectories and hours in, and after each rule.
Hours are pose rows / ``traj_rate_hz``.

CLI::

    urbannav filter-report DATA_DIR [--out PREFIX] [--ids FILE] [--config YAML] [curate.KEY=VALUE ...] [--quiet]

writes ``PREFIX.json`` and ``PREFIX.md`` (default ``DATA_DIR/filter_report``) atomically.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from urbannav_jax import atomic, config_args
from urbannav_jax.config import CurateConfig
from urbannav_jax.data.geometry import quat_to_matrix
from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.official.layout import TRAJ_DATA, list_trajectory_ids, parse_traj_data, scan_frames

RULES = ("pitch", "view_motion", "crowd")
REPORT_SCHEMA = "urbannav-filter-report/1"
CACHE_DIR = Path(".curate") / "detections"
CACHE_SCHEMA = "urbannav-detections/1"
_FILTER_KEYS = ("traj_rate_hz", "pitch_", "view_motion_", "crowd_", "detector")  # the report's curate keys


class FilterError(UserError, ValueError):
    """Bad input to the filter (a missing data folder, an unknown id in an id list)."""


@dataclass(frozen=True)
class RuleResult:
    """One rule on one trajectory: the measured ``value`` against ``limit`` (units in ``unit``)."""

    rule: str
    passed: bool
    value: float
    limit: float
    unit: str
    detail: str = ""


@dataclass(frozen=True)
class Verdict:
    traj_id: str
    seconds: float
    kept: bool
    reason: str  # "" when kept; "poses" or the first rule failed
    rules: tuple[RuleResult, ...] = ()
    note: str = ""  # why the poses could not be used


@dataclass(frozen=True)
class StageCount:
    stage: str
    trajectories: int
    hours: float


@dataclass
class FilterReport:
    """Outcome of :func:`filter_dataset`; verdicts in id order."""

    data_dir: str
    config: dict
    verdicts: list[Verdict]
    stages: list[StageCount] = field(default_factory=list)

    @property
    def kept(self) -> list[str]:
        return [v.traj_id for v in self.verdicts if v.kept]

    @property
    def rejected(self) -> dict[str, str]:
        return {v.traj_id: v.reason for v in self.verdicts if not v.kept}

    def to_dict(self) -> dict:
        return {"schema": REPORT_SCHEMA, "data_dir": self.data_dir, "config": self.config,
                "stages": [dataclasses.asdict(s) for s in self.stages],
                "kept": self.kept, "rejected": self.rejected,
                "trajectories": [_verdict_dict(v) for v in self.verdicts]}

    def to_markdown(self) -> str:
        total = self.stages[0] if self.stages else StageCount("input", 0, 0.0)
        lines = [f"# Filter report: {self.data_dir}", "",
                 "| stage | trajectories | hours | share of input |", "|---|---:|---:|---:|"]
        for s in self.stages:
            share = s.trajectories / total.trajectories if total.trajectories else 0.0
            lines.append(f"| {_STAGE_NAMES.get(s.stage, s.stage)} | {s.trajectories:,} | {s.hours:,.2f} | "
                         f"{share:.1%} |")
        lines += ["", "Thresholds: " + ", ".join(f"`{k}={v}`" for k, v in self.config.items()), "",
                  "| trajectory | verdict | " + " | ".join(RULES) + " | detail |",
                  "|---|---|" + "---:|" * len(RULES) + "---|"]
        for v in self.verdicts:
            by_rule = {r.rule: r for r in v.rules}
            cells = [f"{by_rule[r].value:.4g} {by_rule[r].unit}" + ("" if by_rule[r].passed else " ✗")
                     if r in by_rule else "" for r in RULES]
            detail = "; ".join([v.note] * bool(v.note) + [f"{r.rule}: {r.detail}" for r in v.rules if r.detail])
            lines.append(f"| {v.traj_id} | {'kept' if v.kept else 'rejected: ' + v.reason} | "
                         + " | ".join(cells) + f" | {detail} |")
        return "\n".join(lines) + "\n"

    def write(self, prefix: str | Path) -> tuple[Path, Path]:
        """``PREFIX.json`` and ``PREFIX.md``, atomically."""
        prefix = Path(prefix)
        js = atomic.write_text(prefix.with_name(prefix.name + ".json"), json.dumps(self.to_dict(), indent=1) + "\n")
        md = atomic.write_text(prefix.with_name(prefix.name + ".md"), self.to_markdown())
        return js, md


_STAGE_NAMES = {"input": "input", "poses": "with usable poses", "pitch": "after pitch",
                "view_motion": "after view vs motion", "crowd": "after crowd"}


def _verdict_dict(v: Verdict) -> dict:
    out = dataclasses.asdict(v)
    for r in out["rules"]:  # JSON has no inf / NaN
        r["value"] = r["value"] if math.isfinite(r["value"]) else None
    return out


# ----------------------------------------------------------------------------- pose rules


def camera_axes(poses_Nx7: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(right, up, forward), each (N, 3): world directions of camera +x, -y and +z (y points down)."""
    rot = quat_to_matrix(poses_Nx7[:, 3:7])
    return rot[:, :, 0], -rot[:, :, 1], rot[:, :, 2]


_TURN_SPREAD = 0.01  # second eigenvalue of the right axes' scatter: enough turning to trust it


def level_up(right_Nx3: np.ndarray, up_Nx3: np.ndarray) -> np.ndarray:
    """The normal of the level plane, an estimate of "up" from the cameras' own axes.

    A walking camera barely rolls, so its right axis stays level: "up" is the direction most
    perpendicular to every right axis (the scatter's smallest eigenvector). That is exact for a
    camera pitched the same all along, whatever its turns, but undefined while it only walks
    straight (the right axes are one direction, two eigenvalues vanish); then the mean of the
    up axes is the estimate (a tilt of the level plane is then a constant pitch offset).
    """
    mean_up = up_Nx3.mean(axis=0)
    mean_up = mean_up / np.linalg.norm(mean_up)
    values, vectors = np.linalg.eigh(right_Nx3.T @ right_Nx3 / right_Nx3.shape[0])
    if values[1] - values[0] < _TURN_SPREAD:
        return mean_up
    normal = vectors[:, 0]
    return normal if normal @ mean_up >= 0 else -normal


def pitch_deg(poses_Nx7: np.ndarray) -> np.ndarray:
    """(V,) pitch in degrees of the valid poses (positive: looking up), against the level plane."""
    valid = poses_Nx7[np.isfinite(poses_Nx7).all(axis=1)]
    right, up, forward = camera_axes(valid)
    return np.degrees(np.arcsin(np.clip(forward @ level_up(right, up), -1.0, 1.0)))


def pitch_spread(pitch_V: np.ndarray, quantile: float = 0.0) -> float:
    """``max - min`` (quantile 0) or the ``1 - q`` minus the ``q`` quantile of the pitch."""
    return float(np.quantile(pitch_V, 1.0 - quantile) - np.quantile(pitch_V, quantile))


def view_motion_angles(poses_Nx7: np.ndarray, rate_hz: float, window_s: float, min_move: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(start row (W,), angle in degrees (W,)) of every usable window of ``window_s`` seconds."""
    n = poses_Nx7.shape[0]
    w = max(1, int(round(window_s * rate_hz)))
    if n <= w:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    valid = np.isfinite(poses_Nx7).all(axis=1)
    filled = np.where(valid[:, None], poses_Nx7, np.array([0, 0, 0, 0, 0, 0, 1.0]))
    right, up, forward = camera_axes(filled)
    u = level_up(right[valid], up[valid])
    flat = lambda v: v - (v @ u)[:, None] * u  # projection on the level plane
    f = flat(forward)
    f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
    f[~valid] = 0.0
    csum = np.concatenate([np.zeros((1, 3)), np.cumsum(f, axis=0)])
    ccount = np.concatenate([[0], np.cumsum(valid)])
    starts = np.arange(n - w)
    ends = starts + w
    whole = (ccount[ends + 1] - ccount[starts]) == w + 1  # every pose of the window is valid
    view = csum[ends + 1] - csum[starts]
    motion = flat(filled[ends, :3] - filled[starts, :3])
    moved = np.linalg.norm(motion, axis=1)
    usable = whole & (np.linalg.norm(view, axis=1) > 1e-9)
    if usable.any():
        usable &= moved > max(min_move * float(np.median(moved[usable])), 1e-12)
    view, motion, starts = view[usable], motion[usable], starts[usable]
    cos = np.sum(view * motion, axis=1) / (np.linalg.norm(view, axis=1) * np.linalg.norm(motion, axis=1))
    return starts, np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def segments(starts_W: np.ndarray, bad_W: np.ndarray, window_rows: int) -> list[tuple[int, int]]:
    """Merge the offending windows (overlapping or touching) into (first row, last row) segments."""
    out: list[tuple[int, int]] = []
    for s in starts_W[bad_W].tolist():
        if out and s <= out[-1][1]:
            out[-1] = (out[-1][0], s + window_rows)
        else:
            out.append((s, s + window_rows))
    return out


def pose_rules(poses_Nx7: np.ndarray, cfg: CurateConfig) -> list[RuleResult]:
    """The pitch and view-vs-motion rules on one trajectory's (valid-enough) poses."""
    spread = pitch_spread(pitch_deg(poses_Nx7), cfg.pitch_quantile)
    pitch = RuleResult("pitch", spread <= cfg.pitch_max_deg, spread, cfg.pitch_max_deg, "deg")
    starts, angles = view_motion_angles(poses_Nx7, cfg.traj_rate_hz, cfg.view_motion_window_s,
                                        cfg.view_motion_min_move)
    rows = max(1, int(round(cfg.view_motion_window_s * cfg.traj_rate_hz)))
    bad = segments(starts, angles > cfg.view_motion_max_deg, rows)
    worst = float(angles.max()) if angles.size else 0.0
    detail = ", ".join(f"{a / cfg.traj_rate_hz:.1f}-{b / cfg.traj_rate_hz:.1f} s" for a, b in bad)
    if not angles.size:
        detail = "no window moved: not measured"
    view = RuleResult("view_motion", not bad, worst, cfg.view_motion_max_deg, "deg", detail)
    return [pitch, view]


# ----------------------------------------------------------------------------- crowd rule


def _cache_path(data_dir: Path, traj_id: str) -> Path:
    return data_dir / CACHE_DIR / f"{traj_id}.json"


def cached_detections(data_dir: Path, traj_id: str, frame_paths: Sequence[Path], detector) -> list[list]:
    """Boxes a frame from the cache when it was made by this detector on these frames, else detect and cache."""
    from urbannav_jax.curate.detectors import parse_frames

    path = _cache_path(data_dir, traj_id)
    names = [Path(p).stem for p in frame_paths]
    if path.is_file():
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if (data.get("schema") == CACHE_SCHEMA and data.get("detector") == detector.identity
                    and data.get("frames_listed") == names):
                frames = parse_frames(data["frames"], str(path))
                return [frames.get(n, []) for n in names]
        except (ValueError, KeyError, UserError):
            pass  # a damaged cache is redone, never trusted
    boxes = detector.detect_frames(traj_id, frame_paths)
    record = {"schema": CACHE_SCHEMA, "detector": detector.identity, "frames_listed": names,
              "frames": {n: [[round(v, 2) for v in b[:4]] + [round(b[4], 4)] for b in bs]
                         for n, bs in zip(names, boxes)}}
    atomic.write_text(path, json.dumps(record) + "\n")
    return boxes


def crowd_rule(boxes_per_frame: Sequence[Sequence], cfg: CurateConfig) -> RuleResult:
    counts = [sum(1 for b in boxes if b[4] >= cfg.detector_score_min) for boxes in boxes_per_frame]
    crowded = [i for i, c in enumerate(counts) if c > cfg.crowd_people]
    detail = "crowded frames " + ", ".join(f"{i:04d} ({counts[i]})" for i in crowded) if crowded else ""
    return RuleResult("crowd", len(crowded) <= cfg.crowd_frames, float(len(crowded)), float(cfg.crowd_frames),
                      "frames", detail)


# ----------------------------------------------------------------------------- the dataset


def _read_poses(directory: Path, traj_id: str) -> tuple[np.ndarray | None, int, str]:
    """(poses or None, rows, why not) from a trajectory's traj_data.txt."""
    path = directory / TRAJ_DATA
    if not path.is_file():
        return None, 0, f"{TRAJ_DATA} missing (run urbannav import-poses)"
    table, problems = parse_traj_data(path, traj_id)
    if table is None:
        return None, 0, str(problems[0])
    if int(np.isfinite(table.poses).all(axis=1).sum()) < 2:
        return None, len(table.poses), "fewer than 2 valid poses"
    return table.poses, len(table.poses), ""


def filter_trajectory(data_dir: Path, traj_id: str, cfg: CurateConfig, detector_factory) -> Verdict:
    directory = data_dir / traj_id
    poses, rows, why = _read_poses(directory, traj_id)
    seconds = rows / cfg.traj_rate_hz
    if poses is None:
        return Verdict(traj_id, seconds, False, "poses", note=why)
    rules = pose_rules(poses, cfg)
    failed = next((r.rule for r in rules if not r.passed), "")
    if not failed:
        frames, _ = scan_frames(directory, traj_id)
        rules.append(crowd_rule(cached_detections(data_dir, traj_id, frames, detector_factory()), cfg))
        failed = "" if rules[-1].passed else "crowd"
    return Verdict(traj_id, seconds, not failed, failed, tuple(rules))


def stage_counts(verdicts: Sequence[Verdict]) -> list[StageCount]:
    """Trajectories and hours in, then left after each step in order (poses, then each rule)."""
    order = ("poses", *RULES)
    out = [StageCount("input", len(verdicts), sum(v.seconds for v in verdicts) / 3600)]
    for k, stage in enumerate(order):
        out_of = {s for s in order[: k + 1]}
        left = [v for v in verdicts if v.reason not in out_of]
        out.append(StageCount(stage, len(left), sum(v.seconds for v in left) / 3600))
    return out


def filter_dataset(data_dir: str | Path, cfg: CurateConfig | None = None, detector=None, *,
                   traj_ids: Sequence[str] | None = None, progress: bool = False) -> FilterReport:
    """Filter every trajectory folder of ``data_dir`` (or ``traj_ids``); see the module docstring.

    ``detector``: a detector object (curate/detectors.py), or None to build the one
    ``cfg.detector`` names, only once a trajectory reaches the crowd rule. ``progress`` shows a
    progress bar on stderr.
    """
    data_dir = Path(data_dir)
    cfg = CurateConfig() if cfg is None else cfg
    ids = list_trajectory_ids(data_dir) if traj_ids is None else list(traj_ids)
    missing = [t for t in ids if not (data_dir / t).is_dir()]
    if missing:
        raise FilterError(f"{data_dir}: no trajectory folder {missing[0]!r} ({len(missing)} of {len(ids)} missing)")
    built: list = [detector]

    def detector_factory():
        if built[0] is None:
            from urbannav_jax.curate.detectors import make_detector

            built[0] = make_detector(cfg)
        return built[0]

    if detector is None and cfg.detector != "hog":
        detector_factory()  # a missing model or detections file fails before any work
    if progress:
        from tqdm import tqdm

        ids_iter = tqdm(ids, desc="filter", unit="traj")
    else:
        ids_iter = ids
    verdicts = [filter_trajectory(data_dir, t, cfg, detector_factory) for t in ids_iter]
    config = {k: v for k, v in dataclasses.asdict(cfg).items() if k.startswith(_FILTER_KEYS)}
    return FilterReport(str(data_dir), config, verdicts, stage_counts(verdicts))


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax.curate.trajectories import load_curate_config

    p = ArgumentParser(prog="urbannav filter-report",
                       description="Apply the robot-compatible filter (pitch, view vs motion, crowds) "
                                   "to trajectory folders and write the report (JSON + Markdown).")
    p.add_argument("data_dir", type=Path, help="folder of trajectory folders (frames + traj_data.txt)")
    p.add_argument("--out", type=Path, default=None, help="report prefix (default DATA_DIR/filter_report)")
    p.add_argument("--ids", type=Path, default=None, help="a text file of trajectory ids, one a line (default: all)")
    p.add_argument("--config", default=None, help="YAML config whose curate section applies")
    config_args.add_overrides(p, "curate.detector=onnx", "curate")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    args = p.parse_intermixed_args(argv)
    if not args.data_dir.is_dir():
        raise FilterError(f"{args.data_dir}: data folder is not a directory")
    cfg = load_curate_config(args.config, config_args.overrides(args))
    ids = None
    if args.ids is not None:
        if not args.ids.is_file():
            raise FilterError(f"{args.ids}: no such id list")
        ids = [line.strip() for line in args.ids.read_text(encoding="utf-8").splitlines() if line.strip()]
    report = filter_dataset(args.data_dir, cfg, traj_ids=ids, progress=not args.quiet)
    js, md = report.write(args.out if args.out is not None else args.data_dir / "filter_report")
    for s in report.stages:
        print(f"{_STAGE_NAMES[s.stage]:>22}: {s.trajectories:6d} trajectories {s.hours:10.2f} h")
    print(f"report: {js} {md}")
    return 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main)
