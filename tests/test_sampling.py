"""The authors' sampler (docs/REFERENCE.md, "Sampler") against hand-computed expectations."""

import dataclasses

import numpy as np
import pytest

from urbannav_jax.config import SamplerConfig
from urbannav_jax.data.geometry import poses_to_matrices, quat_to_matrix, relative_positions, step_scale
from urbannav_jax.data.sampling import (
    SampleSpec,
    build_sample,
    build_samples,
    draw_spec,
    draw_specs,
    input_noise,
    specs_of,
    usable_goals,
    usable_trajectories,
)
from urbannav_jax.data.store import FeatureStore, Target
from urbannav_jax.data.store_writer import StoreWriter

D_V, D_T, STRIDE, STEP = 3, 2, 5, 0.5
CFG = SamplerConfig()


def yaw_quat(theta: float) -> np.ndarray:
    """[qx, qy, qz, qw] of a rotation by theta about the up axis y."""
    return np.array([0.0, np.sin(theta / 2), 0.0, np.cos(theta / 2)])


def walk(n_1hz: int, direction=(0.0, 0.0, 1.0), yaw: float = 0.0, step: float = STEP) -> np.ndarray:
    """(5 n, 7) 5 Hz rows moving ``step`` metres per second along ``direction`` with a fixed yaw."""
    t = np.arange(STRIDE * n_1hz)[:, None] / STRIDE
    p = np.zeros((STRIDE * n_1hz, 7))
    p[:, :3] = t * step * np.asarray(direction)
    p[:, 3:] = yaw_quat(yaw)
    return p


def feats(n: int, k: int) -> np.ndarray:
    return np.repeat((100 * k + np.arange(n, dtype=np.float32))[:, None], D_V, axis=1)


def box():
    return (0.0, 0.0, 1.0, 1.0)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    path = tmp_path_factory.mktemp("sampling") / "store"
    nan = walk(100)
    nan[STRIDE * 30] = np.nan  # traj_len 30
    with StoreWriter(path, d_v=D_V, d_t=D_T, encoders={"visual": "t", "text": "t"}) as w:
        # 0: straight along +z, 0.5 m/s. Goals at t_g = 18 (not usable: needs > context + 10),
        #    19 (window [0, 1]), 50 (near: 3 instructions), 70 (far), 99.
        w.add_trajectory("straight", walk(100), feats(100, 0), [
            Target(18, "a", 10.0, box()), Target(19, "b", 10.0, box()),
            Target(50, "c0", 1.0, box()), Target(50, "c1", 1.0, box()), Target(50, "c2", 1.0, box()),
            Target(70, "d", 10.0, box()), Target(99, "e", 10.0, box())])
        # 1: truncated at 1 Hz row 30: t_g 29 usable, 35 not (t_g < traj_len fails).
        w.add_trajectory("nan", nan, feats(100, 1), [Target(29, "f", 10.0, box()), Target(35, "g", 10.0, box())])
        # 2: too short to be usable at all (17 < context + max(search_lower, pred) = 18).
        w.add_trajectory("short", walk(17), feats(17, 2), [Target(16, "h", 10.0, box())])
        # 3: yawed 90 degrees (camera forward = world +x), walking along world +x.
        w.add_trajectory("yaw_fwd", walk(40, (1, 0, 0), np.pi / 2), feats(40, 3), [Target(30, "i", 10.0, box())])
        # 4: yawed 90 degrees, walking along world +z: to the camera that is sideways.
        w.add_trajectory("yaw_side", walk(40, (0, 0, 1), np.pi / 2), feats(40, 4), [Target(30, "j", 10.0, box())])
        # 5: standing still: step_scale 0, clamped to min_step_scale.
        w.add_trajectory("still", walk(40, step=0.0), feats(40, 5), [Target(30, "k", 10.0, box())])
        w.finish(text_features=lambda s: np.array([[ord(x[0]), len(x)] for x in s], np.float32))
    return FeatureStore.open(path)


def goal_row(store, traj: int, t_g: int) -> int:
    return int(np.flatnonzero((store.goal_traj == traj) & (store.goal_t == t_g))[0])


def test_usable_trajectories_and_goals(store):
    np.testing.assert_array_equal(usable_trajectories(store, CFG), [True, True, False, True, True, True])
    got = {(int(store.goal_traj[g]), int(store.goal_t[g])) for g in usable_goals(store, CFG)}
    assert got == {(0, 19), (0, 50), (0, 70), (0, 99), (1, 29), (3, 30), (4, 30), (5, 30)}
    sub = usable_goals(store, CFG, trajectories=np.array([1, 3]))
    assert {int(store.goal_traj[g]) for g in sub} == {1, 3}


