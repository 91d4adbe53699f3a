"""The embedded benchmark: determinism, walk kinematics and pose conventions, label geometry,
vocabulary and text features, instruction-dependent turns, split separation, ensure/rebuild."""

import dataclasses
import json
import re

import numpy as np
import pytest

from urbannav_jax.config import SamplerConfig, SynthConfig, to_dict
from urbannav_jax.data.geometry import planar_relative
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.synth import (
    ENCODERS,
    SPLITS,
    Encoders,
    build_benchmark,
    ensure_benchmark,
    generate_split,
    split_city,
    split_trajectory,
)
from urbannav_jax.synth import city as city_mod
from urbannav_jax.synth.build import validate
from urbannav_jax.synth.render import IMAGE_H, IMAGE_W, REACH_BEARING, egocentric
from urbannav_jax.synth.walks import clip_frame_positions, dpvo_poses

TINY = SynthConfig(train_cities=2, walks_per_city=3, test_seen_walks_per_city=2, test_unseen_cities=1,
                   test_unseen_walks_per_city=2, duration_s=90, city_blocks=4, d_v=64, d_t=48)


def hashes(root):
    out = {}
    for split in SPLITS:
        m = json.loads((root / split / "manifest.json").read_text())
        out[split] = {k: v["sha256"] for k, v in m["arrays"].items()}
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "bench"
    return root, build_benchmark(root, TINY)


@pytest.fixture(scope="module")
def train():
    return list(generate_split("train", TINY))


def test_build_writes_three_valid_stores_deterministically(built, tmp_path):
    root, paths = built
    assert set(paths) == set(SPLITS)
    sizes = {"train": 6, "test_seen": 4, "test_unseen": 2}
    ids = []
    for split, path in paths.items():
        store = FeatureStore.open(path)
        store.verify()
        n = sizes[split]
        assert store.counts["trajectories"] == n
        assert store.counts["frames"] == n * TINY.duration_s
        assert store.counts["pose_rows"] == n * TINY.duration_s * 5
        assert store.counts["goals"] > 2 * n and store.counts["targets"] >= store.counts["goals"]
        assert (store.d_v, store.d_t, store.pose_stride) == (TINY.d_v, TINY.d_t, 5)
        assert store.manifest["encoders"] == ENCODERS
        assert store.manifest["source"]["synth_config"] == to_dict(TINY)
        ids += [store.traj_id(i) for i in range(store.num_trajectories)]
    assert len(set(ids)) == len(ids)
    assert all(re.fullmatch(r"city\d{2,4}_walk\d{4}", i) for i in ids)
    again = build_benchmark(tmp_path / "again", TINY)
    assert hashes(tmp_path / "again") == hashes(root)
    assert set(again) == set(SPLITS)


def test_resizing_one_split_leaves_the_others_unchanged(built, tmp_path):
    root, _ = built
    bigger = dataclasses.replace(TINY, test_seen_walks_per_city=3)
    build_benchmark(tmp_path / "b", bigger)
    a, b = hashes(root), hashes(tmp_path / "b")
    assert a["train"] == b["train"] and a["test_unseen"] == b["test_unseen"]
    assert a["test_seen"] != b["test_seen"]


def test_poses_are_smooth_human_walks_in_the_dpvo_convention(train):
    for tr in train:
        p = tr.poses
        assert p.shape == (TINY.duration_s * 5, 7) and tr.visual.shape == (TINY.duration_s, TINY.d_v)
        np.testing.assert_array_equal(p[0], [0, 0, 0, 0, 0, 0, 1])  # the first frame is the origin
        np.testing.assert_allclose(np.linalg.norm(p[:, 3:], axis=1), 1.0, atol=1e-9)
        assert np.abs(p[:, [3, 5]]).max() == 0.0  # heading is a rotation about y only
        step_1hz = np.linalg.norm(np.diff(p[::5][:, [0, 2]], axis=0), axis=1)
        assert 1.0 < step_1hz.mean() < 1.7 and step_1hz.max() < 2.2  # m/s, a human walking
        yaw = 2 * np.arctan2(p[:, 4], p[:, 6])
        assert np.degrees(np.abs(np.diff(np.unwrap(yaw)))).max() < 12.0  # per 0.2 s: no snap turns
        # In each current camera frame (the sampler's inverse(current) @ pose), the next 1 Hz
        # position lies ahead along +z: forward motion shows up as [x, z] with z > 0.
        one = p[::5]
        ahead = np.array([planar_relative(one[i + 1: i + 2], one[i])[0] for i in range(len(one) - 1)])
        angle = np.degrees(np.abs(np.arctan2(ahead[:, 0], ahead[:, 1])))
        assert np.mean(angle < 30) > 0.95


