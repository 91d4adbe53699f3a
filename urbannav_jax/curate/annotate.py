"""Landmarks and instructions from a vision-language model -> ``label.json`` per trajectory.

The last step of the paper's pipeline (docs/REFERENCE.md, "Data construction"): a VLM proposes
boxes and names for static, distinctive objects near the path (no people, no vehicles) and writes
an instruction for each; low-confidence proposals are dropped. Per trajectory folder (1 FPS frames
and a 5 Hz ``traj_data.txt``):

1. Frames ``vlm_first_frame, + vlm_frame_stride, ...`` below the 1 Hz pose count after NaN
   truncation are asked the landmark prompt (``prompts/landmarks.txt``). The first frame default,
   19, is the first goal the sampler can use (``context + search_lower < t_g``).
2. The reply must be JSON (bare or in one ```json fence) ``{"landmarks": [{"name", "bbox",
   "confidence"}]}``: names non-empty, boxes ``x1 < x2``, ``y1 < y2`` inside the image (a box up to
   2% of the image side outside is clipped: Qwen2.5-VL answers on its resized input, a few pixels
   larger than the frame), confidence in [0, 1]. Anything else is a malformed reply: it is asked
   again (see ``curate/vlm.py``) and, if it stays malformed, recorded in the failures file, never
   written as a label. Proposals under ``vlm_min_confidence`` and names that are people or vehicles
   (the prompt forbids them; the check is a second guard) are dropped; the ``vlm_max_landmarks``
   most confident are kept.
3. Each kept landmark gets the instruction prompt (``prompts/instruction.txt``, the name and the
   box filled in); the reply ``{"instruction": str}`` must hold 3 to 60 words.
4. ``distance``, the walker-to-landmark distance at the goal frame (docs/REFERENCE.md,
   "Dataset layout"), is estimated from the box and the 1 Hz poses. The box centre's bearing (a pinhole camera with
   horizontal field of view ``vlm_hfov_deg``) and a depth from the box height (``f * H / h`` for
   a landmark ``vlm_landmark_height_m`` tall) place the landmark on the ground plane of the camera
   at frame ``t`` (x right, z forward, as the sampler maps poses). The later pose nearest that
   point is where the walker passes the landmark, and ``distance`` is the length of the path
   walked from frame ``t`` to it: the walker's track, not the guessed depth, sets the number; the
   depth only picks the passing pose. A path that never comes within ``vlm_pass_max_m`` of the
   point never passes the landmark, and one still nearing it at the clip's last pose has not passed
   it yet: either drops the proposal (reason ``not_passed``). Monocular VO
   has no metric scale, so poses are scaled so that the median 1 Hz step is
   ``vlm_walking_speed_mps`` (1.4 m/s; 0 takes the poses as metres): the release's 5 m arrival
   rule reads ``distance`` as metres.

``label.json`` is written in the official format, atomically, once every frame of the trajectory
is done; ``<data>/.curate/annotations/<id>.json`` records what was asked, kept and dropped, and
``<data>/.curate/annotations/<id>.failures.json`` every question that failed. Replies are cached
(``<data>/.curate/vlm_cache``), so a rerun asks nothing it already has an answer to.

CLI::

    python -m urbannav_jax.curate.annotate DATA_DIR --vlm URL [--ids FILE] [--prompts DIR]
        [--config YAML] [curate.KEY=VALUE ...] [--overwrite]
"""

from __future__ import annotations

import collections
import json
import math
import re
import sys
from collections.abc import Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path

import numpy as np

from urbannav_jax import atomic, config_args
from urbannav_jax.config import CurateConfig
from urbannav_jax.curate.vlm import ReplyError, VlmClient, VlmFailure, VlmSettings, user_message
from urbannav_jax.data.geometry import planar_relative
from urbannav_jax.errors import ArgumentParser, UserError
from urbannav_jax.official.layout import (
    DEFAULT_POSE_STRIDE,
    LABELS,
    TRAJ_DATA,
    frame_name,
    list_trajectory_ids,
    parse_traj_data,
    truncated_length,
)

