"""MP4s that play anywhere: H.264 yuv420p through PyAV, mp4v through OpenCV as a named fallback."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from urbannav_jax import mp4


def frames(n: int, h: int, w: int) -> list[np.ndarray]:
    return [np.full((h, w, 3), (40 * i % 256, 200, 90), np.uint8) for i in range(n)]


def test_h264_yuv420p_with_odd_sides_padded_to_even(tmp_path):
    av = pytest.importorskip("av")
    path = tmp_path / "a.mp4"
    writer = mp4.Mp4Writer(path, fps=5)
    for f in frames(7, 71, 101):
        writer.add(f)
    writer.close()
    assert writer.codec == "h264"
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        assert (stream.codec_context.name, stream.codec_context.pix_fmt) == ("h264", "yuv420p")
        assert (stream.codec_context.height, stream.codec_context.width) == (72, 102)
        decoded = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]
    assert len(decoded) == 7
    # lossy, but the colour of the last frame survives (away from the padded edge)
    np.testing.assert_allclose(decoded[-1][10:60, 10:90].mean(axis=(0, 1)), (240, 200, 90), atol=12)


def test_without_pyav_it_writes_mp4v_and_says_browsers_will_not_play_it(tmp_path, monkeypatch):
    monkeypatch.setattr(mp4, "h264_available", lambda: False)
    path = tmp_path / "b.mp4"
    with pytest.warns(UserWarning, match="mp4v .*browsers do not play; pip install 'urbannav-jax\\[video\\]'"):
        writer = mp4.Mp4Writer(path, fps=5)
    for f in frames(4, 64, 96):
        writer.add(f)
    writer.close()
    cap = cv2.VideoCapture(str(path))
    count = 0
    while cap.read()[0]:
        count += 1
    assert writer.codec == "mp4v" and count == 4


def test_a_frame_of_the_wrong_kind_is_refused(tmp_path):
    writer = mp4.Mp4Writer(tmp_path / "c.mp4", fps=5)
    with pytest.raises(ValueError, match=r"expected \(H, W, 3\) uint8 RGB frames, got \(4, 4\) uint8"):
        writer.add(np.zeros((4, 4), np.uint8))
