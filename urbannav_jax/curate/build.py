"""``urbannav build-dataset``: walking videos + their VO poses -> an official-layout dataset.

The paper's pipeline (docs/REFERENCE.md, "Data construction") in order, each stage resumable:

1. **clips**: ``official/video.py`` cuts each video into ``curate.traj_clip_seconds`` clips of
   1 FPS frames (``--size``, default 360x640 as the release). Done per video: a marker
   ``.curate/build/clips/<video>.json`` is written after the video's clips are in place (a clip
   folder is renamed into place whole), so a crash between them only re-cuts that video.
2. **poses**: ``curate/trajectories.py`` imports ``POSES_DIR/<video>.<ext>`` (TUM, COLMAP
   ``images.txt`` or CSV; ``--time-unit frames --fps ...`` for DPVO's frame-number stamps) into
   ``traj_data.txt`` per clip; marker per video.
3. **filter**: ``curate/filter.py``'s robot-compatible rules; the report goes to
   ``DATA_DIR/filter_report.{json,md}`` and the verdicts to ``.curate/build/filter.json``, reused
   while the set of clips is unchanged (detections are cached by the filter itself).
4. **annotate**: ``curate/annotate.py`` on the kept clips; a clip with a ``label.json`` is done,
   and every reply is cached, so an interrupted annotation resumes without asking twice.

At the end ``DATA_DIR/splits/all.txt`` lists the kept clips that got at least one instruction
(a text split that ``official/validate.py`` and ``python -m urbannav_jax.extract --split`` read;
divide it into train / test splits by video as the release does). Rejected clips keep their
folders (frames and poses, no labels) for inspection; they are in no split.

Everything the run needs (videos, one pose file a video, the VLM URL, prompts, the detector) is
checked before the first stage starts. CLI::

    urbannav build-dataset VIDEOS_DIR --poses POSES_DIR --vlm URL --out DATA_DIR [--config YAML]
        [curate.KEY=VALUE ...] [--size HxW] [--min-clip-seconds S] [--prompts DIR]
        [--time-unit seconds|frames --fps F --frame-step N --frame-offset K]
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from urbannav_jax import atomic, config_args
from urbannav_jax.config import CurateConfig
from urbannav_jax.errors import ArgumentParser, UserError

VIDEO_SUFFIXES = (".mp4", ".mkv", ".webm", ".avi", ".mov", ".m4v")
POSE_SUFFIXES = (".txt", ".csv")
STATE = Path(".curate") / "build"
SPLIT = Path("splits") / "all.txt"


class BuildError(UserError, ValueError):
    """Bad input to build-dataset, found before any stage runs."""


@dataclass(frozen=True)
class BuildOptions:
    videos_dir: Path
    poses_dir: Path
    out: Path
    vlm_url: str | None = None
    size: tuple[int, int] | None = (360, 640)  # frames (h, w); None keeps the video's size
    min_clip_seconds: float = 18.0
    time_unit: str = "seconds"
    fps: float = 0.0
    frame_step: int = 1
    frame_offset: int = 0
    prompts_dir: str | None = None


@dataclass(frozen=True)
class BuildInputs:
    videos: tuple[Path, ...]
    poses: dict[str, Path]  # video id -> pose file


@dataclass(frozen=True)
class BuildResult:
    clips: list[str]
    with_poses: list[str]
    kept: list[str]
    annotated: list[str]  # kept clips with at least one instruction: the split
    instructions: int
    failures: int
    split_file: Path


def find_inputs(options: BuildOptions) -> BuildInputs:
    """The videos and their pose files; every mismatch is an error naming the file, before any work."""
    from urbannav_jax.official.layout import is_valid_traj_id

    for what, folder in (("videos", options.videos_dir), ("poses", options.poses_dir)):
        if not folder.is_dir():
            raise BuildError(f"{folder}: {what} folder is not a directory")
    videos = tuple(sorted(p for p in options.videos_dir.iterdir() if p.suffix.lower() in VIDEO_SUFFIXES))
    if not videos:
        raise BuildError(f"{options.videos_dir}: no video files ({', '.join(VIDEO_SUFFIXES)})")
    poses = {}
    for video in videos:
        if not is_valid_traj_id(video.stem):
            raise BuildError(f"{video}: the file stem is the video id and must be a safe folder name "
                             "(letters, digits, '_', '-', '.')")
        found = [p for p in sorted(options.poses_dir.glob(video.stem + ".*")) if p.suffix.lower() in POSE_SUFFIXES]
        colmap = options.poses_dir / video.stem / "images.txt"
        found += [colmap] if colmap.is_file() else []
        if len(found) != 1:
            raise BuildError(f"{options.poses_dir}: expected one pose file for video {video.stem} "
                             f"({video.stem}.txt, {video.stem}.csv or {video.stem}/images.txt), found {len(found)}")
        poses[video.stem] = found[0]
    return BuildInputs(videos, poses)


def check_options(options: BuildOptions, inputs: BuildInputs) -> None:
    """The numbers, the output folder and every pose file, before the first stage writes anything."""
    from urbannav_jax.curate.trajectories import FrameClock, load_poses

    if not (math.isfinite(options.min_clip_seconds) and options.min_clip_seconds >= 0):
        raise BuildError(f"--min-clip-seconds: expected a number of seconds >= 0, got {options.min_clip_seconds}")
    if not (math.isfinite(options.fps) and options.fps >= 0):
        raise BuildError(f"--fps: expected frames a second > 0 (0: not given), got {options.fps}")
    if options.frame_step < 1:
        raise BuildError(f"--frame-step: expected a whole number >= 1, got {options.frame_step}")
    if options.frame_offset < 0:
        raise BuildError(f"--frame-offset: expected a whole number >= 0, got {options.frame_offset}")
    out = options.out
    if out.exists() and not out.is_dir():
        raise BuildError(f"{out}: --out exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / STATE).is_dir():
        raise BuildError(f"{out}: --out is not empty and not an earlier build-dataset's output "
                         f"(no {STATE}); give a new or empty folder")
    clock = FrameClock(options.time_unit, options.fps, options.frame_step, options.frame_offset)
    for pose_file in inputs.poses.values():
        load_poses(pose_file, clock=clock)  # a malformed row or a missing frame rate names its file and line


def _marker(out: Path, stage: str, name: str) -> Path:
    return out / STATE / stage / f"{name}.json"


def _read_marker(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None


def stage_clips(options: BuildOptions, inputs: BuildInputs, cfg: CurateConfig, log) -> dict[str, list[str]]:
    from urbannav_jax.official.video import split_video

    clips = {}
    for video in inputs.videos:
        marker = _marker(options.out, "clips", video.stem)
        done = _read_marker(marker)
        if done is not None:
            clips[video.stem] = done["clips"]
            continue
        # no marker: nothing of this video was finished, or its clips were renamed in just before a crash
        ids = split_video(video, options.out, clip_seconds=cfg.traj_clip_seconds, fps_out=1,
                          min_clip_seconds=options.min_clip_seconds, size=options.size, overwrite=True)
        atomic.write_text(marker, json.dumps({"video": str(video), "clips": ids}))
        clips[video.stem] = ids
        log(f"clips: {video.name}: {len(ids)} clips")
    return clips


def stage_poses(options: BuildOptions, inputs: BuildInputs, clips: dict[str, list[str]], cfg: CurateConfig,
                log) -> list[str]:
    from urbannav_jax.curate.trajectories import FrameClock, import_poses

    clock = FrameClock(options.time_unit, options.fps, options.frame_step, options.frame_offset)
    with_poses = []
    for video_id, ids in clips.items():
        if not ids:
            continue
        marker = _marker(options.out, "poses", video_id)
        if _read_marker(marker) is None:
            imported = import_poses(inputs.poses[video_id], options.out, video_id=video_id, clock=clock, cfg=cfg,
                                    skip_existing=True)
            atomic.write_text(marker, json.dumps({"poses": str(inputs.poses[video_id]),
                                                  "clips": [c.clip_id for c in imported]}))
            log(f"poses: {video_id}: {len(imported)} clips")
        with_poses += [c for c in ids if (options.out / c / "traj_data.txt").is_file()]
    return with_poses


def stage_filter(options: BuildOptions, ids: list[str], cfg: CurateConfig, log) -> list[str]:
    from urbannav_jax.curate.filter import filter_dataset

    state = options.out / STATE / "filter.json"
    settings = {k: v for k, v in dataclasses.asdict(cfg).items() if not k.startswith("vlm_")}
    done = _read_marker(state)
    if done is not None and done["ids"] == ids and done["settings"] == settings:
        return done["kept"]
    report = filter_dataset(options.out, cfg, traj_ids=ids)
    report.write(options.out / "filter_report")
    kept = [i for i in ids if i in set(report.kept)]
    atomic.write_text(state, json.dumps({"ids": ids, "settings": settings, "kept": kept,
                                         "rejected": dict(report.rejected)}))
    for s in report.stages:
        log(f"filter: {s.stage}: {s.trajectories} trajectories, {s.hours:.3f} h")
    return kept


def build_dataset(options: BuildOptions, cfg: CurateConfig, *, client=None,
                  log: Callable[[str], None] = print) -> BuildResult:
    """Run the four stages (see the module docstring); each resumes where a previous run stopped."""
    from urbannav_jax.curate.annotate import CACHE, annotate_dataset, load_prompts
    from urbannav_jax.curate.vlm import VlmClient, VlmSettings

    inputs = find_inputs(options)
    check_options(options, inputs)
    prompts = load_prompts(options.prompts_dir or cfg.vlm_prompts_dir or None)
    if client is None:  # a missing or bad endpoint setting fails before the first stage
        client = VlmClient(VlmSettings.from_config(cfg, options.vlm_url), options.out / CACHE)
    if cfg.detector != "hog":
        from urbannav_jax.curate.detectors import make_detector

        make_detector(cfg)  # a missing model or detections file too
    client.preflight()  # and so does an endpoint that cannot answer (the last check: it asks the network)
    options.out.mkdir(parents=True, exist_ok=True)

    clips = stage_clips(options, inputs, cfg, log)
    all_clips = [c for ids in clips.values() for c in ids]
    log(f"clips: {len(all_clips)} from {len(inputs.videos)} videos")
    with_poses = stage_poses(options, inputs, clips, cfg, log)
    log(f"poses: {len(with_poses)} clips with traj_data.txt")
    kept = stage_filter(options, with_poses, cfg, log)
    log(f"filter: kept {len(kept)} of {len(with_poses)}")
    report = annotate_dataset(options.out, cfg, url=options.vlm_url, traj_ids=kept, client=client,
                              prompts=prompts, log=lambda line: log("annotate: " + line))
    log("annotate: " + report.summary())

    from urbannav_jax.official.layout import LABELS

    annotated, instructions = [], 0
    for clip in kept:
        labels = json.loads((options.out / clip / LABELS).read_text(encoding="utf-8"))
        if labels:
            annotated.append(clip)
            instructions += sum(len(v) for v in labels.values())
    split = atomic.write_text(options.out / SPLIT, "".join(f"{c}\n" for c in annotated))
    failures = sum(len(json.loads(p.read_text())) for p in (options.out / ".curate" / "annotations").glob(
        "*.failures.json") if p.name[: -len(".failures.json")] in set(kept))
    log(f"dataset: {len(annotated)} trajectories with {instructions} instructions -> {split}")
    return BuildResult(all_clips, with_poses, kept, annotated, instructions, failures, split)


def _size(text: str) -> tuple[int, int] | None:
    from urbannav_jax.official.video import parse_size

    return None if text.lower() == "none" else parse_size(text)


def main(argv: Sequence[str] | None = None) -> int:
    from urbannav_jax.curate.trajectories import load_curate_config

    p = ArgumentParser(prog="urbannav build-dataset",
                       description="Walking videos + VO poses -> clips, poses, filter, VLM annotation: "
                                   "an official-layout dataset. Resumable: rerun the same command.")
    p.add_argument("videos_dir", type=Path, help="folder of videos; a file's stem is its video id")
    p.add_argument("--poses", type=Path, required=True, help="folder with one pose file a video: <video id>.txt ...")
    p.add_argument("--vlm", default=None, help="base URL of an OpenAI-compatible endpoint (default curate.vlm_url)")
    p.add_argument("--out", type=Path, required=True, help="the dataset folder to build")
    p.add_argument("--config", default=None, help="YAML config whose curate section applies")
    config_args.add_overrides(p, "curate.detector=onnx", "curate")
    p.add_argument("--size", type=_size, default=(360, 640), metavar="HxW|none", help="frame size (default 360x640)")
    p.add_argument("--min-clip-seconds", type=float, default=18.0, help="drop a last clip shorter than this")
    p.add_argument("--prompts", default=None, help="folder with landmarks.txt and instruction.txt to use instead")
    p.add_argument("--time-unit", choices=("seconds", "frames"), default="seconds", help="pose file stamps")
    p.add_argument("--fps", type=float, default=0.0, help="frames a second of the stamps (--time-unit frames)")
    p.add_argument("--frame-step", type=int, default=1)
    p.add_argument("--frame-offset", type=int, default=0)
    args = p.parse_intermixed_args(argv)
    cfg = load_curate_config(args.config, config_args.overrides(args))
    options = BuildOptions(args.videos_dir, args.poses, args.out, args.vlm, args.size, args.min_clip_seconds,
                           args.time_unit, args.fps, args.frame_step, args.frame_offset, args.prompts)
    result = build_dataset(options, cfg)
    return 1 if result.failures else 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main, sys.argv[1:])