PROMPT_FILES = ("landmarks.txt", "instruction.txt")
ANNOTATIONS = Path(".curate") / "annotations"
CACHE = Path(".curate") / "vlm_cache"
_BOX_SLACK = 0.02  # share of the image side a box may stick out (clipped), see the module docstring
_MIN_WORDS, _MAX_WORDS = 3, 60
# The prompt already forbids these; a name holding one of the words is dropped all the same.
_MOVABLE = frozenset("person people man woman men women child children pedestrian pedestrians walker cyclist "
                     "car cars bus buses truck trucks van vans taxi bicycle bicycles bike bikes motorcycle "
                     "motorbike scooter vehicle vehicles tram train dog cat bird".split())


class AnnotateError(UserError, ValueError):
    """Bad input to the annotation: a missing folder, prompt file or frame."""


@dataclass(frozen=True)
class Prompts:
    landmarks: str
    instruction: str


@dataclass(frozen=True)
class Landmark:
    name: str
    bbox: tuple[float, float, float, float]  # x1 y1 x2 y2, pixels of the frame
    confidence: float


def load_prompts(directory: str | Path | None = None) -> Prompts:
    """The two prompt templates: from ``directory`` (a user's edited copies) or the packaged ones."""
    texts = []
    for name in PROMPT_FILES:
        if directory:
            path = Path(directory) / name
            if not path.is_file():
                raise AnnotateError(f"{path}: prompt file missing (a prompts folder holds {', '.join(PROMPT_FILES)})")
            text = _utf8(path, "prompt file")
        else:
            text = resources.files("urbannav_jax.curate").joinpath("prompts", name).read_text(encoding="utf-8")
        if not text.strip():
            raise AnnotateError(f"{name}: prompt file is empty")
        texts.append(text)
    return Prompts(*texts)


