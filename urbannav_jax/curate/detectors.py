"""Person detectors for the crowd rule of the filter (docs/REFERENCE.md, "Data construction").

Every detector answers ``detect_frames(traj_id, frame_paths) -> [[Box, ...] per frame]`` and has
an ``identity`` string: cached detections are reused only while it is unchanged.

- :class:`HogDetector` (``curate.detector=hog``, the default, needs nothing but OpenCV):
  ``cv2.HOGDescriptor_getDefaultPeopleDetector``, the Dalal-Triggs pedestrian SVM, run by OpenCV 4
  or, on OpenCV 5 which dropped it, by the NumPy port in curate/hog.py (same boxes). Its window is
  64 x 128 pixels, so people shorter than about 128 pixels in the frame are missed (a 360 x 640
  frame's distant pedestrians); its score is the SVM margin, not a probability. A far weaker
  detector than the paper's YOLOv10: use it to run the pipeline, an ONNX model to match the paper.
- :class:`OnnxYoloDetector` (``curate.detector=onnx``, ``curate.detector_path=model.onnx``): a
  YOLO-style model run by ONNX Runtime when it is installed, else by ``cv2.dnn``. Input: one
  ``(1, 3, S, S)`` float32 RGB image in [0, 1], letterboxed (aspect kept, padded with grey 114,
  centred) to ``S = curate.detector_input_size``. Output, the first of the model's outputs, in
  the input's pixels, one of two layouts told apart by shape:
  - ``(1, N, 6)``, rows ``x1 y1 x2 y2 score class`` (YOLOv10's end-to-end export: no NMS needed);
  - ``(1, 4 + C, N)`` with ``4 + C < N``, columns ``cx cy w h`` then ``C`` class scores
    (YOLOv8 / YOLO11 raw head): boxes of class ``curate.detector_person_class`` are kept, then
    non-maximum suppression at ``curate.detector_nms_iou``.
  Boxes are mapped back to the frame's pixels.
- :class:`JsonDetections` (``curate.detector=json``, ``curate.detector_path=detections.json``):
  detections made elsewhere, as ``{"<traj_id>": {"<frame:04d>": [[x1, y1, x2, y2, score], ...]}}``
  (people only; a 4-number box has score 1; a frame not listed has no people; a trajectory not
  listed is an error).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np

from urbannav_jax.config import CurateConfig
from urbannav_jax.errors import UserError

_LETTERBOX_FILL = 114  # the grey YOLO exports are trained with
_SCORE_FLOOR = 0.1  # boxes below this are never kept (nor cached); thresholds apply above it


class DetectorError(UserError, ValueError):
    """A detector that cannot be built or run on its input; the message names the file."""


class Box(NamedTuple):
    """A person's box in frame pixels and the detector's score for it."""

    x1: float
    y1: float
    x2: float
    y2: float
    score: float


class PersonDetector(Protocol):
    identity: str

    def detect_frames(self, traj_id: str, frame_paths: Sequence[Path]) -> list[list[Box]]: ...


def _read_image(path: Path) -> np.ndarray:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise DetectorError(f"{path}: cannot decode the frame")
    return image


class ImageDetector:
    """A detector that looks at one BGR frame at a time."""

    identity = "image"

    def detect(self, image_bgr: np.ndarray) -> list[Box]:
        raise NotImplementedError

    def detect_frames(self, traj_id: str, frame_paths: Sequence[Path]) -> list[list[Box]]:
        del traj_id
        return [self.detect(_read_image(p)) for p in frame_paths]


class HogDetector(ImageDetector):
    """OpenCV's default HOG people detector: OpenCV's own where it has one (OpenCV 4), else the
    NumPy port in curate/hog.py (OpenCV 5 dropped ``cv2.HOGDescriptor``; same boxes, ~10x slower)."""

    identity = "hog-default-people/stride8/pad8/scale1.05"

    def __init__(self, backend: str = "auto"):
        import cv2

        if backend not in ("auto", "opencv", "numpy"):
            raise DetectorError(f"HOG backend {backend!r}: expected auto, opencv or numpy")
        if backend == "opencv" and not hasattr(cv2, "HOGDescriptor"):
            raise DetectorError(f"OpenCV {cv2.__version__} has no HOGDescriptor (OpenCV 5 dropped it)")
        if backend != "numpy" and hasattr(cv2, "HOGDescriptor"):
            hog = cv2.HOGDescriptor()
            hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
            self._detect = lambda image: hog.detectMultiScale(image, winStride=(8, 8), padding=(8, 8), scale=1.05)
            self.backend = "opencv"
        else:
            from urbannav_jax.curate.hog import HogPeople

            self._detect, self.backend = HogPeople().detect, "numpy"

    def detect(self, image_bgr: np.ndarray) -> list[Box]:
        rects, weights = self._detect(image_bgr)
        weights = np.asarray(weights, dtype=np.float64).reshape(-1)
        return [Box(float(x), float(y), float(x + w), float(y + h), float(s))
                for (x, y, w, h), s in zip(np.asarray(rects).reshape(-1, 4).tolist(), weights.tolist())
                if s >= _SCORE_FLOOR]


def letterbox(image_bgr: np.ndarray, size: int) -> tuple[np.ndarray, float, float, float]:
    """(1, 3, size, size) float32 RGB in [0, 1], the scale, and the left / top padding in pixels."""
    import cv2

    h, w = image_bgr.shape[:2]
    r = size / max(h, w)
    nw, nh = max(1, round(w * r)), max(1, round(h * r))
    left, top = (size - nw) // 2, (size - nh) // 2
    canvas = np.full((size, size, 3), _LETTERBOX_FILL, dtype=np.uint8)
    canvas[top:top + nh, left:left + nw] = cv2.resize(image_bgr, (nw, nh), interpolation=cv2.INTER_LINEAR)
    rgb = canvas[:, :, ::-1].astype(np.float32) / 255.0
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None]), r, float(left), float(top)


def decode_yolo(output: np.ndarray, *, score_min: float, person_class: int, nms_iou: float,
                source: str = "model") -> list[Box]:
    """Person boxes in input pixels from a YOLO output of either layout (module docstring)."""
    out = np.asarray(output, dtype=np.float32)
    if out.ndim == 3 and out.shape[0] == 1:
        out = out[0]
    if out.ndim != 2:
        raise DetectorError(f"{source}: output shape {tuple(output.shape)}: expected (1, N, 6) or (1, 4 + C, N)")
    if out.shape[1] == 6:  # end-to-end rows x1 y1 x2 y2 score class
        keep = (out[:, 4] >= score_min) & (np.rint(out[:, 5]) == person_class)
        return [Box(*map(float, row[:5])) for row in out[keep]]
    if 5 <= out.shape[0] < out.shape[1]:  # raw head: (4 + C, N)
        n_classes = out.shape[0] - 4
        if person_class >= n_classes:
            raise DetectorError(f"{source}: curate.detector_person_class={person_class} but the model has "
                                f"{n_classes} classes")
        scores = out[4 + person_class]
        keep = np.flatnonzero(scores >= score_min)
        cx, cy, w, h = out[:4, keep]
        xywh = np.stack([cx - w / 2, cy - h / 2, w, h], axis=1)
        import cv2

        chosen = cv2.dnn.NMSBoxes(xywh.tolist(), scores[keep].tolist(), score_min, nms_iou)
        chosen = np.asarray(chosen, dtype=np.int64).reshape(-1)
        return [Box(float(x), float(y), float(x + bw), float(y + bh), float(s))
                for (x, y, bw, bh), s in zip(xywh[chosen].tolist(), scores[keep][chosen].tolist())]
    raise DetectorError(f"{source}: output shape {tuple(output.shape)}: expected (1, N, 6) rows "
                        "x1 y1 x2 y2 score class, or (1, 4 + C, N) columns cx cy w h + class scores")


def _file_digest(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


class OnnxYoloDetector(ImageDetector):
    """A YOLO-style ONNX person detector (layouts in the module docstring)."""

    def __init__(self, model_path: str | Path, *, input_size: int = 640, score_min: float = 0.5,
                 nms_iou: float = 0.45, person_class: int = 0, backend: str = "auto"):
        self.path = Path(model_path)
        if not self.path.is_file():
            raise DetectorError(f"{self.path}: no such ONNX model (curate.detector_path)")
        self.input_size, self.nms_iou, self.person_class = input_size, nms_iou, person_class
        self.score_floor = min(_SCORE_FLOOR, score_min)  # cached boxes must cover any later threshold
        self._run, self.backend = self._load(backend)
        self.identity = (f"onnx/{_file_digest(self.path)}/in{input_size}/cls{person_class}/nms{nms_iou}/"
                         f"floor{self.score_floor}")

    def _load(self, backend: str):
        if backend in ("auto", "onnxruntime"):
            try:
                import onnxruntime
            except ImportError:
                if backend == "onnxruntime":
                    raise DetectorError("onnxruntime is not installed (pip install onnxruntime)") from None
            else:
                try:
                    session = onnxruntime.InferenceSession(str(self.path), providers=["CPUExecutionProvider"])
                except Exception as e:  # onnxruntime raises its own unexported exception types
                    raise DetectorError(f"{self.path}: onnxruntime cannot load the model: {e}") from None
                name = session.get_inputs()[0].name
                return (lambda x: session.run(None, {name: x})[0]), "onnxruntime"
        import cv2

        try:
            net = cv2.dnn.readNetFromONNX(str(self.path))
        except cv2.error as e:
            raise DetectorError(f"{self.path}: cv2.dnn cannot load the model: {e}") from None

        def run(x: np.ndarray) -> np.ndarray:
            net.setInput(x)
            return net.forward()

        return run, "cv2.dnn"

    def detect(self, image_bgr: np.ndarray) -> list[Box]:
        x, r, left, top = letterbox(image_bgr, self.input_size)
        boxes = decode_yolo(self._run(x), score_min=self.score_floor, person_class=self.person_class,
                            nms_iou=self.nms_iou, source=str(self.path))
        h, w = image_bgr.shape[:2]
        out = []
        for b in boxes:
            x1, x2 = (np.clip((np.array([b.x1, b.x2]) - left) / r, 0, w)).tolist()
            y1, y2 = (np.clip((np.array([b.y1, b.y2]) - top) / r, 0, h)).tolist()
            out.append(Box(x1, y1, x2, y2, b.score))
        return out


class JsonDetections:
    """Detections read from a JSON file (format in the module docstring)."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        if not self.path.is_file():
            raise DetectorError(f"{self.path}: no such detections file (curate.detector_path)")
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise DetectorError(f"{self.path}: not valid JSON ({e})") from None
        if not isinstance(data, dict):
            raise DetectorError(f"{self.path}: expected an object {{traj_id: {{frame: [boxes]}}}}")
        self._data = {traj: parse_frames(frames, f"{self.path}: {traj!r}") for traj, frames in data.items()}
        self.identity = f"json/{_file_digest(self.path)}"

    def detect_frames(self, traj_id: str, frame_paths: Sequence[Path]) -> list[list[Box]]:
        if traj_id not in self._data:
            raise DetectorError(f"{self.path}: no detections for trajectory {traj_id!r}")
        frames = self._data[traj_id]
        return [frames.get(Path(p).stem, []) for p in frame_paths]