def test_split_trajectory_reproduces_the_generated_one(train):
    one = split_trajectory("train", TINY, 1, 2)
    ref = train[TINY.walks_per_city + 2]
    assert one.traj_id == ref.traj_id == "city01_walk0002"
    np.testing.assert_array_equal(one.poses, ref.poses)
    np.testing.assert_allclose(one.visual, ref.visual, atol=1e-4)  # batched vs single projection
    assert one.targets == ref.targets


def test_vo_noise_and_drift_perturb_positions_only():
    clean = split_trajectory("train", dataclasses.replace(TINY, vo_noise=0.0), 0, 0)
    noisy = split_trajectory("train", dataclasses.replace(TINY, vo_noise=0.05, vo_drift=0.05), 0, 0)
    np.testing.assert_array_equal(clean.walk.xz, noisy.walk.xz)  # the path does not move
    np.testing.assert_array_equal(clean.poses[:, 3:], noisy.poses[:, 3:])
    err = np.linalg.norm(clean.poses[:, :3] - noisy.poses[:, :3], axis=1)
    assert err[0] == 0.0 and 0.02 < err.mean() < 1.0 and err[-100:].mean() > err[:100].mean()


def test_labels_match_the_geometry(built, train):
    root, _ = built
    store = FeatureStore.open(root / "train")
    for tr in train:
        xz, yaw = tr.walk.frames()
        lm = tr.city.landmarks
        assert tr.events, tr.traj_id
        for ev in tr.events:
            assert 0 <= ev.t_g < TINY.duration_s
            d = np.linalg.norm(xz[ev.t_g] - lm.xz[ev.landmark])
            assert ev.distance == pytest.approx(d) and ev.distance < TINY.goal_radius + 2.0
            fwd, lat = egocentric(xz[ev.t_g: ev.t_g + 1], yaw[ev.t_g: ev.t_g + 1], lm.xz[ev.landmark][None])
            assert fwd[0, 0] > 0 and abs(np.arctan2(lat[0, 0], fwd[0, 0])) <= REACH_BEARING + 1e-9
            x1, y1, x2, y2 = ev.bbox
            assert 0 <= x1 < x2 <= IMAGE_W and 0 <= y1 < y2 <= IMAGE_H
            # closest approach follows t_g within a few seconds: the landmark is reached, not glimpsed
            dist = np.linalg.norm(tr.walk.xz - lm.xz[ev.landmark], axis=1)
            assert 0 <= dist.argmin() / 5 - ev.t_g <= 10 and dist.min() < TINY.goal_radius
        # the store holds exactly these labels, sorted by t_g
        rows = np.flatnonzero(np.asarray(store.target_traj) == store.traj_index(tr.traj_id))
        assert [store.instruction(int(store.target_instr[r])) for r in rows] == [t.instruction for t in tr.targets]
        np.testing.assert_array_equal(store.target_goal[rows], [t.t_g for t in tr.targets])
        np.testing.assert_allclose(store.target_distance[rows], [t.distance for t in tr.targets], rtol=1e-6)
        np.testing.assert_allclose(store.target_bbox[rows], [t.bbox for t in tr.targets], rtol=1e-6)


def test_goal_distance_matches_the_stored_poses():
    tr = split_trajectory("train", dataclasses.replace(TINY, vo_noise=0.0), 1, 2)
    yaw0, p0 = tr.walk.yaw[0], tr.walk.xz[0]
    right0, fwd0 = np.array([np.cos(yaw0), -np.sin(yaw0)]), np.array([np.sin(yaw0), np.cos(yaw0)])
    assert tr.events
    for ev in tr.events:  # the landmark in the first camera frame vs the pose row at t_g
        d = tr.city.landmarks.xz[ev.landmark] - p0
        lm_first = np.array([d @ right0, d @ fwd0])
        assert np.linalg.norm(tr.poses[5 * ev.t_g, [0, 2]] - lm_first) == pytest.approx(ev.distance, abs=1e-6)


def test_landmark_vocabulary_and_instructions(train):
    assert len(city_mod.CLASSES) >= 24
    assert len({c.name for c in city_mod.CLASSES}) == len(city_mod.CLASSES)
    city = train[0].city
    assert len(set(city.landmarks.cls.tolist())) >= 24  # a city shows most classes
    named = with_attr = total = 0
    for tr in train:
        lm = tr.city.landmarks
        for t, i in zip(tr.targets, tr.target_landmarks):
            text = t.instruction.lower()
            c = city_mod.CLASSES[lm.cls[i]]
            named += any(n in text for n in (c.name, *c.synonyms))
            words = set(re.findall(r"[a-z]+", text))
            own = {city_mod.COLORS[lm.color[i]], city_mod.MATERIALS[lm.material[i]]}
            if lm.style[i] >= 0:
                own.add(city_mod.STYLES[lm.style[i]])
            detail = lm.detail[i] >= 0 and city_mod.DETAILS[lm.detail[i]] in text
            with_attr += bool(words & own) or detail
            total += 1
    # Noisy instructions may split a noun with a filler or swap an attribute; clean ones do not.
    assert named / total > 0.9 and with_attr / total > 0.85