def test_pose_stride_must_match(store):
    with pytest.raises(ValueError, match="pose_stride 5 != sampler.pose_stride 2"):
        usable_goals(store, dataclasses.replace(CFG, pose_stride=2))


def test_start_window_hits_inclusive_bounds(store):
    rng = np.random.default_rng(0)
    cfg = dataclasses.replace(CFG, arrived_prob=0.0)
    for t_g, lo, hi in ((70, max(70 - 60, 8) - 8, 70 - 10 - 8), (19, 0, 1), (99, 39 - 8, 81)):
        specs = draw_specs(store, np.full(3000, goal_row(store, 0, t_g)), rng, cfg)
        assert specs.start.min() == lo and specs.start.max() == hi, t_g
        assert len(np.unique(specs.start)) == hi - lo + 1
        assert not specs.arrived.any()


def test_arrival(store):
    near, far = goal_row(store, 0, 50), goal_row(store, 0, 70)
    rng = np.random.default_rng(1)
    always = dataclasses.replace(CFG, arrived_prob=1.0)
    s = draw_specs(store, np.full(100, near), rng, always)
    assert s.arrived.all() and (s.start == 50 - 8 - 8).all()
    assert not draw_specs(store, np.full(100, far), rng, always).arrived.any()  # 10 m >= 5 m
    frac = draw_specs(store, np.full(4000, near), rng, CFG).arrived.mean()
    assert abs(frac - CFG.arrived_prob) < 0.04
    sample = build_sample(store, draw_spec(store, near, rng, always), None, always)
    assert sample["arrived"] == 1.0
    np.testing.assert_allclose(sample["goal"], [0.0, 9 * STEP], atol=1e-5)  # current = t_g - 9


def test_instruction_chosen_uniformly(store):
    g = goal_row(store, 0, 50)
    rows = draw_specs(store, np.full(6000, g), np.random.default_rng(2), CFG).target_row
    counts = np.bincount(rows - store.goal_target_offset[g], minlength=3)
    assert counts.shape == (3,) and (np.abs(counts - 2000) < 200).all()


def test_straight_walk_in_step_units(store):
    g = goal_row(store, 0, 70)
    spec = SampleSpec(traj=0, goal_index=g, target_row=int(store.goal_target_offset[g]), start=20, arrived=False)
    s = build_sample(store, spec, None, CFG)
    k = np.arange(1, 9)
    # current pose = 1 Hz pose 27; metres / step_scale (0.5 m) = index differences
    np.testing.assert_allclose(s["waypoints"], np.c_[np.zeros(8), k], atol=1e-5)
    np.testing.assert_allclose(s["past"], np.c_[np.zeros(8), np.arange(-7, 1)], atol=1e-5)
    np.testing.assert_allclose(s["goal"], [0.0, (70 - 27) * STEP], atol=1e-4)  # metres
    assert s["step_scale"] == np.float32(0.5)
    np.testing.assert_array_equal(s["obs"][:, 0], np.arange(20, 28))
    np.testing.assert_array_equal(s["future"][:, 0], np.arange(28, 36))
    np.testing.assert_array_equal(s["text"], [ord("d"), 1])
    assert s["obs"].dtype == np.float16 and s["past"].dtype == np.float32 and s["goal"].shape == (2,)


def test_rotated_camera_frame(store):
    # Yaw 90 degrees about y maps camera forward (+z) to world +x.
    np.testing.assert_allclose(quat_to_matrix(yaw_quat(np.pi / 2)), [[0, 0, 1], [0, 1, 0], [-1, 0, 0]], atol=1e-12)
    for traj, expect in ((3, lambda k: np.c_[np.zeros_like(k), k]),  # walking forward
                         (4, lambda k: np.c_[-k, np.zeros_like(k)])):  # world +z is camera -x
        g = goal_row(store, traj, 30)
        spec = SampleSpec(traj, g, int(store.goal_target_offset[g]), start=5, arrived=False)
        s = build_sample(store, spec, None, CFG)
        np.testing.assert_allclose(s["waypoints"], expect(np.arange(1.0, 9.0)), atol=1e-5)
        np.testing.assert_allclose(s["goal"], expect(np.array([30.0 - 12]))[0] * STEP, atol=1e-4)


