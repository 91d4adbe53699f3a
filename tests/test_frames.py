"""Pixels of the current frame: the store's frames array, the official layout's jpgs, the
embedded benchmark's drawn pictures, and how a source is chosen."""

import dataclasses
import hashlib
import json
import pickle

import cv2
import numpy as np
import pytest

from urbannav_jax.config import DataConfig, SynthConfig
from urbannav_jax.data.frames import (
    FramesError,
    FrameSource,
    LayoutFrames,
    StoreFrames,
    crop_and_resize,
    decode_frame,
    frame_source,
)
from urbannav_jax.data.store import FeatureStore, StoreError, Target
from urbannav_jax.data.store_writer import StoreWriter
from urbannav_jax.synth import build_benchmark, split_trajectory
from urbannav_jax.synth.city import COLORS
from urbannav_jax.synth.frames import SynthFrames
from urbannav_jax.synth.picture import COLOR_RGB, draw_frame, to_picture

D_V, D_T, F, S = 4, 2, 30, 16
SMALL = SynthConfig(train_cities=1, walks_per_city=3, test_seen_walks_per_city=1, test_unseen_cities=1,
                    test_unseen_walks_per_city=1, duration_s=40, d_v=8, d_t=4)


def _poses(n_frames: int) -> np.ndarray:
    p = np.tile([0, 0, 0, 0, 0, 0, 1.0], (5 * n_frames, 1))
    p[:, 2] = 0.25 * np.arange(5 * n_frames)
    return p


def _pixels(seed: int, n: int = F, size: int = S) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


def _store_with_frames(path, frame_valid=None) -> tuple[FeatureStore, list[np.ndarray]]:
    pix = [_pixels(0), _pixels(1)]
    with StoreWriter(path, d_v=D_V, d_t=D_T) as w:
        for i, p in enumerate(pix):
            w.add_trajectory(f"t{i}", _poses(F), np.ones((F, D_V)), [Target(20, "go", 1.0, (0, 0, 1, 1))],
                             frame_valid=frame_valid if i == 1 else None, frames=p)
        store = w.finish(text_features=np.zeros((1, D_T)))
    return store, pix


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth_frames")
    build_benchmark(root, SMALL)
    return root


# ----------------------------------------------------------------------------- store frames


def test_store_frames_round_trip(tmp_path):
    valid = np.ones(F, np.uint8)
    valid[[0, 5, 6]] = 0
    store, pix = _store_with_frames(tmp_path / "s", frame_valid=valid)
    assert store.has_frames and store.frame_size == S
    np.testing.assert_array_equal(store.frame_pixels(0, np.arange(F)), pix[0])
    # a missing frame shows the previous available one, as its features do; before the first, the first
    got = store.frame_pixels(1, [0, 4, 5, 6, 7, F + 3])
    np.testing.assert_array_equal(got, pix[1][[1, 4, 4, 4, 7, F - 1]])
    np.testing.assert_array_equal(store.available_frames(1, [0, 5, 6, 7]), [1, 4, 4, 7])
    meta = store.manifest["arrays"]["frames"]
    assert meta["shape"] == [2 * F, S, S, 3] and meta["dtype"] == "uint8"
    assert hashlib.sha256((store.path / meta["file"]).read_bytes()).hexdigest() == meta["sha256"]
    store.verify()
    again = pickle.loads(pickle.dumps(store))
    np.testing.assert_array_equal(again.frame_pixels(0, [3]), pix[0][[3]])
    src = StoreFrames(store)
    assert isinstance(src, FrameSource) and src.frame_size == S
    np.testing.assert_array_equal(src(1, 6), pix[1][4])


