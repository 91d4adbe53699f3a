"""curate/filter.py and curate/detectors.py: trajectories built to fail each rule, the report, the cache.

The crowd rule is tested through detections read from JSON and through tiny ONNX models built here
(their outputs are constants, so the decoding and the coordinate mapping are what is checked, not
detection quality). The HOG detector gets a smoke test only.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from urbannav_jax.config import CurateConfig
from urbannav_jax.curate import detectors as det
from urbannav_jax.curate import filter as flt
from urbannav_jax.curate.trajectories import format_traj_data, quat_multiply

RATE = 5.0
SECONDS = 60  # 300 pose rows, 60 frames
T = np.arange(int(SECONDS * RATE)) / RATE


def rotation(yaw, pitch):
    """Camera-to-world quaternion: yaw about the world's vertical (y), then pitch about the camera's x."""
    yaw, pitch = np.broadcast_arrays(np.asarray(yaw, float), np.asarray(pitch, float))
    zero = np.zeros_like(yaw)
    q_yaw = np.stack([zero, np.sin(yaw / 2), zero, np.cos(yaw / 2)], axis=-1)
    q_pitch = np.stack([np.sin(pitch / 2), zero, zero, np.cos(pitch / 2)], axis=-1)
    return quat_multiply(q_yaw, q_pitch)


def path(heading, speed=1.2):
    """Positions of a walker along ``heading`` (radians per row, about y) at ``speed`` m/s."""
    speed = np.broadcast_to(np.asarray(speed, float), heading.shape)
    step = np.stack([np.sin(heading), np.zeros_like(heading), np.cos(heading)], axis=1) * (speed / RATE)[:, None]
    return np.concatenate([np.zeros((1, 3)), np.cumsum(step, axis=0)[:-1]])


def gentle_heading():
    return 0.3 * np.sin(0.05 * T)


def poses_good():
    h = gentle_heading()
    return np.concatenate([path(h), rotation(h, 0.0)], axis=1)


def poses_pitching():
    h = gentle_heading()
    return np.concatenate([path(h), rotation(h, np.radians(10.0) * np.sin(0.2 * T))], axis=1)  # 20 deg spread


def poses_sideways():
    h = gentle_heading()
    look = h + np.where((T >= 20) & (T < 30), np.pi / 2, 0.0)  # 10 s looking 90 degrees off the motion
    return np.concatenate([path(h), rotation(look, 0.0)], axis=1)


def poses_looking_down_u_turn():
    """Camera pitched 20 degrees down all along, heading turning 180 degrees: level-plane pitch is flat."""
    h = np.pi * np.clip((T - 20) / 20, 0, 1)
    return np.concatenate([path(h), rotation(h, np.radians(-20.0))], axis=1)


def poses_standing_and_looking_around():
    """Stops for 10 s and turns the head 120 degrees: no motion, so no view-vs-motion measurement then."""
    h = gentle_heading()
    still = (T >= 25) & (T < 35)
    look = h + np.where(still, np.radians(120) * np.sin(np.pi * (T - 25) / 10), 0.0)
    return np.concatenate([path(h, np.where(still, 0.0, 1.2)), rotation(look, 0.0)], axis=1)


def write_trajectory(root: Path, traj_id: str, poses, frames: int = SECONDS, image=None):
    d = root / traj_id
    d.mkdir(parents=True)
    if poses is not None:
        (d / "traj_data.txt").write_text(format_traj_data(np.arange(len(poses)) / RATE, poses))
    for k in range(frames):
        path_k = d / f"{k:04d}.jpg"
        if image is None:
            path_k.write_bytes(b"")  # never decoded with JSON detections
        else:
            cv2.imwrite(str(path_k), image)


def person_boxes(n, score=0.9):
    return [[10.0 * i, 20.0, 10.0 * i + 8, 60.0, score] for i in range(n)]


def detections_json(path: Path, per_traj: dict[str, dict[int, list]]):
    path.write_text(json.dumps({t: {f"{k:04d}": boxes for k, boxes in frames.items()}
                                for t, frames in per_traj.items()}))
    return path


@pytest.fixture()
def dataset(tmp_path):
    root = tmp_path / "data"
    good_ids = ("a_good", "b_crowd4", "c_crowd3", "d_five_people", "e_low_scores", "f_down_uturn", "g_standing")
    write_trajectory(root, "a_good", poses_good())
    for t in good_ids[1:5]:
        write_trajectory(root, t, poses_good())
    write_trajectory(root, "f_down_uturn", poses_looking_down_u_turn())
    write_trajectory(root, "g_standing", poses_standing_and_looking_around())
    write_trajectory(root, "h_pitching", poses_pitching())
    write_trajectory(root, "i_sideways", poses_sideways())
    write_trajectory(root, "j_no_poses", None)
    nan = poses_good()
    nan[1:] = np.nan
    write_trajectory(root, "k_all_nan", nan)
    six = person_boxes(6)
    detections = {t: {} for t in good_ids}
    detections["b_crowd4"] = {k: six for k in (3, 10, 11, 40)}  # 4 crowded frames: more than 3
    detections["c_crowd3"] = {k: six for k in (3, 10, 11)}  # 3: not more than 3
    detections["d_five_people"] = {k: person_boxes(5) for k in range(30)}  # 5 people: not more than 5
    detections["e_low_scores"] = {k: person_boxes(5) + person_boxes(1, 0.3) for k in range(30)}
    json_path = detections_json(tmp_path / "people.json", detections)
    return root, CurateConfig(detector="json", detector_path=str(json_path))


EXPECTED = {"a_good": "", "b_crowd4": "crowd", "c_crowd3": "", "d_five_people": "", "e_low_scores": "",
            "f_down_uturn": "", "g_standing": "", "h_pitching": "pitch", "i_sideways": "view_motion",
            "j_no_poses": "poses", "k_all_nan": "poses"}


def test_each_rule_rejects_the_trajectory_built_to_fail_it(dataset):
    root, cfg = dataset
    report = flt.filter_dataset(root, cfg)
    assert {v.traj_id: v.reason for v in report.verdicts} == EXPECTED
    assert report.kept == sorted(t for t, r in EXPECTED.items() if not r)
    by_id = {v.traj_id: {r.rule: r for r in v.rules} for v in report.verdicts}
    assert 19.0 < by_id["h_pitching"]["pitch"].value < 20.5  # 2 x 10 degrees
    assert by_id["f_down_uturn"]["pitch"].value < 0.5  # level from the camera axes, not frame 0's
    assert by_id["a_good"]["view_motion"].value < 25
    sideways = by_id["i_sideways"]["view_motion"]
    assert sideways.value > 80
    (start, end), = [map(float, sideways.detail.removesuffix(" s").split("-"))]
    assert 16 < start <= 20 and 30 <= end < 34  # one segment: the 4 s windows that reach into 20-30 s
    assert by_id["g_standing"]["view_motion"].passed  # the head turn happens while standing still
    assert by_id["b_crowd4"]["crowd"].value == 4 and "0040 (6)" in by_id["b_crowd4"]["crowd"].detail
    assert "crowd" not in by_id["h_pitching"]  # detection runs only on what the pose rules kept
    notes = {v.traj_id: v.note for v in report.verdicts}
    assert "traj_data.txt missing" in notes["j_no_poses"] and "fewer than 2" in notes["k_all_nan"]


def test_statistics_follow_the_papers_layout(dataset):
    root, cfg = dataset
    stages = flt.filter_dataset(root, cfg).stages
    assert [s.stage for s in stages] == ["input", "poses", "pitch", "view_motion", "crowd"]
    assert [s.trajectories for s in stages] == [11, 9, 8, 7, 6]
    hours = SECONDS / 3600
    # j_no_poses has no rows: 0 h; every other trajectory is 300 rows at 5 Hz
    np.testing.assert_allclose([s.hours for s in stages], [10 * hours, 9 * hours, 8 * hours, 7 * hours, 6 * hours])


def test_report_files_and_cli(dataset, capsys):
    root, cfg = dataset
    assert flt.main([str(root), "curate.detector=json", "--out", str(root.parent / "rep"),
                     f"curate.detector_path={cfg.detector_path}"]) == 0  # overrides before and after options
    out = capsys.readouterr().out
    assert "after crowd:      6 trajectories" in out
    report = json.loads((root.parent / "rep.json").read_text())
    assert report["rejected"]["i_sideways"] == "view_motion" and len(report["kept"]) == 6
    assert [s["trajectories"] for s in report["stages"]] == [11, 9, 8, 7, 6]
    md = (root.parent / "rep.md").read_text()
    assert "| after view vs motion | 7 |" in md and "| i_sideways | rejected: view_motion |" in md
    ids = root.parent / "ids.txt"
    ids.write_text("a_good\nnot_there\n")
    with pytest.raises(flt.FilterError, match="not_there"):
        flt.main([str(root), "--ids", str(ids)])


class CountingDetector:
    def __init__(self, inner, identity=None):
        self.inner, self.calls = inner, 0
        self.identity = identity or inner.identity

    def detect_frames(self, traj_id, frame_paths):
        self.calls += 1
        return self.inner.detect_frames(traj_id, frame_paths)


def test_detections_are_cached_so_a_rerun_does_not_detect(dataset):
    root, cfg = dataset
    first = CountingDetector(det.JsonDetections(cfg.detector_path))
    report = flt.filter_dataset(root, cfg, first)
    assert first.calls == 7  # the trajectories that reached the crowd rule
    again = CountingDetector(det.JsonDetections(cfg.detector_path))
    # a stricter threshold reuses the cached boxes: they hold scores, not counts
    stricter = flt.filter_dataset(root, CurateConfig(detector="json", detector_path=cfg.detector_path,
                                                     crowd_people=4), again)
    assert again.calls == 0
    assert set(stricter.rejected) - set(report.rejected) == {"d_five_people", "e_low_scores"}
    other = CountingDetector(det.JsonDetections(cfg.detector_path), identity="another-model")
    flt.filter_dataset(root, cfg, other)
    assert other.calls == 7
    (root / flt.CACHE_DIR / "a_good.json").write_text("{not json")  # a damaged cache entry is redone
    fourth = CountingDetector(det.JsonDetections(cfg.detector_path), identity="another-model")
    assert flt.filter_dataset(root, cfg, fourth).kept == report.kept and fourth.calls == 1


def test_json_detections_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"t1": {"12": [[0, 0, 1, 1]]}}))
    with pytest.raises(det.DetectorError, match=r"bad\.json: 't1': frame key '12'"):
        det.JsonDetections(bad)
    bad.write_text(json.dumps({"t1": {"0012": [[0, 0, 1]]}}))
    with pytest.raises(det.DetectorError, match="frame 0012 box 0"):
        det.JsonDetections(bad)
    with pytest.raises(det.DetectorError, match="needs curate.detector_path"):
        det.make_detector(CurateConfig(detector="onnx"))
    good = det.JsonDetections(detections_json(tmp_path / "ok.json", {"t1": {0: [[0, 0, 1, 1]]}}))
    assert good.detect_frames("t1", [Path("0000.jpg"), Path("0001.jpg")]) == [[det.Box(0, 0, 1, 1, 1.0)], []]
    with pytest.raises(det.DetectorError, match="no detections for trajectory 't2'"):
        good.detect_frames("t2", [Path("0000.jpg")])


def test_pitch_spread_quantile_ignores_a_vo_spike():
    pitch = np.zeros(300)
    pitch[100] = 30.0  # one glitch
    assert flt.pitch_spread(pitch) == 30.0
    assert flt.pitch_spread(pitch, 0.01) < 1.0


# ----------------------------------------------------------------------------- ONNX


def constant_model(path: Path, output: np.ndarray, size: int) -> Path:
    """An ONNX graph whose output is ``output`` (plus 0 x the mean of the image, so it reads its input)."""
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    nodes = [helper.make_node("ReduceMean", ["images"], ["mean"], keepdims=0),
             helper.make_node("Mul", ["mean", "zero"], ["nothing"]),
             helper.make_node("Add", ["boxes", "nothing"], ["output0"])]
    graph = helper.make_graph(
        nodes, "tiny_yolo",
        [helper.make_tensor_value_info("images", TensorProto.FLOAT, [1, 3, size, size])],
        [helper.make_tensor_value_info("output0", TensorProto.FLOAT, list(output.shape))],
        initializer=[numpy_helper.from_array(output.astype(np.float32), "boxes"),
                     numpy_helper.from_array(np.zeros((), np.float32), "zero")])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())
    return path


def backends():
    out = ["cv2.dnn"]
    try:
        import onnxruntime  # noqa: F401
    except ImportError:
        return out
    return ["onnxruntime", *out]


@pytest.mark.parametrize("backend", backends())
def test_onnx_end_to_end_layout_maps_boxes_back_to_the_frame(tmp_path, backend):
    size = 64
    rows = np.array([[10, 20, 30, 40, 0.9, 0],  # a person
                     [0, 16, 64, 48, 0.8, 2],  # another class
                     [5, 20, 9, 30, 0.05, 0]])[None]  # below the score floor
    model = constant_model(tmp_path / "v10.onnx", rows, size)
    d = det.OnnxYoloDetector(model, input_size=size, score_min=0.5, backend=backend)
    assert d.backend == backend
    image = np.zeros((48, 96, 3), np.uint8)  # letterboxed: scale 2/3, 16 px of padding on top
    (box,) = d.detect(image)
    np.testing.assert_allclose(box, [15, 6, 45, 36, 0.9], atol=1e-4)


@pytest.mark.parametrize("backend", backends())
def test_onnx_raw_head_layout_takes_the_person_class_and_suppresses_overlaps(tmp_path, backend):
    size = 64
    #                cx  cy   w   h  person other other
    anchors = np.array([[20, 30, 10, 20, 0.9, 0.1, 0.0],
                        [21, 30, 10, 20, 0.8, 0.1, 0.0],  # overlaps the first: suppressed
                        [50, 40, 8, 16, 0.7, 0.0, 0.0],
                        [40, 40, 8, 16, 0.02, 0.95, 0.0]]  # not a person
                       + [[0, 0, 1, 1, 0, 0, 0]] * 4).T[None]  # (1, 4 + 3, 8)
    model = constant_model(tmp_path / "v8.onnx", anchors, size)
    d = det.OnnxYoloDetector(model, input_size=size, score_min=0.5, backend=backend)
    boxes = d.detect(np.zeros((size, size, 3), np.uint8))
    np.testing.assert_allclose(sorted(boxes), [[15, 20, 25, 40, 0.9], [46, 32, 54, 48, 0.7]], atol=1e-4)


def test_onnx_detector_drives_the_crowd_rule_on_real_frames(tmp_path):
    size = 64
    crowd = np.array([[4 * i, 10, 4 * i + 3, 50, 0.9, 0] for i in range(6)], float)[None]
    model = constant_model(tmp_path / "crowd.onnx", crowd, size)
    root = tmp_path / "data"
    write_trajectory(root, "x_crowded", poses_good(), frames=5, image=np.full((36, 64, 3), 90, np.uint8))
    cfg = CurateConfig(detector="onnx", detector_path=str(model), detector_input_size=size)
    report = flt.filter_dataset(root, cfg)
    assert report.rejected == {"x_crowded": "crowd"}
    cache = json.loads((root / flt.CACHE_DIR / "x_crowded.json").read_text())
    assert cache["detector"].startswith("onnx/") and len(cache["frames"]["0004"]) == 6


def test_decode_rejects_an_unknown_output_layout():
    with pytest.raises(det.DetectorError, match=r"output shape \(1, 3, 2\)"):
        det.decode_yolo(np.zeros((1, 3, 2)), score_min=0.5, person_class=0, nms_iou=0.5)


# ----------------------------------------------------------------------------- HOG


def draw_person(img, cx, top, height, colour):
    """A dark standing silhouette (head, torso, arms, legs) ``height`` pixels tall."""
    s = height / 8.0
    cv2.ellipse(img, (cx, int(top + s * 0.6)), (int(s * 0.45), int(s * 0.6)), 0, 0, 360, colour, -1)
    torso = np.array([[cx - s, top + 1.3 * s], [cx + s, top + 1.3 * s], [cx + 0.8 * s, top + 4.2 * s],
                      [cx - 0.8 * s, top + 4.2 * s]], np.int32)
    cv2.fillPoly(img, [torso], colour)
    for sign in (-1, 1):
        cv2.line(img, (int(cx + sign * 0.95 * s), int(top + 1.5 * s)), (int(cx + sign * 1.2 * s), int(top + 4 * s)),
                 colour, max(1, int(0.4 * s)))
        cv2.line(img, (int(cx + sign * 0.4 * s), int(top + 4.2 * s)), (int(cx + sign * 0.6 * s), int(top + 8 * s)),
                 colour, max(1, int(0.55 * s)))


def drawn_scene(seed):
    """360 x 640: 2 to 6 silhouettes of random size and place over a noisy grey background."""
    rng = np.random.default_rng(seed)
    img = np.full((360, 640, 3), rng.integers(150, 230), np.uint8)
    for _ in range(rng.integers(2, 7)):
        draw_person(img, int(rng.integers(60, 580)), int(rng.integers(0, 120)), int(rng.integers(140, 240)),
                    tuple(int(c) for c in rng.integers(0, 90, 3)))
    return np.clip(img.astype(int) + rng.integers(-15, 15, img.shape), 0, 255).astype(np.uint8)


# cv2.HOGDescriptor().detectMultiScale(image, winStride=(8, 8), padding=(8, 8), scale=1.05) with the
# default people detector, OpenCV 4.10.0 (opencv-python-headless, a separate venv): rects x y w h, weights
OPENCV4_BOXES = {
    0: ([[484, 37, 156, 312], [131, 56, 151, 301]], [1.0006058937869966, 0.9140158533118665]),
    4: ([[185, 83, 99, 197], [370, 94, 136, 266], [288, 0, 154, 289]],  # the last two cut to the image
        [1.3372470643371344, 1.2712827464565635, 0.9246065751649439]),
}


@pytest.mark.parametrize("seed", [0, 4])
def test_hog_port_gives_opencv4s_boxes(seed):
    from urbannav_jax.curate.hog import HogPeople

    rects, weights = HogPeople().detect(drawn_scene(seed))
    want_rects, want_weights = OPENCV4_BOXES[seed]
    order = np.argsort(rects[:, 0])
    want = np.argsort(np.asarray(want_rects)[:, 0])
    np.testing.assert_array_equal(rects[order], np.asarray(want_rects)[want])
    np.testing.assert_allclose(weights[order], np.asarray(want_weights)[want], atol=1e-4)


def test_hog_detector_returns_boxes():
    """The default detector: OpenCV's HOG where OpenCV has it, else the port; boxes as frame corners."""
    detector = det.HogDetector()
    assert detector.backend == ("opencv" if hasattr(cv2, "HOGDescriptor") else "numpy")
    boxes = detector.detect(drawn_scene(0))
    assert sorted((b.x1, b.y1, b.x2, b.y2) for b in boxes) == [(131, 56, 282, 357), (484, 37, 640, 349)]
    assert all(isinstance(b, det.Box) and b.score > 0.5 for b in boxes)
    assert detector.detect(np.full((150, 200, 3), 200, np.uint8)) == []
