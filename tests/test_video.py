"""Walking videos -> official clip folders (urbannav_jax.official.video)."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from urbannav_jax.official import video
from urbannav_jax.official.layout import frame_name
from urbannav_jax.official.video import VideoError, split_video

SIZE = (48, 64)  # h, w


def _write_video(path: Path, fps: float, n_frames: int, fourcc: str = "MJPG") -> Path:
    """Frame i is a flat colour encoding i in two base-16 digits (B low, G high)."""
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, SIZE[::-1])
    assert writer.isOpened(), f"this OpenCV build cannot write {fourcc}"
    for i in range(n_frames):
        writer.write(np.full((*SIZE, 3), ((i % 16) * 16 + 8, (i // 16) * 16 + 8, 128), np.uint8))
    writer.release()
    return path


def _source_index(image: np.ndarray) -> int:
    b, g, _ = image.reshape(-1, 3).mean(axis=0)
    return int(round((b - 8) / 16)) + 16 * int(round((g - 8) / 16))


def _clips(out: Path, ids: list[str]) -> list[list[int]]:
    """Source frame index of every written frame, per clip; checks the file names."""
    picked = []
    for clip in ids:
        names = sorted(os.listdir(out / clip))
        assert names == [frame_name(k) for k in range(len(names))]
        picked.append([_source_index(cv2.imread(str(out / clip / n))) for n in names])
    return picked


def _nearest(fps: float, n_frames: int, times) -> list[int]:
    return [int(np.argmin(np.abs(np.arange(n_frames) / fps - t))) for t in times]


def test_30fps_clips_naming_and_frames(tmp_path):
    path = _write_video(tmp_path / "walk-Ab_1.mp4", 30, 7 * 30, fourcc="mp4v")
    ids = split_video(path, tmp_path / "out", clip_seconds=2, min_clip_seconds=1)
    assert ids == [f"walk-Ab_1_{c:04d}" for c in range(4)]
    # as the authors' stride-30 extraction: frame 30 k, clip c starting at 2 c seconds
    assert _clips(tmp_path / "out", ids) == [[0, 30], [60, 90], [120, 150], [180]]
    assert sorted(os.listdir(tmp_path / "out")) == ids  # no staging folder left


@pytest.mark.parametrize("fps, timestamps", [(25, "fps"), (24, "stream"), (29.97, "fps")])
def test_other_frame_rates_pick_the_frame_nearest_each_second(tmp_path, fps, timestamps):
    n = int(5.5 * fps)
    path = _write_video(tmp_path / "v.avi", fps, n)
    ids = split_video(path, tmp_path / "out", clip_seconds=2, min_clip_seconds=1.2,
                      timestamps=timestamps)
    duration = n / fps
    expected = _nearest(fps, n, [t for t in range(6) if t < duration])
    assert ids == ["v_0000", "v_0001", "v_0002"]  # the tail (4 s .. 5.5 s) is 1.5 s >= 1.2 s
    assert sum(_clips(tmp_path / "out", ids), []) == expected
    assert expected[1] == round(fps)  # 24 and 25 FPS: no stride drift


def test_last_short_clip_follows_min_clip_seconds(tmp_path):
    path = _write_video(tmp_path / "v.avi", 25, 7 * 25)  # 7 s: tail of 1 s after 3 clips of 2 s
    kept = split_video(path, tmp_path / "a", clip_seconds=2, min_clip_seconds=1.0)
    dropped = split_video(path, tmp_path / "b", clip_seconds=2, min_clip_seconds=1.5)
    default = split_video(path, tmp_path / "c", clip_seconds=2)  # 18 s default drops it
    authors = split_video(path, tmp_path / "d", clip_seconds=2, min_clip_seconds=0)
    assert kept == authors == ["v_0000", "v_0001", "v_0002", "v_0003"]
    assert dropped == default == ["v_0000", "v_0001", "v_0002"]
    assert sorted(os.listdir(tmp_path / "b")) == dropped
    assert len(os.listdir(tmp_path / "a" / "v_0003")) == 1


def test_fps_out_and_resize(tmp_path):
    path = _write_video(tmp_path / "v.avi", 30, 60)
    ids = split_video(path, tmp_path / "out", clip_seconds=1, fps_out=2, size=(24, 32),
                      min_clip_seconds=0)
    assert _clips(tmp_path / "out", ids) == [[0, 15], [30, 45]]
    assert cv2.imread(str(tmp_path / "out" / ids[0] / "0000.jpg")).shape == (24, 32, 3)
    with pytest.raises(ValueError, match="whole number"):
        split_video(path, tmp_path / "x", clip_seconds=1.5, fps_out=1)
    with pytest.raises(ValueError, match="exceeds"):
        split_video(path, tmp_path / "x", fps_out=60)


def test_existing_clips_need_overwrite(tmp_path):
    path = _write_video(tmp_path / "v.avi", 25, 50)
    assert split_video(path, tmp_path / "out", clip_seconds=1) == ["v_0000", "v_0001"]
    with pytest.raises(FileExistsError, match="v_0000"):
        split_video(path, tmp_path / "out", clip_seconds=1)
    (tmp_path / "out" / "v_0000" / "stale.jpg").write_bytes(b"x")
    assert split_video(path, tmp_path / "out", clip_seconds=1, overwrite=True) == ["v_0000", "v_0001"]
    assert not (tmp_path / "out" / "v_0000" / "stale.jpg").exists()


@pytest.mark.parametrize("name, payload, error, message", [
    ("random.mp4", os.urandom(4096), VideoError, "could not open"),
    ("empty.avi", b"", VideoError, r"empty file"),
])
def test_unreadable_files_name_the_file(tmp_path, name, payload, error, message):
    path = tmp_path / name
    path.write_bytes(payload)
    with pytest.raises(error, match=message) as e:
        split_video(path, tmp_path / "out")
    assert str(path) in str(e.value)
    assert not (tmp_path / "out").exists()  # refused before anything is created
    with pytest.raises(FileNotFoundError, match="nope.mp4"):
        split_video(tmp_path / "nope.mp4", tmp_path / "out")


def test_truncated_video_is_an_error_and_leaves_nothing(tmp_path):
    path = _write_video(tmp_path / "v.avi", 30, 150)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # the AVI header still says 150 frames
    with pytest.raises(VideoError, match=r"v\.avi: decoded \d+ of the 150 frames"):
        split_video(path, tmp_path / "out", clip_seconds=1)
    assert os.listdir(tmp_path / "out") == []  # no clip, no staging folder
    ids = split_video(path, tmp_path / "out", clip_seconds=1, allow_truncated=True)
    assert 1 <= len(ids) < 5


class _FakeCapture:
    """Stands in for cv2.VideoCapture to produce headers no real encoder writes."""

    def __init__(self, fps: float, frames: int):
        self.fps, self.frames = fps, frames

    def isOpened(self):
        return True

    def get(self, prop):
        return {cv2.CAP_PROP_FPS: self.fps, cv2.CAP_PROP_FRAME_COUNT: 0}.get(prop, 0)

    def read(self):
        return False, None

    def release(self):
        pass


@pytest.mark.parametrize("fps, message", [(0.0, "frame rate"), (float("nan"), "frame rate"),
                                          (-1.0, "frame rate"), (30.0, "no frame could be decoded")])
def test_bad_headers_and_empty_streams(tmp_path, monkeypatch, fps, message):
    path = tmp_path / "odd.mp4"
    path.write_bytes(b"not empty")
    monkeypatch.setattr(video.cv2, "VideoCapture", lambda _: _FakeCapture(fps, 0))
    with pytest.raises(VideoError, match=message) as e:
        split_video(path, tmp_path / "out")
    assert str(path) in str(e.value)


def test_unsafe_video_id(tmp_path):
    path = _write_video(tmp_path / "my walk.avi", 25, 25)
    with pytest.raises(ValueError, match="video id 'my walk'"):
        split_video(path, tmp_path / "out")
    assert split_video(path, tmp_path / "out", video_id="my_walk", min_clip_seconds=0) == [
        "my_walk_0000"]


def test_cli(tmp_path, capsys):
    good = _write_video(tmp_path / "g.avi", 25, 100)
    bad = tmp_path / "b.mp4"
    bad.write_bytes(os.urandom(1000))
    out = tmp_path / "out"
    args = ["--out", str(out), "--clip-seconds", "2", "--min-clip-seconds", "0"]
    # every video is opened before the first is split: a corrupt one among them is one line, no clip
    with pytest.raises(video.VideoError, match=r"b.mp4: OpenCV could not open the video"):
        video.main([str(good), str(bad), *args])
    assert not out.exists()
    for bad_args, match in ((["--clip-seconds", "0"], "--clip-seconds 0.0 x --fps-out 1: expected a positive whole"),
                            (["--jpeg-quality", "101"], "--jpeg-quality 101"),
                            (["--fps-out", "50"], "g.avi: --fps-out 50.0 exceeds the video's 25 FPS")):
        with pytest.raises(video.VideoError, match=match):
            video.main([str(good), *args, *bad_args])
    with pytest.raises(video.VideoError, match="the same file stem"):
        video.main([str(good), str(good), *args])
    assert not out.exists()
    assert video.main([str(good), *args]) == 0
    assert "g.avi: 2 clips (g_0000 .. g_0001)" in capsys.readouterr().out
    assert sorted(os.listdir(out)) == ["g_0000", "g_0001"]
    assert video.main([str(good), *args, "--skip-existing"]) == 0
    assert "skipped" in capsys.readouterr().out