def test_store_without_frames_is_unchanged(tmp_path):
    with StoreWriter(tmp_path / "s", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("t", _poses(F), np.ones((F, D_V)), [Target(20, "go", 1.0, (0, 0, 1, 1))])
        store = w.finish(text_features=np.zeros((1, D_T)))
    manifest = json.loads((store.path / "manifest.json").read_text())
    assert "frames" not in manifest["arrays"] and "frame_size" not in manifest
    assert not store.has_frames and store.frame_size is None
    assert not (store.path / "frames.bin").exists()
    with pytest.raises(StoreError, match="holds no frames"):
        store.frame_pixels(0, [0])
    with pytest.raises(FramesError, match="holds no frames"):
        StoreFrames(store)


@pytest.mark.parametrize("bad, match", [
    (lambda: _pixels(0).astype(np.int16), "uint8"),
    (lambda: _pixels(0, n=F - 1), r"F=30"),
    (lambda: _pixels(0)[:, :, :8], r"S=16"),
    (lambda: _pixels(0, size=8), r"S=16"),
    (lambda: _pixels(0)[..., :1], r"3\) uint8"),
    (lambda: None, "earlier trajectories of this store have them"),
])
def test_store_frames_errors(tmp_path, bad, match):
    with StoreWriter(tmp_path / "s", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("a", _poses(F), np.ones((F, D_V)), frames=_pixels(0))
        with pytest.raises(StoreError, match=match):
            w.add_trajectory("b", _poses(F), np.ones((F, D_V)), frames=bad())
        assert w.num_trajectories == 1  # the bad trajectory left nothing behind
        w.abort()


def test_store_frames_all_or_none(tmp_path):
    with StoreWriter(tmp_path / "s", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("a", _poses(F), np.ones((F, D_V)))
        with pytest.raises(StoreError, match="earlier trajectories of this store have none"):
            w.add_trajectory("b", _poses(F), np.ones((F, D_V)), frames=_pixels(0))
        w.abort()


def test_store_frames_manifest_is_checked(tmp_path):
    store, _ = _store_with_frames(tmp_path / "s")
    mf = store.path / "manifest.json"
    m = json.loads(mf.read_text())
    m["frame_size"] = 8
    mf.write_text(json.dumps(m))
    with pytest.raises(StoreError, match=r"arrays.frames is uint8 \[60, 16, 16, 3\], expected uint8 \[60, 8, 8, 3\]"):
        FeatureStore.open(store.path)
    del m["frame_size"]
    mf.write_text(json.dumps(m))
    with pytest.raises(StoreError, match="frame_size"):
        FeatureStore.open(store.path)


# ----------------------------------------------------------------------------- official layout


def _jpg(path, rgb):
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 100])


def test_crop_and_resize_drops_the_authors_border():
    frame = np.zeros((360, 640, 3), np.uint8)
    frame[:, :] = (0, 0, 255)
    frame[:5], frame[-5:], frame[:, :5], frame[:, -5:] = 255, 255, 255, 255  # the 5-pixel border the crop removes
    frame[5:180, 5:320] = (255, 0, 0)  # the crop's top-left quarter
    out = crop_and_resize(frame, 224)
    assert out.shape == (224, 224, 3) and out.dtype == np.uint8
    assert (out[..., 1] == 0).all()  # no white border left
    assert (out[:110, :110] == (255, 0, 0)).all() and (out[114:, 114:] == (0, 0, 255)).all()


def test_layout_frames_decode_resize_and_fallback(tmp_path):
    store, _ = _store_with_frames(tmp_path / "s")
    root = tmp_path / "frames"
    rng = np.random.default_rng(3)
    frames = {k: np.kron(rng.integers(0, 256, (36, 64, 3)), np.ones((10, 10, 1))).astype(np.uint8)
              for k in (0, 1, 2, 4)}
    for k, rgb in frames.items():
        _jpg(root / "t0" / f"{k:04d}.jpg", rgb)
    src = LayoutFrames(root, store, 32)
    got = src(0, 2)
    assert got.shape == (32, 32, 3) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, decode_frame(root / "t0" / "0002.jpg", 32))
    assert np.abs(got.astype(int) - crop_and_resize(frames[2], 32)).mean() < 4  # jpg is lossy, RGB order kept
    np.testing.assert_array_equal(src(0, 3), src(0, 2))  # 0003.jpg is missing: the previous frame
    np.testing.assert_array_equal(src(0, 9), src(0, 4))
    assert pickle.loads(pickle.dumps(src))(0, 1).shape == (32, 32, 3)
    with pytest.raises(FramesError, match="missing, and so is every earlier frame"):
        src(1, 5)
    (root / "t0" / "0000.jpg").write_bytes(b"not a jpeg")
    with pytest.raises(FramesError, match="could not decode"):
        src(0, 0)
    with pytest.raises(FramesError, match="not a directory"):
        LayoutFrames(tmp_path / "nowhere", store)


# ----------------------------------------------------------------------------- the embedded benchmark


