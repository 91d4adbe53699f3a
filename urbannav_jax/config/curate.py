"""Building a dataset from walking videos (``curate``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from urbannav_jax.config.fields import NON_NEGATIVE, POSITIVE, UNIT_CLOSED, Rule, knob

# the clips are cut at 1 frame a second: a fractional length has no whole number of frames
WHOLE_SECONDS = Rule(lambda v: v > 0 and float(v).is_integer(), "a whole number of seconds > 0")
LOWER_QUANTILE = Rule(lambda v: 0 <= v < 0.5, "in [0, 0.5)")
FIELD_OF_VIEW = Rule(lambda v: 0 < v < 180, "in (0, 180)")


@dataclass(frozen=True)
class CurateConfig:
    """Building a dataset from walking videos (docs/REFERENCE.md, "Data construction";
    urbannav_jax/curate). Every key is resumable metadata: curation settings never change what a
    run trains on a store that already exists. Names are prefixed by the stage that reads them."""

    # trajectories (curate/trajectories.py): visual-odometry poses -> traj_data.txt per clip
    traj_clip_seconds: float = knob(120.0, WHOLE_SECONDS, resumable=True)  # official/video.py --clip-seconds
    traj_rate_hz: float = knob(5.0, POSITIVE, resumable=True)  # pose rows a second (the release: 5 Hz)
    # input poses further apart than this (or next to a lost one) give NaN rows, as in the release
    gap_max_s: float = knob(1.0, POSITIVE, resumable=True)
    # filter (curate/filter.py): the robot-compatible rules, in the paper's order
    pitch_max_deg: float = knob(15.0, POSITIVE, resumable=True)  # reject: pitch spread above this
    # pitch spread = quantile(1 - q) - quantile(q) of the per-pose pitch; 0 = max - min
    pitch_quantile: float = knob(0.0, LOWER_QUANTILE, resumable=True)
    view_motion_max_deg: float = knob(60.0, POSITIVE, resumable=True)  # reject: view vs motion above this
    view_motion_window_s: float = knob(4.0, POSITIVE, resumable=True)  # sliding window length
    # a window that moves less than this share of the clip's median window displacement is skipped
    # (standing still has no direction of motion; VO scale is arbitrary, so the bound is relative)
    view_motion_min_move: float = knob(0.25, NON_NEGATIVE, resumable=True)
    crowd_people: int = knob(5, NON_NEGATIVE, resumable=True)  # a frame with more people than this is crowded
    crowd_frames: int = knob(3, NON_NEGATIVE, resumable=True)  # reject: more crowded frames than this
    # person detector: "hog" (OpenCV's HOG people detector, or its NumPy port on OpenCV 5; offline),
    # "onnx" (a YOLO-style model file, e.g. YOLOv10 as the paper), "json" (detections from detector_path)
    detector: Literal["hog", "onnx", "json"] = knob("hog", resumable=True)
    detector_path: str = knob("", resumable=True)  # onnx model or detections JSON
    detector_score_min: float = knob(0.5, UNIT_CLOSED, resumable=True)  # a box counts at this score
    detector_input_size: int = knob(640, POSITIVE, resumable=True)  # onnx: square letterboxed input
    detector_nms_iou: float = knob(0.45, UNIT_CLOSED, resumable=True)  # onnx yolov8 layout: NMS overlap
    detector_person_class: int = knob(0, NON_NEGATIVE, resumable=True)  # onnx: class id of "person" (COCO 0)
    # annotation (curate/vlm.py, curate/annotate.py): landmarks and instructions from a vision-language
    # model behind an OpenAI-compatible chat-completions endpoint (e.g. Qwen2.5-VL served by vLLM)
    vlm_url: str = knob("", resumable=True)  # base URL (http://host:8000); build-dataset --vlm
    vlm_model: str = knob("Qwen/Qwen2.5-VL-72B-Instruct", resumable=True)  # the served model name
    vlm_api_key_env: str = knob("", resumable=True)  # env variable holding a bearer token ("" = none)
    vlm_prompts_dir: str = knob("", resumable=True)  # landmarks.txt / instruction.txt ("" = packaged)
    vlm_concurrency: int = knob(8, POSITIVE, resumable=True)  # requests in flight at once
    vlm_timeout_s: float = knob(120.0, POSITIVE, resumable=True)  # one request
    vlm_retries: int = knob(4, NON_NEGATIVE, resumable=True)  # extra tries after a failed or malformed reply
    vlm_backoff_s: float = knob(1.0, NON_NEGATIVE, resumable=True)  # first retry wait; doubles, plus jitter
    vlm_backoff_max_s: float = knob(30.0, NON_NEGATIVE, resumable=True)  # cap on one wait
    vlm_max_tokens: int = knob(512, POSITIVE, resumable=True)
    vlm_temperature: float = knob(0.0, NON_NEGATIVE, resumable=True)
    # which frames are asked: every vlm_frame_stride-th from vlm_first_frame (the sampler uses a goal only
    # after context + search_lower = 18 frames); the release has about 65 instructions a 120 s clip
    vlm_first_frame: int = knob(19, NON_NEGATIVE, resumable=True)
    vlm_frame_stride: int = knob(2, POSITIVE, resumable=True)
    vlm_max_landmarks: int = knob(3, POSITIVE, resumable=True)  # kept per frame, most confident first
    vlm_min_confidence: float = knob(0.5, UNIT_CLOSED, resumable=True)  # proposals below this are dropped
    # distance estimate (curate/annotate.py): the box centre's bearing needs the camera's horizontal field
    # of view; its depth comes from the box height and an assumed landmark height
    vlm_hfov_deg: float = knob(70.0, FIELD_OF_VIEW, resumable=True)
    vlm_landmark_height_m: float = knob(2.0, POSITIVE, resumable=True)  # assumed height behind a box's depth
    # the walker passes a landmark where the path comes nearest its estimated position, within this
    vlm_pass_max_m: float = knob(10.0, POSITIVE, resumable=True)
    # metres per pose unit: the median 1 Hz step is taken as this walking speed (0: poses are metres already)
    vlm_walking_speed_mps: float = knob(1.4, NON_NEGATIVE, resumable=True)
