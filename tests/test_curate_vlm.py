"""VLM annotation: reply parsing, the distance estimate, the client (retries, timeouts, backoff, cache)
and label.json, against a local fake endpoint (tests/fake_vlm.py). Waits are injected or tiny."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
from fake_vlm import KIOSK, FakeVlm

from urbannav_jax.config import CurateConfig
from urbannav_jax.curate import annotate as an
from urbannav_jax.curate.vlm import (
    ReplyError,
    VlmClient,
    VlmConfigError,
    VlmFailure,
    VlmSettings,
    VlmUnavailable,
    user_message,
)
from urbannav_jax.official.layout import parse_labels

H, W = 90, 160
STEP = 0.5  # pose units a second; metric_scale makes it 1.4 m


def write_walk(directory: Path, n_frames: int = 40, seed: int = 0) -> Path:
    """A straight walk along the camera's +z at STEP units a second: 1 FPS frames, 5 Hz poses."""
    directory.mkdir(parents=True)
    rng = np.random.default_rng(seed)
    for i in range(n_frames):
        cv2.imwrite(str(directory / f"{i:04d}.jpg"), rng.integers(0, 255, (H, W, 3), dtype=np.uint8))
    t = np.arange(n_frames * 5) / 5.0
    rows = np.zeros((t.size, 8))
    rows[:, 0], rows[:, 3], rows[:, 7] = t, STEP * t, 1.0
    np.savetxt(directory / "traj_data.txt", rows, fmt="%.6f")
    return directory


def settings(url: str, **kw) -> VlmSettings:
    base = dict(url=url, model="fake", timeout_s=5.0, retries=2, backoff_s=0.0, backoff_max_s=0.0, concurrency=2)
    return VlmSettings(**{**base, **kw})


def ask_landmarks(client: VlmClient, jpeg: bytes = b"\xff\xd8jpeg") -> list[an.Landmark]:
    text = an.fill(an.load_prompts().landmarks, width=W, height=H, max_landmarks=3)
    return client.ask(user_message(text, jpeg), lambda r: an.parse_landmarks(r, W, H))


# ----------------------------------------------------------------------------- parsing


def test_replies_parse_bare_or_fenced_and_boxes_are_checked():
    good = {"landmarks": [{"name": " red  post box ", "bbox": [10, 20, 30, 40], "confidence": 0.7}]}
    for text in (json.dumps(good), "Sure:\n```json\n" + json.dumps(good) + "\n```", "```\n" + json.dumps(good) + "```"):
        assert an.parse_landmarks(text, W, H) == [an.Landmark("red post box", (10.0, 20.0, 30.0, 40.0), 0.7)]
    assert an.parse_landmarks('{"landmarks": []}', W, H) == []
    # a box up to 2% of the side outside is clipped (Qwen2.5-VL answers on its slightly larger resized input)
    slack = {"landmarks": [{"name": "kiosk", "bbox": [-2, 0, W + 3, H], "confidence": 1}]}
    assert an.parse_landmarks(json.dumps(slack), W, H)[0].bbox == (0.0, 0.0, float(W), float(H))
    bad = [("The image shows a street.", "not JSON"), ('{"landmark": []}', "landmarks"),
           ("```json\n{}\n```\n```json\n{}\n```", "2 fenced"),
           ('{"landmarks": [{"name": "", "bbox": [1, 2, 3, 4], "confidence": 0.5}]}', "name"),
           ('{"landmarks": [{"name": "x", "bbox": [1, 2, 3], "confidence": 0.5}]}', "bbox"),
           ('{"landmarks": [{"name": "x", "bbox": [30, 2, 10, 4], "confidence": 0.5}]}', "x1 < x2"),
           ('{"landmarks": [{"name": "x", "bbox": [1, 2, 500, 4], "confidence": 0.5}]}', "inside"),
           ('{"landmarks": [{"name": "x", "bbox": [1, 2, 3, 4], "confidence": 1.5}]}', "[0, 1]"),
           ('{"landmarks": [{"name": "x", "bbox": [1, 2, 3, 4], "confidence": "high"}]}', "finite number"),
           ('{"landmarks": [{"name": "x", "bbox": [1, 2, 3, NaN], "confidence": 0.5}]}', "finite number")]
    for text, message in bad:
        with pytest.raises(ReplyError, match=message.replace("[", r"\[").replace("]", r"\]")):
            an.parse_landmarks(text, W, H)
    assert an.parse_instruction('{"instruction": "Walk to the  red post box\\n ahead."}') == \
        "Walk to the red post box ahead."
    for text in ('{"instruction": "Go."}', '{"instruction": 3}', '["Walk to the box"]'):
        with pytest.raises(ReplyError):
            an.parse_instruction(text)
    assert an.is_movable("parked car") and an.is_movable("Man with dog") and not an.is_movable("carved statue")


