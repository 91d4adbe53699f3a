"""Extraction of an official-layout dataset into feature stores, resumable, with or without pixels.

Tiny random checkpoints written with NumPy (tests/tiny_checkpoints.py), so everything but the
transformers cross-check runs without torch. The encoders are loaded once per module: every
extraction below reuses the same compiled functions.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")

from official_fixtures import make_official_dataset
from tiny_checkpoints import write_tiny_clip_text, write_tiny_dinov2

from urbannav_jax import extract as ex
from urbannav_jax.data.store import MANIFEST, FeatureStore
from urbannav_jax.encoders import ImagePreprocess, load_text_encoder, load_vision_encoder
from urbannav_jax.extract.cli import options_from_args
from urbannav_jax.official.layout import Kind, read_trajectory
from urbannav_jax.official.validate import ValidationError

REPO = Path(__file__).resolve().parent.parent
CROP = (56, 112)  # a 4x8 patch grid of the tiny DINOv2 (patch 14) on 72x128 frames
SPLITS = {"train": 5, "test_seen": 3, "test_unseen": 2}
UNPARSABLE, UNDECODABLE = 1, 6  # trajectory indices: train, test_seen
BAD_FRAME = 4


def _undecodable_jpeg(path: Path) -> None:
    """JPEG markers at both ends (passes validation's header check), garbage between them."""
    path.write_bytes(b"\xff\xd8\xff\xe0" + np.random.default_rng(0).bytes(500) + b"\xff\xd9")


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    root = tmp_path_factory.mktemp("extract")
    fx = make_official_dataset(root / "ds", n_traj=sum(SPLITS.values()), n_frames=36, seed=3,
                               faults=[("unparsable_row", UNPARSABLE)], split_sizes=SPLITS)
    _undecodable_jpeg(fx.data_dir / fx.traj_ids[UNDECODABLE] / f"{BAD_FRAME:04d}.jpg")
    vision_dir, text_dir = write_tiny_dinov2(root / "dino"), write_tiny_clip_text(root / "clip")
    splits = {"train": fx.split_files["train"], "test_seen": fx.text_split_files["test_seen"],
              "test_unseen": fx.split_files["test_unseen"]}
    options = ex.ExtractOptions(data_dir=fx.data_dir, splits=splits, text_encoder=text_dir,
                                vision_encoder=vision_dir, out=root / "stores" / "urbannav", crop=CROP,
                                resize=None, batch_size=16, workers=2, progress=False)
    encoders = ex.load_encoders(options)
    results = ex.extract(options, encoders=encoders, log=lambda _: None)
    return {"fx": fx, "options": options, "encoders": encoders, "results": results, "root": root}


def _with(options: ex.ExtractOptions, **changes) -> ex.ExtractOptions:
    return dataclasses.replace(options, **changes)


def _manifests(out: Path) -> dict[str, dict]:
    return {split: json.loads((out / split / MANIFEST).read_text()) for split in SPLITS}


def _rgb_frames(directory: Path, n: int) -> np.ndarray:
    return np.stack([cv2.cvtColor(cv2.imread(str(directory / f"{i:04d}.jpg")), cv2.COLOR_BGR2RGB) for i in range(n)])


# ----------------------------------------------------------------------------- the store


def test_stores_hold_the_good_trajectories_with_reference_features(env):
    fx, options, results = env["fx"], env["options"], env["results"]
    train, seen = results["train"], results["test_seen"]
    bad_train, bad_seen = fx.traj_ids[UNPARSABLE], fx.traj_ids[UNDECODABLE]

    # Skipped trajectories are in the report beside the stores, with the reason.
    assert list(train.report.bad) == [bad_train] and list(seen.report.bad) == [bad_seen]
    on_disk = json.loads((options.out / "test_seen.report.json").read_text())
    (problem,) = on_disk["bad"][bad_seen]
    assert problem["kind"] == Kind.UNREADABLE_IMAGE and problem["file"] == f"{BAD_FRAME:04d}.jpg"
    assert "found while encoding" in problem["message"]
    assert "unparsable_row" in (options.out / "train.report.txt").read_text()

    # Trajectories in split order; features as the package's single-device encoder computes them.
    reference = load_vision_encoder(options.vision_encoder, preprocess=ImagePreprocess(resize=None, crop=CROP),
                                    batch_size=8)
    text = load_text_encoder(options.text_encoder)
    split_ids = np.split(np.asarray(fx.traj_ids), np.cumsum(list(SPLITS.values()))[:-1])
    for (split, ids), result in zip(zip(SPLITS, split_ids), results.values()):
        store = result.store
        store.verify()
        want = [t for t in ids if t not in (bad_train, bad_seen)]
        assert [store.traj_id(i) for i in range(store.num_trajectories)] == want
        for i, traj_id in enumerate(want):
            tr = read_trajectory(fx.data_dir, traj_id)
            ref = reference.encode(_rgb_frames(tr.directory, tr.n_frames))
            np.testing.assert_allclose(store.frame_features(i, range(tr.n_frames)), ref, rtol=2e-3, atol=2e-3)
            np.testing.assert_array_equal(store.trajectory_poses(i), tr.poses.astype(np.float32))
            assert store.frame_valid[store.traj_frame_offset[i]: store.traj_frame_offset[i] + tr.n_frames].all()
        # Every label entry is a target; identical strings are stored (and encoded) once.
        strings = [store.instruction(j) for j in range(store.num_instructions)]
        assert len(set(strings)) == len(strings)
        prompts = [e.prompt for t in want for e in read_trajectory(fx.data_dir, t).labels]
        assert store.num_targets == len(prompts) and set(strings) == set(prompts) and len(strings) < len(prompts)
        np.testing.assert_allclose(store.text_features(np.arange(len(strings))), text.encode(strings),
                                   rtol=2e-3, atol=2e-3)

        m = store.manifest
        assert m["encoders"] == {"visual": reference.name, "text": text.name}
        src = m["source"]
        assert src["dataset"] == str(fx.data_dir.resolve())
        assert src["split_file"] == str(options.splits[split].resolve())
        assert src["crop"] == list(CROP) and src["dtype"] == "float32" and src["urbannav_jax_version"]
        assert not (options.out / f".{split}.extract").exists()  # the work directory goes once the store is done


# ----------------------------------------------------------------------------- resuming


class _Stop(Exception):
    pass


def test_an_interrupted_extraction_resumes_to_an_identical_store(env, tmp_path):
    options = _with(env["options"], out=tmp_path / "urbannav")
    finished: list[str] = []

    def stop_after_two(traj_id: str) -> None:
        finished.append(traj_id)
        if len(finished) == 2:
            raise _Stop

    with pytest.raises(_Stop):
        ex.extract(options, encoders=env["encoders"], on_trajectory_done=stop_after_two, log=lambda _: None)
    work = options.out / ".train.extract"
    assert sorted(p.name for p in (work / "traj").glob("*.npy")) == sorted(f"{t}.npy" for t in finished)
    assert not (options.out / "train").exists()

    # Another crop cannot resume this work ...
    other = _with(options, crop=(42, 84))
    with pytest.raises(ex.ExtractError, match=r"unfinished extraction with other parameters \(preprocess.*--restart"):
        ex.extract(other, encoders=ex.load_encoders(other), log=lambda _: None)

    # ... the same parameters do, encoding only what is left, into the same bytes. A feature
    # file cut short (a file system that reordered the writes of a crash) is encoded again.
    damaged = work / "traj" / f"{finished[1]}.npy"
    damaged.write_bytes(damaged.read_bytes()[:100])
    (work / "traj" / f".{finished[0]}.npy.x.tmp").write_bytes(b"")
    resumed = ex.extract(options, encoders=env["encoders"], log=lambda _: None)
    assert resumed["train"].resumed_trajectories == 1
    assert resumed["train"].frames_encoded < env["results"]["train"].frames_encoded
    assert _manifests(options.out) == _manifests(env["options"].out)
    assert not work.exists()

    again = ex.extract(options, encoders=env["encoders"], log=lambda _: None)  # finished: nothing to do
    assert all(r.frames_encoded == 0 for r in again.values())
    with pytest.raises(ex.ExtractError, match=r"exists, built with other parameters.*--restart"):
        ex.extract(_with(options, allow_missing_frames=True), encoders=env["encoders"], log=lambda _: None)


def test_frames_resume_to_an_identical_store_holding_the_decoded_jpegs(env, tmp_path):
    """--frames 224: pixels are resumable like the features; the store holds the authors' current
    frame of each decoded JPEG: their 350x630-of-360x640 centre crop (233x315 of a 240x320 frame)
    squashed to 224x224 with INTER_AREA."""
    size = 224
    small = make_official_dataset(tmp_path / "ds", n_traj=4, n_frames=12, seed=7, image_size=(240, 320))
    options = _with(env["options"], data_dir=small.data_dir, splits={"train": small.split_files["train"]},
                    out=tmp_path / "whole", frame_size=size)
    (whole,) = ex.extract(options, encoders=env["encoders"], log=lambda _: None).values()

    halves = _with(options, out=tmp_path / "halves")
    finished: list[str] = []

    def stop_halfway(traj_id: str) -> None:
        finished.append(traj_id)
        if len(finished) == 2:
            raise _Stop

    with pytest.raises(_Stop):
        ex.extract(halves, encoders=env["encoders"], on_trajectory_done=stop_halfway, log=lambda _: None)
    traj_dir = halves.out / ".train.extract" / "traj"
    assert sorted(p.name for p in traj_dir.glob("*.frames.npy")) == sorted(f"{t}.frames.npy" for t in finished)
    with pytest.raises(ex.ExtractError, match=r"other parameters \(frame_size: 224 -> None"):
        ex.extract(_with(halves, frame_size=None), encoders=env["encoders"], log=lambda _: None)
    (resumed,) = ex.extract(halves, encoders=env["encoders"], log=lambda _: None).values()
    assert resumed.resumed_trajectories == 2 and resumed.frames_encoded < whole.frames_encoded

    manifest = lambda out: json.loads((out / "train" / MANIFEST).read_text())
    assert manifest(halves.out) == manifest(options.out) and manifest(options.out)["frame_size"] == size
    store = resumed.store
    assert store.has_frames and store.frame_size == size
    for i, traj_id in enumerate(small.traj_ids):
        rgb = _rgb_frames(small.data_dir / traj_id, small.n_frames)
        want = np.stack([cv2.resize(f[4:237, 2:317], (size, size), interpolation=cv2.INTER_AREA) for f in rgb])
        np.testing.assert_array_equal(store.frame_pixels(i, range(small.n_frames)), want)
    args = options_from_args(["--data", "d", "--split", "a=b", "--text-encoder", "t", "--vision-encoder", "v",
                              "--out", "o", "--frames", str(size)], ex.build_parser())
    assert args.frame_size == size


# ----------------------------------------------------------------------------- faults


def test_strict_mode_stops_at_the_first_problem(env, tmp_path):
    options = _with(env["options"], out=tmp_path / "strict", strict=True)
    with pytest.raises(ValidationError, match=r"traj_data\.txt \(line 3\).*unparsable_row"):
        ex.extract(options, encoders=env["encoders"], log=lambda _: None)
    assert not any((tmp_path / "strict").iterdir())  # checked before anything is written

    only_seen = _with(options, splits={"test_seen": options.splits["test_seen"]})
    with pytest.raises(ValidationError, match=rf"{BAD_FRAME:04d}\.jpg: cv2\.imread could not decode"):
        ex.extract(only_seen, encoders=env["encoders"], log=lambda _: None)
    assert not (tmp_path / "strict" / "test_seen").exists()


def test_allow_missing_frames_keeps_the_trajectory_without_those_features(env, tmp_path):
    fx = env["fx"]
    options = _with(env["options"], out=tmp_path / "missing", allow_missing_frames=True,
                    splits={"test_seen": env["options"].splits["test_seen"]})
    (result,) = ex.extract(options, encoders=env["encoders"], log=lambda _: None).values()
    store, bad_id = result.store, fx.traj_ids[UNDECODABLE]
    i = store.traj_index(bad_id)
    rows = slice(store.traj_frame_offset[i], store.traj_frame_offset[i] + store.traj_frame_len[i])
    valid = np.asarray(store.frame_valid[rows])
    assert np.flatnonzero(valid == 0).tolist() == [BAD_FRAME]
    assert not store.visual[rows][BAD_FRAME].any()
    np.testing.assert_array_equal(store.frame_features(i, [BAD_FRAME]), store.frame_features(i, [BAD_FRAME - 1]))
    assert not result.report.bad
    assert any(w.traj_id == bad_id and w.file == f"{BAD_FRAME:04d}.jpg" for w in result.report.warnings)

    # A frame validation already rejects is not decoded at all: a truncated JPEG would decode
    # (grey below the cut) into a feature of garbage.
    small = make_official_dataset(tmp_path / "small", n_traj=2, n_frames=12, seed=5, faults=[("truncated_image", 1)])
    (result,) = ex.extract(_with(options, data_dir=small.data_dir, splits={"train": small.split_files["train"]},
                                 out=tmp_path / "small_out"), encoders=env["encoders"], log=lambda _: None).values()
    i = result.store.traj_index(small.traj_ids[1])
    assert np.flatnonzero(result.store.frame_valid[result.store.traj_frame_offset[i]:][:12] == 0).tolist() == [4]
    (warning,) = [w for w in result.report.warnings if w.kind == Kind.UNREADABLE_IMAGE]
    assert warning.file == "0004.jpg" and warning.message.endswith("no feature")


# ----------------------------------------------------------------------------- CLI, devices


def test_cli_shards_batches_over_two_devices(env, tmp_path):
    options = env["options"]
    cmd = [sys.executable, "-m", "urbannav_jax.extract", "--data", str(options.data_dir),
           "--split", f"test_unseen={options.splits['test_unseen']}", "--text-encoder", str(options.text_encoder),
           "--vision-encoder", str(options.vision_encoder), "--out", str(tmp_path / "cli"),
           "--crop", ",".join(map(str, CROP)), "--resize", "none", "--batch-size", "7", "--workers", "2",
           "--no-progress"]
    env_vars = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=2", "JAX_PLATFORMS": "cpu",
                "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env_vars, cwd=tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "on 2 device(s), batch 8" in proc.stdout and "frames/s" in proc.stdout
    assert "test_unseen: 2 trajectories requested, 2 good, 0 skipped" in proc.stdout
    two = FeatureStore.open(tmp_path / "cli" / "test_unseen")
    one = env["results"]["test_unseen"].store
    np.testing.assert_allclose(np.asarray(two.visual, np.float32), np.asarray(one.visual, np.float32),
                               rtol=2e-3, atol=2e-3)
    assert two.manifest["source"]["extraction"] == one.manifest["source"]["extraction"]

    bad = subprocess.run(cmd[:-1] + ["--split", "x=missing.pkl"], capture_output=True, text=True, env=env_vars,
                         cwd=tmp_path, timeout=300)
    assert bad.returncode == 2 and "--split x=missing.pkl: no such file" in bad.stderr


def test_tiny_checkpoints_load_in_transformers(env):
    """The NumPy-written checkpoints have exactly transformers' tensor names and shapes."""
    pytest.importorskip("torch")
    from transformers import CLIPTextModelWithProjection, Dinov2Model

    for cls, path in ((Dinov2Model, env["options"].vision_encoder),
                      (CLIPTextModelWithProjection, env["options"].text_encoder)):
        _, info = cls.from_pretrained(path, output_loading_info=True)
        assert not any(info[k] for k in ("missing_keys", "unexpected_keys", "mismatched_keys")), (cls, info)


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_extracted_stores_train_and_evaluate_through_train_py(env, tmp_path):
    """Official layout -> extract -> stores -> a few steps of train.py -> tables."""
    from urbannav_jax.cli import train_main

    out = env["options"].out
    train_main(["data.root=" + str(out.parent), "data.dataset=" + out.name, "train.steps=3", "train.log_every=1",
                "train.batch_size=8", "train.controls=[]", "train.progress=false", "data.val_fraction=0",
                f"train.run_dir={tmp_path}", "train.name=e2e", "model.attn_dim=32", "model.num_layers=1",
                "model.num_heads=2", "model.decoder_dims=16,8", "optim.warmup_steps=0", "eval.batch_size=32"])
    results = json.loads((tmp_path / "e2e" / "results.json").read_text())
    assert results["steps"] == 3 and set(results["splits"]) == {"test_seen", "test_unseen"}
    for split in results["splits"].values():
        assert split["num_samples"] > 0
        assert all(np.isfinite(split["exact"][k]) for k in ("AOE", "MAOE", "ADE", "MADE"))
    assert (tmp_path / "e2e" / "main_job.json").is_file()
