"""Offline replay with real exported bundles: frames, video, ROS 1 / ROS 2 bags, the embedded benchmark."""

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

from urbannav_jax.config import SynthConfig
from urbannav_jax.data import geometry
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.errors import UserError
from urbannav_jax.replay import main as replay_main
from urbannav_jax.replay import sources
from urbannav_jax.runtime.controller import relative_xz
from urbannav_jax.synth import ensure_benchmark

ROOT = Path(__file__).resolve().parent.parent
# A small embedded benchmark, built once for this module: long enough walks for windows at 77 s.
SYNTH_CFG = SynthConfig(train_cities=1, walks_per_city=2, test_seen_walks_per_city=1, test_unseen_cities=1,
                        test_unseen_walks_per_city=1, duration_s=100, city_blocks=3, d_v=24, d_t=16)
D_V, D_T = 32, 16  # the tiny DINOv2's width and the tiny CLIP's projection


def _bundle(tmp: Path, d_v: int, d_t: int, data_root: Path | None = None, **model) -> Path:
    """A randomly initialised run (the export tests' helper), exported without ONNX."""
    from export_runs import make_run_dir

    from urbannav_jax.export import export_bundle

    kw = dict(data_root=data_root, dataset="urbannav_synth") if data_root is not None else {}
    run = make_run_dir(tmp / "run", d_v=d_v, d_t=d_t, pose_token=True, **kw, **model)
    export_bundle(run.path, tmp / "bundle", onnx=False)
    return tmp / "bundle"


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A tiny bundle whose widths fit the tiny encoders, and those encoders' checkpoint directories."""
    tmp = tmp_path_factory.mktemp("small")
    return {"bundle": _bundle(tmp, D_V, D_T),
            "dino": write_tiny_dinov2(tmp / "dino", hidden=D_V),
            "clip": write_tiny_clip_text(tmp / "clip", projection=D_T)}


def encoders(small) -> list[str]:
    return ["--vision-encoder", str(small["dino"]), "--text-encoder", str(small["clip"])]


def vision_and_goal(small, tmp_path: Path) -> list[str]:
    """The vision encoder and a precomputed text feature (the CLIP path is covered once, above)."""
    np.save(tmp_path / "goal.npy", np.linspace(-1, 1, D_T, dtype=np.float32))
    return ["--vision-encoder", str(small["dino"]), "--text-feature", str(tmp_path / "goal.npy")]


def write_frames(folder: Path, n: int) -> list[np.ndarray]:
    folder.mkdir(parents=True)
    frames = []
    for i in range(n):
        img = np.zeros((72, 128, 3), np.uint8)
        img[:, :, 1] = np.linspace(0, 255, 128, dtype=np.uint8)[None]
        cv2.rectangle(img, (10 + 12 * i, 20), (40 + 12 * i, 60), (0, 0, 255), -1)
        cv2.imwrite(str(folder / f"{i:04d}.png"), img)
        frames.append(img[..., ::-1].copy())
    return frames


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def count_video_frames(path: Path) -> int:
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    return n


# ----------------------------------------------------------------------------- frames and video


def test_replay_over_a_folder_of_frames_writes_pngs_movie_and_commands(small, tmp_path):
    write_frames(tmp_path / "frames", 6)
    out = tmp_path / "out"
    assert replay_main([str(small["bundle"]), "--frames", str(tmp_path / "frames"), "--instruction",
                        "walk to the red door", *encoders(small), "--out", str(out), "max_v=0.3"]) == 0
    pngs = sorted((out / "steps").glob("*.png"))
    assert len(pngs) == 6
    img = cv2.imread(str(pngs[-1]))
    assert img.shape == (480, 840, 3) and img.std() > 10  # a picture, not a blank
    assert count_video_frames(out / "replay.mp4") == 6
    rows = read_csv(out / "commands.csv")
    assert [int(r["step"]) for r in rows] == list(range(6))
    for r in rows:
        assert 0.0 <= float(r["linear_mps"]) <= 0.3 and abs(float(r["angular_radps"])) <= 0.4
        assert 0.0 <= float(r["arrival_prob"]) <= 1.0 and r["ade_steps"] == "nan"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["steps"] == 6 and summary["instruction"] == "walk to the red door"