def test_prompts_fill_only_their_fields_and_a_prompts_folder_overrides(tmp_path):
    prompts = an.load_prompts()
    text = an.fill(prompts.instruction, width=W, height=H, name="red post box", x1=1, y1=2, x2=3, y2=4)
    assert '"red post box" in the box [1, 2, 3, 4]' in text and '{"instruction": ' in text  # JSON braces kept
    with pytest.raises(an.AnnotateError, match="landmarks.txt: prompt file missing"):
        an.load_prompts(tmp_path)
    (tmp_path / "landmarks.txt").write_text("L {width}")
    (tmp_path / "instruction.txt").write_text("I {name}")
    assert an.load_prompts(tmp_path) == an.Prompts("L {width}", "I {name}")
    (tmp_path / "instruction.txt").write_bytes("I {name} caf\u00e9".encode("latin-1"))  # a Windows editor's save
    with pytest.raises(an.AnnotateError, match=r"instruction.txt: prompt file is not UTF-8 text \(byte 12") as e:
        an.load_prompts(tmp_path)
    assert "\n" not in str(e.value)


# ----------------------------------------------------------------------------- distance


def test_distance_is_the_path_walked_to_the_pose_nearest_the_landmark():
    poses = np.zeros((40, 7))
    poses[:, 2], poses[:, 6] = np.arange(40.0), 1.0  # 1 unit a second along +z, camera looking along +z
    # straight ahead, 10 m deep (a 2 m landmark whose box is f * 2 / 10 px tall)
    focal = (W / 2) / math.tan(math.radians(70) / 2)
    box = (W / 2 - 5, 30, W / 2 + 5, 30 + focal * 2 / 10)
    depth = an.box_depth_m(box, W, 70, 2.0)
    assert depth == pytest.approx(10.0) and an.bearing_rad(box, W, 70) == pytest.approx(0.0)
    p = an.passing_point(poses, 5, 0.0, depth, 10.0)
    assert (p.frame, p.distance, p.offset) == (15, pytest.approx(10.0), pytest.approx(0.0))
    # 45 degrees right, 4 m: the landmark at (2.83, 2.83); the nearest pose on the straight path is z = 3
    p = an.passing_point(poses, 5, math.pi / 4, 4.0, 10.0)
    assert p.frame == 8 and p.distance == pytest.approx(3.0) and p.offset == pytest.approx(math.hypot(2.83, 0.17), 0.01)
    assert an.passing_point(poses, 5, math.pi / 4, 4.0, 2.0) is None  # the path never comes within 2 m
    assert an.passing_point(poses, 35, 0.0, 10.0, 10.0) is None  # still approaching at the last pose
    # the scale turns pose units into metres: at 0.5 units a second and 1.4 m/s, 2.8 m per unit
    scale = an.metric_scale(poses * np.array([0.5, 0.5, 0.5, 1, 1, 1, 1]), 1.4)
    assert scale == pytest.approx(2.8)
    assert an.metric_scale(poses, 0.0) == 1.0


# ----------------------------------------------------------------------------- client


def test_good_malformed_and_always_malformed_replies(tmp_path):
    with FakeVlm() as vlm:
        client = VlmClient(settings(vlm.url))
        assert [lm.name for lm in ask_landmarks(client)] == [KIOSK, "faint sign", "parked car"]
        assert vlm.requests == 1 and client.stats.retries == 0
        vlm.plan.extend(["malformed", "bad_box", "fenced"])
        assert len(ask_landmarks(client, b"other")) == 3
        assert vlm.requests == 4 and client.stats.retries == 2
        vlm.default = "malformed"
        with pytest.raises(VlmFailure, match="malformed reply: not JSON.*after 3 tries") as info:
            ask_landmarks(client, b"third")
        assert vlm.requests == 7 and info.value.attempts == 3 and "street" in info.value.reply
        vlm.plan.append("not_chat")
        vlm.default = "good"
        ask_landmarks(client, b"fourth")
        assert vlm.requests == 9


