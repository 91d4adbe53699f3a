"""build-dataset end to end: generated videos + TUM poses + the fake VLM -> a dataset that the official
validator accepts, resumed after an interruption; (slow) that extraction and a few training steps consume."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
from fake_vlm import KIOSK, FakeVlm

from urbannav_jax.config import CurateConfig
from urbannav_jax.curate import build
from urbannav_jax.curate.vlm import VlmConfigError, VlmUnavailable
from urbannav_jax.errors import UserError
from urbannav_jax.official.validate import validate_dataset

SIZE = (72, 128)  # h, w: the tiny DINOv2 crop (56, 112) fits
FPS, SECONDS, CLIP = 5, 80, 40  # two 40 s clips a video
VIDEOS = ("walkA", "walkB")
CROWDED = "walkB_0001"


def write_video(path: Path, seed: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, SIZE[::-1])
    assert writer.isOpened()
    yy, xx = np.mgrid[: SIZE[0], : SIZE[1]]
    for i in range(FPS * SECONDS):  # a drifting striped scene: compresses well, differs frame to frame
        shade = (127 + 100 * np.sin((xx + 2 * i + 17 * seed) / 9.0) * np.cos(yy / 7.0)).astype(np.uint8)
        writer.write(np.dstack([shade, np.roll(shade, i % 11, axis=1), np.full(SIZE, 40 * seed, np.uint8)]))
    writer.release()


def write_tum(path: Path) -> None:
    """A walk along the camera's +z at 0.5 units a second, 5 Hz, seconds stamps, identity rotation."""
    t = np.arange(0, SECONDS + 0.01, 0.2)
    rows = np.zeros((t.size, 8))
    rows[:, 0], rows[:, 1], rows[:, 3], rows[:, 7] = t, 0.05 * np.sin(t / 5), 0.5 * t, 1.0
    np.savetxt(path, rows, fmt="%.6f")


def curate_cfg(detections: Path) -> CurateConfig:
    return dataclasses.replace(CurateConfig(), traj_clip_seconds=float(CLIP), detector="json",
                               detector_path=str(detections), vlm_concurrency=4, vlm_retries=1,
                               vlm_backoff_s=0.0, vlm_backoff_max_s=0.0, vlm_timeout_s=10.0)


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    root = tmp_path_factory.mktemp("build")
    (root / "videos").mkdir()
    (root / "poses").mkdir()
    for seed, name in enumerate(VIDEOS):
        write_video(root / "videos" / f"{name}.avi", seed)
        write_tum(root / "poses" / f"{name}.txt")
    crowd = {f"{i:04d}": [[0, 0, 10, 20, 0.9]] * 6 for i in range(4)}  # 6 people in 4 frames: rejected
    detections = {f"{v}_{c:04d}": {} for v in VIDEOS for c in range(2)} | {CROWDED: crowd}
    (root / "detections.json").write_text(json.dumps(detections))
    return root


@pytest.fixture(scope="module")
def built(inputs):
    """Build once, interrupted after the first annotated clip, then resumed."""
    out = inputs / "data"
    options = build.BuildOptions(inputs / "videos", inputs / "poses", out, size=None)
    cfg = curate_cfg(inputs / "detections.json")
    with FakeVlm() as vlm:
        options = dataclasses.replace(options, vlm_url=vlm.url)
        first: list[str] = []

        def interrupt(line: str) -> None:
            first.append(line)
            if line.startswith("annotate: walkA_0000"):
                raise KeyboardInterrupt  # stands in for a killed run

        with pytest.raises(KeyboardInterrupt):
            build.build_dataset(options, cfg, log=interrupt)
        requests_first = vlm.requests
        second: list[str] = []
        result = build.build_dataset(options, cfg, log=second.append)
        return {"out": out, "first": first, "second": second, "result": result, "cfg": cfg, "options": options,
                "requests": (requests_first, vlm.requests - requests_first)}


def test_build_runs_the_stages_and_resumes_where_it_stopped(built):
    r, first, second = built["result"], built["first"], built["second"]
    assert r.clips == ["walkA_0000", "walkA_0001", "walkB_0000", "walkB_0001"] == r.with_poses
    assert r.kept == ["walkA_0000", "walkA_0001", "walkB_0000"]
    # 11 frames asked a clip (19, 21 .. 39), the kiosk kept and passed on 7: 18 questions a clip
    assert r.annotated == r.kept and r.instructions == 21 and r.failures == 0
    # the first run stopped after one clip's labels (questions already in flight for the next clips were
    # answered and cached); the resumed run asked only the rest: no question was asked twice
    first_requests, second_requests = built["requests"]
    assert first_requests >= 18 and second_requests > 0 and first_requests + second_requests == 3 * 18
    assert any(line.startswith("clips: walkA.avi") for line in first)
    assert not any(line.startswith(("clips: walkA.avi", "poses: walkA:", "filter: pitch")) for line in second)
    assert any("filter: kept 3 of 4" in line for line in second)
    assert r.split_file.read_text().split() == r.kept
    report = json.loads((built["out"] / "filter_report.json").read_text())
    assert report["kept"] == r.kept and report["rejected"] == {CROWDED: "crowd"}  # written beside the dataset
    labels = json.loads((built["out"] / "walkA_0000" / "label.json").read_text())
    assert sorted(labels) == ["0019", "0021", "0023", "0025", "0027", "0029", "0031"]
    assert KIOSK in labels["0019"][0]["prompt"] and labels["0019"][0]["distance"] == pytest.approx(9.8, abs=0.05)
    assert not (built["out"] / CROWDED / "label.json").exists()