def test_replay_over_a_video_with_stride(small, tmp_path):
    frames = write_frames(tmp_path / "src", 9)
    video = tmp_path / "walk.mp4"
    w = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (128, 72))
    for f in frames:
        w.write(f[..., ::-1])
    w.release()
    out = tmp_path / "out"
    replay_main([str(small["bundle"]), "--frames", str(video), "--stride", "3", *vision_and_goal(small, tmp_path),
                 "--out", str(out), "--video", "none"])
    rows = read_csv(out / "commands.csv")
    assert len(rows) == 3 and [float(r["time_s"]) for r in rows] == pytest.approx([0.0, 0.3, 0.6])
    assert len(list((out / "steps").glob("*.png"))) == 3 and not (out / "replay.mp4").exists()


@pytest.mark.slow  # one more export
def test_replay_of_a_pixel_reading_film_image_bundle(small, tmp_path):
    bundle = _bundle(tmp_path, D_V, D_T, fusion="film_image", frame_size=16)
    write_frames(tmp_path / "frames", 3)
    out = tmp_path / "out"
    replay_main([str(bundle), "--frames", str(tmp_path / "frames"), *vision_and_goal(small, tmp_path),
                 "--out", str(out), "--video", "none"])
    rows = read_csv(out / "commands.csv")
    assert len(rows) == 3 and all(math.isfinite(float(r["arrival_prob"])) for r in rows)


@pytest.mark.slow  # one more export
def test_a_bundle_with_its_own_encoders_needs_no_encoder_flags(small, tmp_path):
    """Features from the bundle's exported DINOv2 / CLIP (frames resized to the manifest's size first)."""
    from export_runs import make_run_dir

    from urbannav_jax import runtime
    from urbannav_jax.encoders import ImagePreprocess, load_text_encoder, load_vision_encoder
    from urbannav_jax.export import export_bundle
    from urbannav_jax.extract.runner import directory_sha256
    from urbannav_jax.replay import features as features_lib

    pre = ImagePreprocess(resize=(56, 84), crop=(56, 70))
    vision, text = load_vision_encoder(small["dino"], preprocess=pre), load_text_encoder(small["clip"])
    split = tmp_path / "data" / "real" / "train"  # a store manifest as extraction writes it (what export reads)
    split.mkdir(parents=True)
    (split / "manifest.json").write_text(json.dumps({
        "encoders": {"visual": vision.name, "text": text.name},
        "source": {"extraction": {
            "vision_encoder": {"path": str(small["dino"]), "name": vision.name,
                               "sha256": directory_sha256(small["dino"])},
            "text_encoder": {"path": str(small["clip"]), "name": text.name, "sha256": directory_sha256(small["clip"])},
            "preprocess": {"resize": [56, 84], "crop": [56, 70], "mean": list(pre.mean), "std": list(pre.std)},
            "pool_grid": None, "dtype": "float32"}}}))
    run = make_run_dir(tmp_path / "run", d_v=D_V, d_t=D_T, data_root=tmp_path / "data", dataset="real",
                       pose_token=True)
    export_bundle(run.path, tmp_path / "bundle", onnx=False)
    policy = runtime.load(tmp_path / "bundle")
    frame = write_frames(tmp_path / "frames", 3)[0]  # 72 x 128: the replay resizes it to 56 x 84
    got = features_lib.image_feature(policy, None, D_V)(frame[None])
    np.testing.assert_allclose(got, vision.encode(frame[None]), atol=1e-4)
    np.testing.assert_allclose(features_lib.text_feature(policy, None, D_T)("walk to the red door"),
                               text.encode(["walk to the red door"])[0], atol=1e-4)
    out = tmp_path / "out"
    replay_main([str(tmp_path / "bundle"), "--frames", str(tmp_path / "frames"),
                 "--instruction", "walk to the red door", "--out", str(out), "--video", "none"])
    assert len(read_csv(out / "commands.csv")) == 3


def test_the_real_bundle_drives_the_navigator(small):
    from urbannav_jax import runtime
    from urbannav_jax.runtime.navigator import Navigator, NavigatorConfig

    policy = runtime.load(small["bundle"])
    nav = Navigator(policy, NavigatorConfig(arrival_threshold=0.0, arrival_steps=2))  # any p > 0 "arrives"
    nav.set_goal(np.ones(D_T, np.float32))
    steps = [nav.step(feature=np.full(D_V, i, np.float32)) for i in range(3)]
    assert all(np.isfinite(s.waypoints).all() and s.waypoints.shape == (8, 2) for s in steps)
    assert steps[0].past_poses.tolist() == [[0.0, 0.0]] * 8  # the start: the first pose repeated
    assert [s.stopped for s in steps] == [False, True, True] and steps[2].command == (0.0, 0.0)
    assert 0.0 <= steps[0].command.linear <= 0.2