def test_timeouts_and_server_errors_are_retried_with_capped_exponential_backoff():
    waits = []
    with FakeVlm() as vlm:
        client = VlmClient(settings(vlm.url, timeout_s=0.3, retries=4, backoff_s=1.0, backoff_max_s=3.0),
                           sleep=waits.append, seed=0)
        vlm.plan.extend(["slow:1.5", "429", "500", "500"])
        ask_landmarks(client)
        assert vlm.requests == 5 and client.stats.retries == 4
        # attempt a waits min(3, 2**a) * jitter in [0.5, 1]
        for a, w in enumerate(waits):
            assert 0.5 * min(3.0, 2.0 ** a) <= w <= min(3.0, 2.0 ** a)
        assert len(waits) == 4
        vlm.plan.extend(["404"])  # not retryable: fails at once
        with pytest.raises(VlmFailure, match="HTTP 404"):
            ask_landmarks(client, b"x")
        assert vlm.requests == 6
    # a server that is gone: connection refused, retried, then a failure naming it
    client = VlmClient(settings(vlm.url, retries=1))
    with pytest.raises(VlmFailure, match="connection failed"):
        ask_landmarks(client)
    assert client.stats.requests == 2


def test_the_cache_answers_a_second_run_without_requests(tmp_path):
    with FakeVlm() as vlm:
        first = VlmClient(settings(vlm.url), tmp_path / "cache")
        a = ask_landmarks(first)
        second = VlmClient(settings(vlm.url), tmp_path / "cache")
        assert ask_landmarks(second) == a and vlm.requests == 1 and second.stats.cache_hits == 1
        # the key covers the image bytes, the model and the sampling parameters
        ask_landmarks(second, b"another image")
        ask_landmarks(VlmClient(settings(vlm.url, temperature=0.7), tmp_path / "cache"))
        assert vlm.requests == 3
        # a reply that never parsed is not cached
        vlm.default = "malformed"
        with pytest.raises(VlmFailure):
            ask_landmarks(second, b"bad")
        vlm.default = "good"
        ask_landmarks(second, b"bad")
        assert vlm.requests == 7


def test_settings_come_from_the_config_and_bad_ones_fail_first(monkeypatch):
    cfg = CurateConfig()
    with pytest.raises(VlmConfigError, match="curate.vlm_url: no VLM endpoint"):
        VlmSettings.from_config(cfg)
    with pytest.raises(VlmConfigError, match="expected an http"):
        VlmSettings.from_config(cfg, "localhost:8000")
    s = VlmSettings.from_config(cfg, "http://h:8000/v1/")
    assert s.endpoint == "http://h:8000/v1/chat/completions" and s.model == "Qwen/Qwen2.5-VL-72B-Instruct"
    cfg = dataclasses.replace(cfg, vlm_api_key_env="URBANNAV_TEST_KEY")
    monkeypatch.delenv("URBANNAV_TEST_KEY", raising=False)
    with pytest.raises(VlmConfigError, match="URBANNAV_TEST_KEY is not set"):
        VlmSettings.from_config(cfg, "http://h")
    monkeypatch.setenv("URBANNAV_TEST_KEY", "k")
    assert VlmSettings.from_config(cfg, "http://h").api_key == "k"


# ----------------------------------------------------------------------------- label.json


def _cfg(**kw) -> CurateConfig:
    base = dict(vlm_retries=1, vlm_backoff_s=0.0, vlm_backoff_max_s=0.0, vlm_concurrency=2, vlm_timeout_s=5.0)
    return dataclasses.replace(CurateConfig(), **{**base, **kw})