def test_the_official_validator_accepts_the_built_dataset(built):
    report = validate_dataset(built["out"], built["result"].split_file, check_images="decode")
    assert report.good == built["result"].annotated and not report.bad


def test_a_finished_build_reruns_without_work(built):
    with FakeVlm() as vlm:
        options = dataclasses.replace(built["options"], vlm_url=vlm.url)
        lines: list[str] = []
        result = build.build_dataset(options, built["cfg"], log=lines.append)
        assert vlm.requests == 0 and result == built["result"]


def test_bad_inputs_fail_before_any_stage(inputs, tmp_path):
    cfg = curate_cfg(inputs / "detections.json")
    options = build.BuildOptions(inputs / "videos", inputs / "poses", tmp_path / "out", vlm_url="http://127.0.0.1:9")
    with pytest.raises(build.BuildError, match="no video files"):
        build.build_dataset(dataclasses.replace(options, videos_dir=inputs / "poses"), cfg)
    empty = tmp_path / "no_poses"
    empty.mkdir()
    with pytest.raises(build.BuildError, match="expected one pose file for video walkA"):
        build.build_dataset(dataclasses.replace(options, poses_dir=empty), cfg)
    with pytest.raises(VlmConfigError, match="curate.vlm_url"):
        build.build_dataset(dataclasses.replace(options, vlm_url=None), cfg)
    with pytest.raises(VlmUnavailable, match="curate.vlm_url: cannot reach http://127.0.0.1:9/v1/models"):
        build.build_dataset(options, cfg)  # nothing listens on port 9: no clip is cut for a VLM that is not there
    with pytest.raises(build.BuildError, match="not a directory"):
        build.main([str(tmp_path / "missing"), "--poses", str(empty), "--out", str(tmp_path / "o"), "--vlm", "http://x"])
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("change,match", [
    (dict(frame_step=0), "--frame-step: expected a whole number >= 1, got 0"),
    (dict(frame_offset=-3), "--frame-offset: expected a whole number >= 0"),
    (dict(fps=-1.0), "--fps: expected frames a second > 0"),
    (dict(min_clip_seconds=float("nan")), "--min-clip-seconds: expected a number of seconds >= 0"),
    (dict(time_unit="frames"), "walkA.txt: --time-unit frames: pass the frame rate"),
])
def test_bad_numbers_fail_before_any_stage(inputs, tmp_path, change, match):
    options = build.BuildOptions(inputs / "videos", inputs / "poses", tmp_path / "out", vlm_url="http://127.0.0.1:9")
    with pytest.raises(UserError, match=match):
        build.build_dataset(dataclasses.replace(options, **change), curate_cfg(inputs / "detections.json"))
    assert not (tmp_path / "out").exists()


def test_a_bad_pose_file_or_a_foreign_output_folder_fails_before_any_stage(inputs, tmp_path):
    cfg = curate_cfg(inputs / "detections.json")
    poses = tmp_path / "poses"
    poses.mkdir()
    for name in VIDEOS:
        (poses / f"{name}.txt").write_text((inputs / "poses" / f"{name}.txt").read_text())
    (poses / "walkB.txt").write_text("0 0 0 0 0 0 0 1\nabc def\n")
    options = build.BuildOptions(inputs / "videos", poses, tmp_path / "out", vlm_url="http://127.0.0.1:9")
    with pytest.raises(UserError, match="walkB.txt: line 2: expected 8 fields"):
        build.build_dataset(options, cfg)
    assert not (tmp_path / "out").exists()  # walkA's clips were not cut first

    options = dataclasses.replace(options, poses_dir=inputs / "poses")
    (tmp_path / "a_file").write_text("keep")
    with pytest.raises(build.BuildError, match="a_file: --out exists and is not a folder"):
        build.build_dataset(dataclasses.replace(options, out=tmp_path / "a_file"), cfg)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    with pytest.raises(build.BuildError, match="foreign: --out is not empty and not an earlier build-dataset"):
        build.build_dataset(dataclasses.replace(options, out=foreign), cfg)
    assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    assert (tmp_path / "a_file").read_text() == "keep"


@pytest.mark.slow
def test_extraction_and_training_consume_the_built_dataset(built, tmp_path):
    from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

    from urbannav_jax.cli import train_main
    from urbannav_jax.extract.cli import main as extract_main

    split = str(built["result"].split_file)
    stores = tmp_path / "stores" / "built"
    code = extract_main(["--data", str(built["out"]), "--split", f"train={split}", "--split", f"test_seen={split}",
                         "--split", f"test_unseen={split}", "--text-encoder", str(write_tiny_clip_text(tmp_path / "t")),
                         "--vision-encoder", str(write_tiny_dinov2(tmp_path / "v")), "--out", str(stores),
                         "--crop", "56,112", "--resize", "none", "--batch-size", "16", "--workers", "2",
                         "--no-progress"])
    assert code == 0
    train_main(["data.root=" + str(stores.parent), "data.dataset=" + stores.name, "train.steps=1",
                "train.log_every=1", "train.batch_size=4", "train.controls=[]", "train.progress=false",
                "data.val_fraction=0", f"train.run_dir={tmp_path}", "train.name=built", "model.attn_dim=32",
                "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8", "optim.warmup_steps=0",
                "eval.batch_size=8"])
    results = json.loads((tmp_path / "built" / "results.json").read_text())
    assert results["steps"] == 1
    assert all(split["num_samples"] > 0 and np.isfinite(split["exact"]["ADE"]) for split in results["splits"].values())