def _utf8(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise AnnotateError(f"{path}: {what} is not UTF-8 text (byte {e.start}: {e.reason}); save it as UTF-8") \
            from None


def fill(template: str, **values: object) -> str:
    """Replace ``{key}`` for the given keys only: the templates hold literal JSON braces."""
    return re.sub(r"\{(\w+)\}", lambda m: str(values[m.group(1)]) if m.group(1) in values else m.group(0), template)


# ----------------------------------------------------------------------------- reply parsing

_FENCE = re.compile(r"```(?:json|JSON)?\s*\n?(.*?)```", re.DOTALL)


def reply_json(text: str) -> object:
    """The JSON of a reply: the whole text, or the content of its one ```json fence."""
    fences = _FENCE.findall(text)
    if len(fences) > 1:
        raise ReplyError(f"{len(fences)} fenced blocks, expected one")
    body = fences[0] if fences else text
    try:
        return json.loads(body.strip())
    except json.JSONDecodeError as e:
        raise ReplyError(f"not JSON ({e.msg} at line {e.lineno} column {e.colno})") from None


def _number(v: object, where: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ReplyError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def parse_box(v: object, width: int, height: int, where: str) -> tuple[float, float, float, float]:
    if not isinstance(v, list) or len(v) != 4:
        raise ReplyError(f"{where}: expected [x1, y1, x2, y2], got {v!r}")
    x1, y1, x2, y2 = (_number(c, where) for c in v)
    sx, sy = _BOX_SLACK * width, _BOX_SLACK * height
    if not (-sx <= x1 < x2 <= width + sx and -sy <= y1 < y2 <= height + sy):
        raise ReplyError(f"{where}: box {v} is not inside the {width}x{height} image with x1 < x2, y1 < y2")
    box = (max(x1, 0.0), max(y1, 0.0), min(x2, float(width)), min(y2, float(height)))
    if not (box[0] < box[2] and box[1] < box[3]):
        raise ReplyError(f"{where}: box {v} is empty once clipped to the image")
    return box


def parse_landmarks(text: str, width: int, height: int) -> list[Landmark]:
    """The landmark reply -> proposals, in reply order; ReplyError for anything malformed."""
    data = reply_json(text)
    if not isinstance(data, dict) or not isinstance(data.get("landmarks"), list):
        raise ReplyError('expected an object {"landmarks": [...]}')
    out = []
    for i, item in enumerate(data["landmarks"]):
        where = f"landmarks[{i}]"
        if not isinstance(item, dict):
            raise ReplyError(f"{where}: expected an object, got {type(item).__name__}")
        name = item.get("name")
        if not isinstance(name, str) or not name.strip():
            raise ReplyError(f"{where}.name: expected a non-empty string, got {name!r}")
        confidence = _number(item.get("confidence"), f"{where}.confidence")
        if not 0.0 <= confidence <= 1.0:
            raise ReplyError(f"{where}.confidence: expected a value in [0, 1], got {confidence}")
        out.append(Landmark(" ".join(name.split()), parse_box(item.get("bbox"), width, height, f"{where}.bbox"),
                            confidence))
    return out


def parse_instruction(text: str) -> str:
    data = reply_json(text)
    if not isinstance(data, dict) or not isinstance(data.get("instruction"), str):
        raise ReplyError('expected an object {"instruction": "..."}')
    instruction = " ".join(data["instruction"].split())
    if not _MIN_WORDS <= len(instruction.split()) <= _MAX_WORDS:
        raise ReplyError(f"instruction has {len(instruction.split())} words, expected {_MIN_WORDS} to {_MAX_WORDS}")
    return instruction


def is_movable(name: str) -> bool:
    return any(word in _MOVABLE for word in re.findall(r"[a-z]+", name.lower()))


# ----------------------------------------------------------------------------- distance


def bearing_rad(bbox: Sequence[float], width: int, hfov_deg: float) -> float:
    """Angle of the box centre right of the optical axis (pinhole camera, principal point centred)."""
    u = ((bbox[0] + bbox[2]) / 2 - width / 2) / (width / 2)
    return math.atan(u * math.tan(math.radians(hfov_deg) / 2))


def box_depth_m(bbox: Sequence[float], width: int, hfov_deg: float, landmark_height_m: float) -> float:
    """Depth of a landmark of the assumed height whose box is this tall: ``f * H / h`` (pinhole)."""
    focal_px = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    return focal_px * landmark_height_m / max(bbox[3] - bbox[1], 1.0)


def metric_scale(poses_1hz_Nx7: np.ndarray, walking_speed_mps: float) -> float:
    """Metres per pose unit: the median 1 Hz step is taken as ``walking_speed_mps`` (0: poses are metres)."""
    if walking_speed_mps <= 0 or poses_1hz_Nx7.shape[0] < 2:
        return 1.0
    steps = np.linalg.norm(np.diff(poses_1hz_Nx7[:, [0, 2]], axis=0), axis=1)
    median = float(np.median(steps))
    return walking_speed_mps / median if median > 1e-9 else 1.0


@dataclass(frozen=True)
class Passing:
    distance: float  # metres along the walked path from the frame that sees the landmark to the passing pose
    offset: float  # metres between the passing pose and the estimated landmark position
    frame: int  # 1 Hz index of the passing pose


def passing_point(poses_1hz_Nx7: np.ndarray, t: int, bearing: float, depth_m: float, pass_max_m: float,
                  scale: float = 1.0) -> Passing | None:
    """Where the walker passes a landmark seen at frame ``t`` (see the module docstring); None: never near it.

    ``scale``: metres per pose unit (:func:`metric_scale`).
    """
    later = poses_1hz_Nx7[t:]
    if later.shape[0] < 2:
        return None
    xz = planar_relative(later, poses_1hz_Nx7[t]) * scale  # (M, 2) metres, x right, z forward of camera t
    landmark = depth_m * np.array([math.sin(bearing), math.cos(bearing)])
    gap = np.linalg.norm(xz[1:] - landmark, axis=1)
    i = int(np.argmin(gap))
    if gap[i] > pass_max_m or i == gap.shape[0] - 1:  # never near it, or still approaching when the clip ends
        return None
    walked = float(np.linalg.norm(np.diff(xz[: i + 2], axis=0), axis=1).sum())
    return Passing(walked, float(gap[i]), t + 1 + i)


# ----------------------------------------------------------------------------- one trajectory


@dataclass
class TrajectoryAnnotation:
    traj_id: str
    frames_asked: int = 0
    proposed: int = 0
    low_confidence: int = 0
    movable: int = 0
    not_passed: int = 0
    instructions: int = 0  # written to label.json
    goals: int = 0  # label keys
    failures: list[dict] = field(default_factory=list)
    dropped: list[dict] = field(default_factory=list)


def frames_to_ask(n_frames: int, len_1hz: int, cfg: CurateConfig) -> list[int]:
    return list(range(cfg.vlm_first_frame, min(n_frames, len_1hz), cfg.vlm_frame_stride))


def jpeg_header_size(data: bytes) -> tuple[int, int] | None:
    """(h, w) from a JPEG's start-of-frame marker, without decoding; None when not found."""
    i = 2
    while i + 9 < len(data) and data[i] == 0xFF:
        marker, length = data[i + 1], int.from_bytes(data[i + 2:i + 4], "big")
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            return int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big")
        i += 2 + length
    return None


def _jpeg_size(path: Path) -> tuple[bytes, int, int]:
    """(the file's bytes, width, height): the bytes are sent as they are, so the cache key is the file."""
    data = path.read_bytes()
    hw = jpeg_header_size(data) if data[:2] == b"\xff\xd8" else None
    if hw is None:
        import cv2

        image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if image is None:
            raise AnnotateError(f"{path}: not a decodable JPEG")
        hw = image.shape[:2]
    return data, int(hw[1]), int(hw[0])


def _ask_frame(client: VlmClient, prompts: Prompts, cfg: CurateConfig, directory: Path, t: int,
               poses_1hz: np.ndarray, scale: float) -> tuple[list[dict], list[dict], list[dict], dict[str, int]]:
    """(label entries, dropped, failures, counts) of one frame."""
    jpeg, width, height = _jpeg_size(directory / frame_name(t))
    counts = {"proposed": 0, "low_confidence": 0, "movable": 0, "not_passed": 0}
    entries: list[dict] = []
    dropped: list[dict] = []
    text = fill(prompts.landmarks, width=width, height=height, max_landmarks=cfg.vlm_max_landmarks)
    try:
        proposals = client.ask(user_message(text, jpeg), lambda r: parse_landmarks(r, width, height))
    except VlmFailure as e:
        return [], [], [{"frame": t, "question": "landmarks", "reason": e.reason, "attempts": e.attempts,
                         "reply": e.reply}], counts
    counts["proposed"] = len(proposals)
    kept = []
    for lm in sorted(proposals, key=lambda p: -p.confidence):
        reason = ("low_confidence" if lm.confidence < cfg.vlm_min_confidence else
                  "movable" if is_movable(lm.name) else None)
        if reason is None and len(kept) >= cfg.vlm_max_landmarks:
            reason = "max_landmarks"
        passing = None
        if reason is None:
            passing = passing_point(poses_1hz, t, bearing_rad(lm.bbox, width, cfg.vlm_hfov_deg),
                                    box_depth_m(lm.bbox, width, cfg.vlm_hfov_deg, cfg.vlm_landmark_height_m),
                                    cfg.vlm_pass_max_m, scale)
            reason = None if passing is not None else "not_passed"
        if reason is not None:
            counts[reason] = counts.get(reason, 0) + 1
            dropped.append({"frame": t, "name": lm.name, "confidence": lm.confidence, "reason": reason})
            continue
        kept.append((lm, passing))
    failures = []
    for lm, passing in kept:
        x1, y1, x2, y2 = (round(v) for v in lm.bbox)
        text = fill(prompts.instruction, width=width, height=height, name=lm.name, x1=x1, y1=y1, x2=x2, y2=y2)
        try:
            instruction = client.ask(user_message(text, jpeg), parse_instruction)
        except VlmFailure as e:
            failures.append({"frame": t, "question": "instruction", "name": lm.name, "reason": e.reason,
                             "attempts": e.attempts, "reply": e.reply})
            continue
        entries.append({"prompt": instruction, "bbox": [float(v) for v in lm.bbox],
                        "distance": round(passing.distance, 3)})
    return entries, dropped, failures, counts


def _poses_1hz(directory: Path, traj_id: str) -> np.ndarray:
    table, problems = parse_traj_data(directory / TRAJ_DATA, traj_id)
    if table is None:
        raise AnnotateError(f"{directory / TRAJ_DATA}: {problems[0] if problems else 'unreadable'}")
    n = truncated_length(table.poses, DEFAULT_POSE_STRIDE)
    return table.poses[::DEFAULT_POSE_STRIDE][:n]


def submit_trajectory(data_dir: Path, traj_id: str, client: VlmClient, cfg: CurateConfig, prompts: Prompts,
                      pool: ThreadPoolExecutor) -> tuple[list[int], list[Future]]:
    """Queue one trajectory's frames in ``pool``: (frames, one future a frame)."""
    directory = data_dir / traj_id
    poses_1hz = _poses_1hz(directory, traj_id)
    n_frames = sum(1 for _ in directory.glob("[0-9][0-9][0-9][0-9]*.jpg"))
    frames = frames_to_ask(n_frames, poses_1hz.shape[0], cfg)
    scale = metric_scale(poses_1hz, cfg.vlm_walking_speed_mps)
    return frames, [pool.submit(_ask_frame, client, prompts, cfg, directory, t, poses_1hz, scale) for t in frames]


def finish_trajectory(data_dir: Path, traj_id: str, frames: list[int], futures: list[Future]) -> TrajectoryAnnotation:
    """Wait for a trajectory's frames, then write its records and (last) its label.json."""
    result = TrajectoryAnnotation(traj_id, frames_asked=len(frames))
    labels: dict[str, list[dict]] = {}
    for t, future in zip(frames, futures):
        entries, dropped, failures, counts = future.result()
        if entries:
            labels[frame_name(t)[:-len(".jpg")]] = entries
        result.dropped.extend(dropped)
        result.failures.extend(failures)
        for name in ("proposed", "low_confidence", "movable", "not_passed"):
            setattr(result, name, getattr(result, name) + counts[name])
    result.instructions = sum(len(v) for v in labels.values())
    result.goals = len(labels)
    record_dir = data_dir / ANNOTATIONS
    atomic.write_text(record_dir / f"{traj_id}.failures.json", json.dumps(result.failures, indent=1))
    summary = {k: v for k, v in asdict(result).items() if k != "failures"}
    atomic.write_text(record_dir / f"{traj_id}.json", json.dumps(summary, indent=1))
    atomic.write_text(data_dir / traj_id / LABELS, json.dumps(labels, indent=1))  # last: its presence means done
    return result


@dataclass
class AnnotationReport:
    trajectories: list[TrajectoryAnnotation]
    skipped: list[str]  # already had a label.json
    requests: int
    cache_hits: int
    retries: int

    @property
    def failures(self) -> int:
        return sum(len(t.failures) for t in self.trajectories)

    def summary(self) -> str:
        ts = self.trajectories
        return (f"annotated {len(ts)} trajectories ({len(self.skipped)} already done): "
                f"{sum(t.frames_asked for t in ts)} frames asked, {sum(t.proposed for t in ts)} landmarks proposed, "
                f"{sum(t.low_confidence for t in ts)} low confidence, {sum(t.movable for t in ts)} people/vehicles, "
                f"{sum(t.not_passed for t in ts)} not passed, {sum(t.instructions for t in ts)} instructions "
                f"kept; {self.failures} failed questions; {self.requests} requests, {self.cache_hits} cached, "
                f"{self.retries} retries")


def annotate_dataset(data_dir: str | Path, cfg: CurateConfig, *, url: str | None = None,
                     traj_ids: Sequence[str] | None = None, client: VlmClient | None = None,
                     prompts: Prompts | None = None, overwrite: bool = False,
                     log=print) -> AnnotationReport:
    """Annotate every trajectory folder (or ``traj_ids``) that has no label.json yet."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise AnnotateError(f"{data_dir}: data folder is not a directory")
    prompts = prompts if prompts is not None else load_prompts(cfg.vlm_prompts_dir or None)
    client = client if client is not None else VlmClient(VlmSettings.from_config(cfg, url), data_dir / CACHE)
    ids = list(traj_ids) if traj_ids is not None else list_trajectory_ids(data_dir)
    for traj_id in ids:
        if not (data_dir / traj_id / TRAJ_DATA).is_file():
            raise AnnotateError(f"{data_dir / traj_id / TRAJ_DATA}: missing (import poses first)")
    todo = [i for i in ids if overwrite or not (data_dir / i / LABELS).is_file()]
    if todo:
        client.preflight()  # an endpoint that cannot answer fails here, before the first question
    done = []
    before = (client.stats.requests, client.stats.cache_hits, client.stats.retries)
    # Trajectories overlap in the pool (the next is queued while one finishes), so the workers stay
    # busy across trajectory boundaries; labels are still written one trajectory at a time, in order.
    window = 4 * client.settings.concurrency
    pending: collections.deque[tuple[str, list[int], list[Future]]] = collections.deque()
    queue = collections.deque(todo)
    pool = ThreadPoolExecutor(max_workers=client.settings.concurrency, thread_name_prefix="vlm")
    try:
        while queue or pending:
            while queue and (not pending or sum(len(p[2]) for p in pending) < window):
                traj_id = queue.popleft()
                pending.append((traj_id, *submit_trajectory(data_dir, traj_id, client, cfg, prompts, pool)))
            traj_id, frames, futures = pending.popleft()
            done.append(finish_trajectory(data_dir, traj_id, frames, futures))
            log(f"{traj_id}: {done[-1].instructions} instructions at {done[-1].goals} goals"
                + (f", {len(done[-1].failures)} failed questions" if done[-1].failures else ""))
    finally:  # an interrupt stops at once: queued questions are dropped, answered ones are in the cache
        pool.shutdown(wait=True, cancel_futures=True)
    s = client.stats
    return AnnotationReport(done, [i for i in ids if i not in todo], s.requests - before[0],
                            s.cache_hits - before[1], s.retries - before[2])


def main(argv: list[str] | None = None) -> int:
    from urbannav_jax.curate.trajectories import load_curate_config

    p = ArgumentParser(prog="urbannav annotate",
                       description="Landmarks and instructions from a VLM -> label.json per trajectory.")
    p.add_argument("data_dir", type=Path, help="folder of trajectory folders (frames + traj_data.txt)")
    p.add_argument("--vlm", default=None, help="base URL of an OpenAI-compatible endpoint (default curate.vlm_url)")
    p.add_argument("--ids", type=Path, default=None, help="a text file of trajectory ids, one a line (default: all)")
    p.add_argument("--prompts", default=None, help="folder with landmarks.txt and instruction.txt to use instead")
    p.add_argument("--config", default=None, help="YAML config whose curate section applies")
    config_args.add_overrides(p, "curate.detector=onnx", "curate")
    p.add_argument("--overwrite", action="store_true", help="annotate trajectories that already have a label.json")
    args = p.parse_intermixed_args(argv)
    cfg = load_curate_config(args.config, config_args.overrides(args))
    prompts = load_prompts(args.prompts or cfg.vlm_prompts_dir or None)
    ids = None
    if args.ids is not None:
        if not args.ids.is_file():
            raise AnnotateError(f"{args.ids}: no such id list")
        ids = [line.strip() for line in _utf8(args.ids, "id list").splitlines() if line.strip()]
    report = annotate_dataset(args.data_dir, cfg, url=args.vlm, traj_ids=ids, prompts=prompts,
                              overwrite=args.overwrite)
    print(report.summary())
    return 1 if report.failures else 0


if __name__ == "__main__":
    from urbannav_jax.errors import run_command

    run_command(main, sys.argv[1:])