def test_text_features_live_in_the_landmark_latent_space(train):
    enc = Encoders.of(TINY)
    texts = [t.instruction for tr in train for t in tr.targets]
    f1, f2 = enc.text(texts), enc.text(list(reversed(texts)))
    np.testing.assert_array_equal(f1, f2[::-1])  # a pure function of the string
    assert f1.shape == (len(texts), TINY.d_t) and f1.dtype == np.float32
    assert 0.5 < np.sqrt((f1 ** 2).mean()) < 2.0
    # Cross-modal alignment: among all landmarks of the city, the one an instruction names is
    # (nearly) the most similar to the instruction's latent.
    ranks = []
    for tr in train:
        z = enc.concepts.landmark_latent(tr.city.landmarks)
        z /= np.linalg.norm(z, axis=1, keepdims=True)
        for t, i in zip(tr.targets, tr.target_landmarks):
            sim = z @ enc.text.latent(t.instruction)
            ranks.append((sim > sim[i]).mean())
    assert np.mean(ranks) < 0.02 and np.max(ranks) < 0.1


def test_turns_follow_the_goal_landmark(train):
    """For every sampler start window of every goal, a turn in the 8 future waypoints bends
    towards the side where the goal landmark is: the future path depends on the instruction."""
    s_cfg = SamplerConfig()
    t, h = s_cfg.context, s_cfg.pred
    agree = turns = samples = 0
    for tr in train:
        clean = dpvo_poses(tr.walk, np.random.default_rng(0), vo_noise=0.0, vo_drift=0.0)[::5]
        for ev in tr.events:
            if ev.t_g <= t + s_cfg.search_lower:
                continue
            lm_xz = clip_frame_positions(tr.walk, tr.city.landmarks.xz[ev.landmark])
            lm_pose = np.concatenate([lm_xz, [[0.0, 0.0, 0.0, 1.0]]], axis=1)
            for start in range(max(ev.t_g - s_cfg.search_upper, t), ev.t_g - s_cfg.search_lower + 1):
                s = start - t
                cur = clean[s + t - 1]
                fut = planar_relative(clean[s + t: s + t + h], cur)
                end_dir = fut[-1] - fut[-3]
                angle = np.degrees(np.arctan2(end_dir[0], end_dir[1]))  # + = right
                samples += 1
                if abs(angle) > 45:
                    turns += 1
                    agree += np.sign(angle) == np.sign(planar_relative(lm_pose, cur)[0, 0])
    assert samples > 200
    assert turns / samples > 0.08, (turns, samples)
    assert agree / turns > 0.9, (agree, turns)


def test_unseen_cities_are_new_layouts(built):
    root, _ = built
    seen = [split_city("train", TINY, c) for c in range(TINY.train_cities)]
    unseen = list(generate_split("test_unseen", TINY))
    for tr in unseen:
        assert tr.traj_id.startswith("city1000_")
        assert all(not np.allclose(tr.city.xs, c.xs) and len(tr.city.landmarks) != 0 for c in seen)
    ts = FeatureStore.open(root / "test_seen")
    tr_ids = FeatureStore.open(root / "train")
    seen_cities = {ts.traj_id(i).split("_")[0] for i in range(ts.num_trajectories)}
    train_cities = {tr_ids.traj_id(i).split("_")[0] for i in range(tr_ids.num_trajectories)}
    assert seen_cities == train_cities  # new walks in the training cities


def test_ensure_benchmark_builds_missing_and_rejects_another_config(built, tmp_path):
    root, _ = built
    before = {s: (root / s / "manifest.json").stat().st_mtime_ns for s in SPLITS}
    ensure_benchmark(root, TINY)  # present and matching: nothing is rebuilt
    assert before == {s: (root / s / "manifest.json").stat().st_mtime_ns for s in SPLITS}
    with pytest.raises(ValueError, match=r"feature_noise: store 0.1 vs config 0.3"):
        ensure_benchmark(root, dataclasses.replace(TINY, feature_noise=0.3))
    small = dataclasses.replace(TINY, walks_per_city=1, test_seen_walks_per_city=1, test_unseen_walks_per_city=1)
    fresh = tmp_path / "fresh"
    build_benchmark(fresh, small, splits=("train",))
    paths = ensure_benchmark(fresh, small)
    assert all((p / "manifest.json").is_file() for p in paths.values())
    with pytest.raises(FileExistsError, match="already exists"):
        build_benchmark(fresh, small)


@pytest.mark.parametrize("field, value, message", [
    ("walks_per_city", 0, "synth.walks_per_city: expected 1..5000, got 0"),
    ("duration_s", 10, "synth.duration_s: expected seconds >= 30"),
    ("noisy_instruction_share", 1.5, "synth.noisy_instruction_share: expected a share in"),
])
def test_invalid_config_names_the_field(field, value, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        validate(dataclasses.replace(TINY, **{field: value}))