def test_annotation_writes_official_labels_resumes_and_records_failures(tmp_path):
    data = tmp_path / "data"
    write_walk(data / "walk_0000")
    write_walk(data / "walk_0001", seed=1)
    with FakeVlm() as vlm:
        vlm.delay_s = 0.01
        report = an.annotate_dataset(data, _cfg(), url=vlm.url, traj_ids=["walk_0000"], log=lambda _: None)
        t = report.trajectories[0]
        # frames 19, 21, .., 39: the kiosk ~10 m ahead is passed 7 poses later at 1.4 m/s; from frame 33 on the
        # clip ends first (not passed)
        assert t.frames_asked == 11 and t.proposed == 33 and t.low_confidence == 11 and t.movable == 11
        assert t.not_passed == 4 and t.instructions == 7 and t.goals == 7 and not t.failures
        assert vlm.requests == 11 + 7 == report.requests and vlm.max_in_flight <= 2
        entries, problems = parse_labels(data / "walk_0000" / "label.json", "walk_0000")
        assert not problems and [e.t_g for e in entries] == [19, 21, 23, 25, 27, 29, 31]
        e = entries[0]
        assert KIOSK in e.prompt and e.bbox == pytest.approx((88.0, 36.0, 104.0, 58.5))
        assert e.distance == pytest.approx(7 * 1.4, abs=1e-3)
        record = json.loads((data / an.ANNOTATIONS / "walk_0000.json").read_text())
        assert record["instructions"] == 7 and {d["reason"] for d in record["dropped"]} == {
            "low_confidence", "movable", "not_passed"}

        # resume: a trajectory with label.json is skipped; the other one runs
        vlm.requests = 0
        vlm.default = "malformed"
        vlm.plan.extend(["good"] * 4)  # one at a time: frames 19 and 21 (landmarks, instruction) are good
        report = an.annotate_dataset(data, _cfg(vlm_concurrency=1), url=vlm.url, log=lambda _: None)
        assert report.skipped == ["walk_0000"] and len(report.trajectories) == 1
        t = report.trajectories[0]
        failures = json.loads((data / an.ANNOTATIONS / "walk_0001.failures.json").read_text())
        assert len(failures) == len(t.failures) == report.failures == 9  # frames 23 .. 39
        assert all(f["attempts"] == 2 and f["reason"].startswith("malformed reply") for f in failures)
        labels = json.loads((data / "walk_0001" / "label.json").read_text())
        assert sorted(labels) == ["0019", "0021"]  # a failed question is never a label
        assert vlm.requests == 4 + 2 * 9

        # an interrupted run (labels lost) asks nothing twice: every good reply is cached
        (data / "walk_0000" / "label.json").unlink()
        vlm.requests = 0
        report = an.annotate_dataset(data, _cfg(), url=vlm.url, log=lambda _: None)
        assert vlm.requests == 0 and report.cache_hits == 18
        assert parse_labels(data / "walk_0000" / "label.json", "walk_0000")[0] == entries


def test_annotate_cli_bad_input_is_one_line(tmp_path):
    with pytest.raises(an.AnnotateError, match="not a directory"):
        an.main([str(tmp_path / "missing"), "--vlm", "http://127.0.0.1:9"])
    (tmp_path / "walk_0000").mkdir()
    with pytest.raises(an.AnnotateError, match="traj_data.txt: missing"):
        an.main([str(tmp_path), "--vlm", "http://127.0.0.1:9"])
    with pytest.raises(VlmConfigError, match="curate.vlm_url"):
        an.main([str(tmp_path)])


def test_an_endpoint_that_cannot_answer_fails_before_the_first_question(tmp_path):
    data = tmp_path / "data"
    write_walk(data / "walk_0000")
    with FakeVlm() as vlm:
        dead = vlm.url  # the port is closed once the server stops
    with pytest.raises(VlmUnavailable, match=r"^curate.vlm_url: cannot reach http://127.0.0.1:\d+/v1/models \("):
        an.annotate_dataset(data, _cfg(), url=dead, log=lambda _: None)
    with FakeVlm() as vlm:
        vlm.models = ["some/other-model"]
        with pytest.raises(VlmUnavailable, match=r"curate.vlm_model: 'Qwen/Qwen2.5-VL-72B-Instruct' is not served "
                                                 r"at .* \(it serves 'some/other-model'\)"):
            an.annotate_dataset(data, _cfg(), url=vlm.url, log=lambda _: None)
        assert vlm.requests == 0
        vlm.models = None  # a server without the model list is asked the questions themselves
        report = an.annotate_dataset(data, _cfg(), url=vlm.url, log=lambda _: None)
        assert report.failures == 0 and vlm.requests > 0
    assert not list((data / "walk_0000").glob("*.tmp"))


def test_annotate_cli_with_an_unreachable_endpoint_is_one_line_and_exit_2(tmp_path):
    import subprocess
    import sys

    data = tmp_path / "data"
    write_walk(data / "walk_0000")
    with FakeVlm() as vlm:
        dead = vlm.url
    before = sorted(p.relative_to(data) for p in data.rglob("*"))
    proc = subprocess.run([sys.executable, "-m", "urbannav_jax.curate.annotate", str(data), "--vlm", dead],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: curate.vlm_url: cannot reach "), proc.stderr
    assert sorted(p.relative_to(data) for p in data.rglob("*")) == before