def test_relative_positions_match_the_matrix_inverse():
    rng = np.random.default_rng(3)
    poses = np.c_[rng.normal(size=(6, 3)), rng.normal(size=(6, 4))]
    ref = (np.linalg.inv(poses_to_matrices(poses[2:3]))[0] @ poses_to_matrices(poses))[:, :3, 3]
    np.testing.assert_allclose(relative_positions(poses, poses[2]), ref, atol=1e-10)
    np.testing.assert_allclose(relative_positions(poses, poses[2])[2], 0.0, atol=1e-12)
    assert step_scale(poses[:1]) == 0.0


def test_step_scale_clamped(store):
    g = goal_row(store, 5, 30)
    s = build_sample(store, SampleSpec(5, g, int(store.goal_target_offset[g]), 5, False), None, CFG)
    assert store.traj_step_scale[5] == 0.0 and s["step_scale"] == np.float32(CFG.min_step_scale)
    np.testing.assert_array_equal(s["waypoints"], 0.0)


def test_noise_only_on_past(store):
    g = goal_row(store, 0, 70)
    spec = SampleSpec(0, g, int(store.goal_target_offset[g]), 20, False)
    clean = build_sample(store, spec, None, CFG)
    rng = np.random.default_rng(4)
    noisy = [build_sample(store, spec, rng, CFG) for _ in range(300)]
    for s in noisy[:3]:
        for key in ("waypoints", "goal", "obs", "future", "text", "step_scale", "arrived"):
            np.testing.assert_array_equal(s[key], clean[key])
    diff = np.stack([s["past"] for s in noisy]) - clean["past"]
    assert abs(diff.std() - CFG.input_noise) < 0.01 and abs(diff.mean()) < 0.01
    # the noise is added after the division by step_scale: its sigma is in step units
    quiet = build_sample(store, spec, np.random.default_rng(4), dataclasses.replace(CFG, input_noise=0.0))
    np.testing.assert_array_equal(quiet["past"], clean["past"])


def test_window_outside_trajectory_is_rejected(store):
    g = goal_row(store, 1, 29)
    with pytest.raises(ValueError, match="needs 1 Hz poses up to 31 but trajectory 1 has 30"):
        build_sample(store, SampleSpec(1, g, int(store.goal_target_offset[g]), 15, False), None, CFG)


def test_a_batch_is_its_samples_built_one_by_one(store):
    # rows from different trajectories (straight, NaN-truncated, a clamped step scale), with and
    # without arrival: the batch path gathers each row from its own trajectory
    cfg = dataclasses.replace(CFG, arrived_prob=0.5)
    goals = usable_goals(store, cfg)
    specs = draw_specs(store, np.tile(goals, 3), np.random.default_rng(2), cfg)
    assert len(set(specs.traj.tolist())) > 2 and specs.arrived.any() and not specs.arrived.all()
    noise = np.stack([input_noise(np.random.default_rng(i), cfg) for i in range(len(specs))])
    batch = build_samples(store, specs, noise, cfg)
    for i in range(len(specs)):
        one = build_sample(store, specs[i], np.random.default_rng(i), cfg)
        for key, value in one.items():
            np.testing.assert_array_equal(batch[key][i], value, err_msg=f"row {i} {key}")
    assert batch["obs"].shape == (len(specs), cfg.context, D_V) and batch["past"].dtype == np.float32


def test_a_bad_spec_in_a_batch_is_named(store):
    g = goal_row(store, 1, 29)
    good = draw_spec(store, goal_row(store, 0, 70), np.random.default_rng(0), CFG)
    bad = SampleSpec(1, g, int(store.goal_target_offset[g]), 15, False)
    with pytest.raises(ValueError, match=r"start=15.*needs 1 Hz poses up to 31 but trajectory 1 has 30"):
        build_samples(store, specs_of([good, bad]), None, CFG)


def test_draw_spec_deterministic(store):
    g = goal_row(store, 0, 70)
    a = draw_spec(store, g, np.random.default_rng(5), CFG)
    b = draw_spec(store, g, np.random.default_rng(5), CFG)
    assert a == b and isinstance(a.start, int) and a.traj == 0 and a.goal_index == g


def test_draw_spec_equals_vectorised_draw(store):
    cfg = dataclasses.replace(CFG, arrived_prob=0.5)
    arrivals = 0
    for g in usable_goals(store, cfg):
        for seed in range(30):
            one = draw_spec(store, int(g), np.random.default_rng(seed), cfg)
            vec = draw_specs(store, np.array([g]), np.random.default_rng(seed), cfg)[0]
            assert one == vec, (seed, one, vec)
            arrivals += one.arrived
    assert arrivals > 0  # both branches compared