# ----------------------------------------------------------------------------- bad input


def test_bad_inputs_fail_before_the_drive(small, tmp_path):
    frames = tmp_path / "frames"
    write_frames(frames, 2)
    base = [str(small["bundle"]), "--frames", str(frames), "--out", str(tmp_path / "o")]
    with pytest.raises(UserError, match="give the goal"):
        replay_main(base)
    with pytest.raises(UserError, match="needs a text encoder"):
        replay_main([*base, "--instruction", "x"])
    with pytest.raises(UserError, match="needs an image encoder"):
        replay_main([*base, "--instruction", "x", "--text-encoder", str(small["clip"])])
    with pytest.raises(UserError, match="unknown key.*speed"):
        replay_main([*base, "--instruction", "x", "--set", "speed=1"])
    with pytest.raises(UserError, match="poses=odometry"):
        replay_main([*base, "--instruction", "x", *encoders(small), "--set", "poses=odometry"])
    with pytest.raises(UserError, match="no such folder or video"):
        replay_main([str(small["bundle"]), "--frames", str(tmp_path / "nope"), "--instruction", "x",
                     *encoders(small), "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o" / "commands.csv").exists()


def _digests(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_a_replay_that_fails_midway_leaves_the_earlier_replay_as_it_was(small, tmp_path):
    frames = tmp_path / "frames"
    write_frames(frames, 4)
    out = tmp_path / "out"
    args = [str(small["bundle"]), "--frames", str(frames), *vision_and_goal(small, tmp_path), "--out", str(out)]
    assert replay_main(args) == 0
    before = _digests(out)
    assert len([k for k in before if k.startswith("steps/")]) == 4
    (frames / "0002.png").write_bytes(b"not a png")  # readable listing, unreadable third frame
    with pytest.raises(UserError, match="0002.png"):
        replay_main([*args, "--set", "max_v=0.3"])
    assert _digests(out) == before  # no step of the failed replay mixed in
    assert sorted(p.name for p in tmp_path.iterdir()) == ["frames", "goal.npy", "out"]  # no staging left
    write_frames(tmp_path / "frames2", 2)  # a replay that succeeds replaces the earlier one whole
    assert replay_main([*args[:2], str(tmp_path / "frames2"), *args[3:]]) == 0
    steps = sorted(k for k in _digests(out) if k.startswith("steps/"))
    assert steps == ["steps/step_00000.png", "steps/step_00001.png"]


def test_an_out_that_is_not_a_replay_is_refused_before_anything_runs(small, tmp_path):
    frames = tmp_path / "frames"
    write_frames(frames, 2)
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    args = [str(small["bundle"]), "--frames", str(frames), *vision_and_goal(small, tmp_path)]
    with pytest.raises(UserError, match=r"--out .*mine: exists, is not empty and is not a replay") as e:
        replay_main([*args, "--out", str(mine)])
    assert "\n" not in str(e.value) and _digests(mine) == {"notes.txt": b"keep me"}
    (tmp_path / "afile").write_text("x")
    with pytest.raises(UserError, match="afile: is a file"):
        replay_main([*args, "--out", str(tmp_path / "afile")])


@pytest.mark.parametrize("extra, message", [
    (["max_v=[0.5"], r"override 'max_v=\[0.5': '\[0.5' is not a YAML value"),
    (["eps=abc"], "navigator config: eps='abc', expected a finite number > 0"),
    (["--set", "max_v=.inf"], "navigator config: max_v=inf, expected a finite number > 0"),  # the old flag
    (["waypoint_index=8"], "waypoint_index=8, but the policy predicts 8 waypoints"),
    (["--set", "step_length_m=-0.3"], "step_length_m=-0.3, expected a finite number >= 0"),
], ids=["yaml", "eps-str", "inf-speed", "waypoint-beyond", "negative-step"])
def test_bad_navigator_settings_are_one_line_before_the_drive(small, tmp_path, extra, message):
    frames = tmp_path / "frames"
    write_frames(frames, 2)
    out = tmp_path / "o"
    with pytest.raises(UserError, match=message) as e:
        replay_main([str(small["bundle"]), "--frames", str(frames), *vision_and_goal(small, tmp_path),
                     "--out", str(out), *extra])
    assert "\n" not in str(e.value) and not out.exists()


@pytest.mark.parametrize("content, message", [
    (lambda p: p.write_text("go to the red door\n"), "not a readable .npy"),
    (lambda p: np.save(p, np.zeros(D_T + 1, np.float32)), rf"expected a float \({D_T},\) text feature"),
    (lambda p: np.save(p, np.arange(D_T)), rf"expected a float \({D_T},\) text feature .* got int64"),
    (lambda p: np.save(p, np.full(D_T, np.nan, np.float32)), "expected finite values"),
], ids=["text-file", "wrong-width", "ints", "nan"])
def test_a_bad_text_feature_file_is_one_line(small, tmp_path, content, message):
    frames = tmp_path / "frames"
    write_frames(frames, 2)
    bad = tmp_path / "goal.npy"
    content(bad)
    with pytest.raises(UserError, match=message) as e:
        replay_main([str(small["bundle"]), "--frames", str(frames), "--vision-encoder", str(small["dino"]),
                     "--text-feature", str(bad), "--out", str(tmp_path / "o")])
    assert "\n" not in str(e.value) and "goal.npy" in str(e.value) and not (tmp_path / "o").exists()


def test_command_line_error_is_one_line_exit_2(tmp_path):
    r = subprocess.run([sys.executable, "-m", "urbannav_jax.replay", str(tmp_path), "--frames", str(tmp_path),
                        "--out", str(tmp_path / "o")], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and r.stderr.strip().startswith("error: give the goal")
    assert len(r.stderr.strip().splitlines()) == 1


# ----------------------------------------------------------------------------- ROS bags


def write_image_bag(path: Path, frames: list[np.ndarray], ros2: bool, compressed: bool) -> list[int]:
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    msgtype = "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    header, stamp = store.types["std_msgs/msg/Header"], store.types["builtin_interfaces/msg/Time"]
    stamps = [1_700_000_000_000_000_000 + k * 250_000_000 for k in range(len(frames))]
    if ros2:
        from rosbags.rosbag2 import Writer

        writer, serialize = Writer(path, version=8), store.serialize_cdr
    else:
        from rosbags.rosbag1 import Writer

        writer, serialize = Writer(path), store.serialize_ros1
    with writer:
        cam = writer.add_connection("/camera/image", msgtype, typestore=store)
        other = writer.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        for k, (t, rgb) in enumerate(zip(stamps, frames)):
            kw = {"stamp": stamp(sec=t // 10**9, nanosec=t % 10**9), "frame_id": "camera"}
            hdr = header(**kw) if ros2 else header(seq=k, **kw)
            if compressed:
                data = np.frombuffer(cv2.imencode(".jpg", rgb[..., ::-1])[1].tobytes(), np.uint8)
                msg = store.types[msgtype](header=hdr, format="jpeg", data=data)
            else:
                h, w = rgb.shape[:2]
                msg = store.types[msgtype](header=hdr, height=h, width=w, encoding="rgb8", is_bigendian=0,
                                           step=3 * w, data=rgb.reshape(-1))
            writer.write(cam, t, serialize(msg, msgtype))
            writer.write(other, t + 1, serialize(store.types["std_msgs/msg/String"](data="hi"), "std_msgs/msg/String"))
    return stamps


@pytest.mark.parametrize("ros2, compressed", [(True, False), (False, True)], ids=["ros2-image", "ros1-compressed"])
def test_bag_in_bag_out_one_twist_per_image_with_its_timestamp(small, tmp_path, ros2, compressed):
    pytest.importorskip("rosbags")
    from urbannav_jax.replay import bags

    frames = write_frames(tmp_path / "frames", 5)
    bag = tmp_path / ("in_bag" if ros2 else "in.bag")
    stamps = write_image_bag(bag, frames, ros2, compressed)
    out = tmp_path / "out"
    replay_main([str(small["bundle"]), "--bag", str(bag), *vision_and_goal(small, tmp_path),
                 "--out", str(out), "--video", "none", "--no-pngs"])
    out_bag = out / ("cmd_vel" if ros2 else "cmd_vel.bag")
    assert bags.is_ros2_bag(out_bag) is ros2
    twists = bags.read_twists(out_bag)
    rows = read_csv(out / "commands.csv")
    assert [t for t, _, _ in twists] == stamps == [int(r["timestamp_ns"]) for r in rows]
    assert [x for _, v, w in twists for x in (v, w)] == pytest.approx(
        [float(r[k]) for r in rows for k in ("linear_mps", "angular_radps")])


@pytest.mark.parametrize("damage, message", [
    (lambda p: p.with_suffix(".bag").write_bytes(bytes(range(256)) * 4), "not a readable ROS bag"),
    (lambda p: (p.mkdir(), (p / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")), "metadata.yaml"),
    (lambda p: (p.mkdir(), (p / "metadata.yaml").write_text("other: 1\n")), "rosbag2_bagfile_information"),
], ids=["ros1-garbage", "ros2-yaml-syntax", "ros2-metadata-key"])
def test_a_damaged_bag_is_one_line(small, tmp_path, damage, message):
    pytest.importorskip("rosbags")
    bag = tmp_path / "in"
    damage(bag)
    path = bag.with_suffix(".bag") if bag.with_suffix(".bag").exists() else bag
    with pytest.raises(UserError, match=message) as e:
        replay_main([str(small["bundle"]), "--bag", str(path), *vision_and_goal(small, tmp_path),
                     "--out", str(tmp_path / "out")])
    assert "\n" not in str(e.value) and str(path) in str(e.value) and not (tmp_path / "out").exists()


def test_bag_image_decoding_matches_the_pixels(tmp_path):
    pytest.importorskip("rosbags")
    from urbannav_jax.replay import bags

    frames = write_frames(tmp_path / "frames", 2)
    write_image_bag(tmp_path / "b", frames, ros2=True, compressed=False)
    topic, count = bags.image_topic(tmp_path / "b", None)  # the only image topic is found
    assert (topic, count) == ("/camera/image", 2)
    got = [m.rgb for m in bags.read_images(tmp_path / "b", topic)]
    assert all(np.array_equal(a, b) for a, b in zip(got, frames))
    with pytest.raises(UserError, match="no image topic '/nope'"):
        bags.image_topic(tmp_path / "b", "/nope")


# ----------------------------------------------------------------------------- the embedded benchmark


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """``<root>/urbannav_synth/{train,test_seen,test_unseen}``, the layout the main job builds."""
    root = tmp_path_factory.mktemp("synth")
    ensure_benchmark(root / "urbannav_synth", SYNTH_CFG)
    return root


def test_stored_poses_as_odometry_give_the_samplers_past_poses(synth_root):
    store = FeatureStore.open(synth_root / "urbannav_synth" / "test_unseen")
    poses = store.poses_1hz(0)
    for s in (0, 30, 77):
        window, current = poses[s: s + 8], poses[s + 7]
        planar = [sources.camera_to_planar(p) for p in window]
        assert relative_xz(planar, planar[-1]) == pytest.approx(geometry.planar_relative(window, current), abs=1e-6)


def test_replay_a_stored_trajectory_draws_prediction_and_truth(tmp_path, synth_root):
    bundle = _bundle(tmp_path, SYNTH_CFG.d_v, SYNTH_CFG.d_t, synth_root)
    synth = synth_root / "urbannav_synth" / "test_unseen"
    store = FeatureStore.open(synth)
    traj = store.traj_id(0)
    out = tmp_path / "out"
    replay_main([str(bundle), "--store", str(synth), "--trajectory", traj, "--goal", "1", "--start", "20",
                 "--out", str(out), "--max-steps", "5"])
    rows = read_csv(out / "commands.csv")
    assert len(rows) == 5 and all(math.isfinite(float(r["ade_steps"])) for r in rows)
    assert [float(r["time_s"]) for r in rows] == [20.0, 21.0, 22.0, 23.0, 24.0]  # 1 Hz stored frames
    img = cv2.imread(str(out / "steps" / "step_00000.png"))
    assert (np.abs(img[:360, 480:].astype(int) - (80, 200, 80)).sum(axis=2) < 30).sum() > 20  # the true path
    summary = json.loads((out / "summary.json").read_text())
    assert summary["instruction"] == store.instruction(int(store.target_instr[int(store.goal_target_offset[1])]))
    # an instruction string is encoded with the benchmark's own text projection
    replay_main([str(bundle), "--store", str(synth), "--trajectory", traj, "--instruction", "walk to the red cafe",
                 "--out", str(tmp_path / "o2"), "--max-steps", "2", "--video", "none"])
    assert len(read_csv(tmp_path / "o2" / "commands.csv")) == 2


def test_image_messages_of_every_supported_encoding_decode_to_rgb():
    from types import SimpleNamespace

    from urbannav_jax.replay.ros_images import ImageMessageError, message_to_rgb

    rgb = np.arange(2 * 3 * 3, dtype=np.uint8).reshape(2, 3, 3)
    padded = lambda a, step: np.pad(a.reshape(a.shape[0], -1), ((0, 0), (0, step - a.shape[1] * a.shape[2])))
    msg = lambda enc, a, step: SimpleNamespace(height=2, width=3, encoding=enc, step=step,
                                               data=padded(a, step).reshape(-1).tobytes())
    assert np.array_equal(message_to_rgb(msg("rgb8", rgb, 9)), rgb)
    assert np.array_equal(message_to_rgb(msg("bgr8", rgb[..., ::-1], 12)), rgb)  # row padding is skipped
    rgba = np.concatenate([rgb, np.full((2, 3, 1), 255, np.uint8)], axis=2)
    assert np.array_equal(message_to_rgb(msg("rgba8", rgba, 12)), rgb)
    mono = rgb[..., :1]
    assert np.array_equal(message_to_rgb(msg("mono8", mono, 3)), np.repeat(mono, 3, axis=2))
    png = cv2.imencode(".png", rgb[..., ::-1])[1].tobytes()
    assert np.array_equal(message_to_rgb(SimpleNamespace(format="png", data=png)), rgb)
    with pytest.raises(ImageMessageError, match=r"^sensor_msgs/Image 3x2 16UC1: cannot convert to RGB"):
        message_to_rgb(msg("16UC1", rgb, 9))  # a depth image: one channel of no colour space
    with pytest.raises(ImageMessageError, match=r"^sensor_msgs/Image encoding 'yuv444' is not supported"):
        message_to_rgb(msg("yuv444", rgb, 9))
    with pytest.raises(ImageMessageError, match="step 8 and .* do not hold 2 rows of 9 bytes"):
        message_to_rgb(msg("rgb8", rgb[:, :2], 8))
    with pytest.raises(ImageMessageError, match="cannot decode"):
        message_to_rgb(SimpleNamespace(format="jpeg", data=b"not a jpeg"))


def test_16_bit_bayer_and_yuv_camera_encodings_decode_as_opencv_converts_them():
    from types import SimpleNamespace

    from urbannav_jax.replay.ros_images import message_to_rgb

    rng = np.random.default_rng(0)
    h, w = 4, 6

    def msg(enc, a, pad=0):
        rows = a.reshape(a.shape[0], -1).view(np.uint8)
        data = np.pad(rows, ((0, 0), (0, pad)))
        return SimpleNamespace(height=h, width=w, encoding=enc, step=data.shape[1], is_bigendian=0,
                               data=data.reshape(-1).tobytes())

    mono16 = rng.integers(0, 65536, (h, w), dtype=np.uint16)
    want = np.repeat((mono16 * (255.0 / 65535.0)).astype(np.uint8)[..., None], 3, axis=2)
    assert np.array_equal(message_to_rgb(msg("mono16", mono16, pad=4)), want)
    rgb16 = rng.integers(0, 65536, (h, w, 3), dtype=np.uint16)
    assert np.array_equal(message_to_rgb(msg("bgr16", rgb16)), (rgb16[..., ::-1] * (255.0 / 65535.0)).astype(np.uint8))
    bayer = rng.integers(0, 256, (h, w), dtype=np.uint8)
    # ROS names the pattern from the top-left pixel, OpenCV from the second row's second pixel
    assert np.array_equal(message_to_rgb(msg("bayer_rggb8", bayer, pad=2)), cv2.cvtColor(bayer, cv2.COLOR_BayerBG2RGB))
    uyvy = rng.integers(0, 256, (h, w, 2), dtype=np.uint8)
    assert np.array_equal(message_to_rgb(msg("yuv422", uyvy)), cv2.cvtColor(uyvy, cv2.COLOR_YUV2RGB_UYVY))