def parse_frames(frames: object, where: str) -> dict[str, list[Box]]:
    """``{"<frame:04d>": [[x1, y1, x2, y2(, score)], ...]}`` -> boxes a frame; errors name the key."""
    if not isinstance(frames, dict):
        raise DetectorError(f"{where}: expected an object {{\"<frame:04d>\": [boxes]}}")
    out: dict[str, list[Box]] = {}
    for key, boxes in frames.items():
        if not (isinstance(key, str) and key.isdigit() and f"{int(key):04d}" == key):
            raise DetectorError(f"{where}: frame key {key!r}: expected a 4-digit frame index such as '0042'")
        if not isinstance(boxes, list):
            raise DetectorError(f"{where}: frame {key}: expected a list of boxes")
        parsed = []
        for i, box in enumerate(boxes):
            ok = (isinstance(box, list) and len(box) in (4, 5)
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in box))
            if not ok:
                raise DetectorError(f"{where}: frame {key} box {i}: expected [x1, y1, x2, y2] or "
                                    f"[x1, y1, x2, y2, score] of finite numbers, got {box!r}")
            parsed.append(Box(*(float(v) for v in box), *(() if len(box) == 5 else (1.0,))))
        out[key] = parsed
    return out


def make_detector(cfg: CurateConfig) -> PersonDetector:
    """The detector ``curate.detector`` names, built from ``curate.detector_*``."""
    if cfg.detector == "hog":
        return HogDetector()
    if not cfg.detector_path:
        raise DetectorError(f"curate.detector={cfg.detector!r} needs curate.detector_path (the "
                            f"{'ONNX model' if cfg.detector == 'onnx' else 'detections JSON'})")
    if cfg.detector == "onnx":
        return OnnxYoloDetector(cfg.detector_path, input_size=cfg.detector_input_size,
                                score_min=cfg.detector_score_min, nms_iou=cfg.detector_nms_iou,
                                person_class=cfg.detector_person_class)
    return JsonDetections(cfg.detector_path)