def test_synth_frames_are_deterministic(synth_root):
    store = FeatureStore.open(synth_root / "train")
    src = SynthFrames(store, 224)
    a = src(1, 17)
    assert a.shape == (224, 224, 3) and a.dtype == np.uint8
    b = pickle.loads(pickle.dumps(src))(1, 17)  # a fresh worker regenerates the scene
    assert a.tobytes() == b.tobytes()
    assert not np.array_equal(src(1, 18), a) and not np.array_equal(src(0, 17), a)
    np.testing.assert_array_equal(src(1, 10_000), src(1, store.traj_len[1] - 1))  # past the end: the last
    assert SynthFrames(store, 64)(1, 17).shape == (64, 64, 3)


def test_synth_landmarks_appear_in_their_boxes(synth_root):
    """Recolouring a goal landmark changes pixels only inside its label box (mapped to the picture)."""
    checked = 0
    for walk in range(SMALL.walks_per_city):
        tr = split_trajectory("train", SMALL, 0, walk)
        xz, yaw = tr.walk.frames()
        for ev in tr.events:
            t, lm = ev.t_g, tr.city.landmarks
            before = draw_frame(tr.city, xz[t], yaw[t], tr.walk.clock + t)
            colour = lm.color.copy()
            colour[ev.landmark] = (colour[ev.landmark] + 1) % len(COLORS)
            other = dataclasses.replace(tr.city, landmarks=dataclasses.replace(lm, color=colour))
            after = draw_frame(other, xz[t], yaw[t], tr.walk.clock + t)
            changed = np.argwhere((before != after).any(-1))
            assert len(changed), f"landmark {ev.landmark} not drawn at frame {t}"
            x1, y1, x2, y2 = to_picture(np.asarray([ev.bbox]), 224)[0]
            assert changed[:, 1].min() >= np.floor(x1) - 1 and changed[:, 1].max() <= np.ceil(x2) + 1
            assert changed[:, 0].min() >= np.floor(y1) - 1 and changed[:, 0].max() <= np.ceil(y2) + 1
            body = np.all(after.reshape(-1, 3) == COLOR_RGB[COLORS[colour[ev.landmark]]], axis=1)
            assert body.any()  # drawn in its colour attribute
            checked += 1
    assert checked >= 3


def test_synth_frames_check_the_scene(synth_root, tmp_path):
    good = FeatureStore.open(synth_root / "train")
    with StoreWriter(tmp_path / "fake", d_v=D_V, d_t=D_T, source=good.manifest["source"]) as w:
        w.add_trajectory(good.traj_id(0), _poses(F), np.ones((F, D_V)))
        w.add_trajectory("city07_walk0000", _poses(F), np.ones((F, D_V)))  # no such city in the split
        fake = w.finish(text_features=np.zeros((0, D_T)))
    with pytest.raises(FramesError, match="stored poses differ"):
        SynthFrames(fake)(0, 3)
    with pytest.raises(FramesError, match="'city07_walk0000' is not a trajectory of the benchmark's train split"):
        SynthFrames(fake)(1, 3)
    plain, _ = _store_with_frames(tmp_path / "plain")
    with pytest.raises(FramesError, match="embedded benchmark"):
        SynthFrames(plain)


# ----------------------------------------------------------------------------- choosing a source


def test_frame_source_choice(synth_root, tmp_path):
    synth = FeatureStore.open(synth_root / "test_unseen")
    with_frames, _ = _store_with_frames(tmp_path / "s")
    with StoreWriter(tmp_path / "bare", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("t", _poses(F), np.ones((F, D_V)))
        bare = w.finish(text_features=np.zeros((0, D_T)))
    auto = DataConfig()
    assert isinstance(frame_source(auto, synth), SynthFrames)
    assert isinstance(frame_source(dataclasses.replace(auto, frame_size=S), with_frames), StoreFrames)
    with pytest.raises(FramesError, match="data.frames_dir"):
        frame_source(auto, bare)
    (tmp_path / "jpgs").mkdir()
    assert isinstance(frame_source(dataclasses.replace(auto, frames_dir=str(tmp_path / "jpgs")), bare), LayoutFrames)
    with pytest.raises(FramesError, match="data.frames=layout needs data.frames_dir"):
        frame_source(dataclasses.replace(auto, frames="layout"), synth)
    with pytest.raises(FramesError, match="data.frame_size is 224"):
        frame_source(auto, with_frames)  # stored 16x16 frames, 224 asked
    with pytest.raises(FramesError, match="holds no frames"):
        frame_source(dataclasses.replace(auto, frames="store"), synth)
