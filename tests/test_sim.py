"""The closed-loop simulator: oracle success, collisions, SPL, the unicycle, the benchmark's own
features of a pose, and a random-init policy run end to end through the CLI."""

import dataclasses
import math

import numpy as np
import pytest

from urbannav_jax.config import SynthConfig
from urbannav_jax.runtime.controller import Command, Pose2D, integrate
from urbannav_jax.sim import episodes as E
from urbannav_jax.sim import world
from urbannav_jax.sim.agents import OracleDriver, PolicyDriver, SimConfig
from urbannav_jax.sim.cli import ClosedLoopError, main
from urbannav_jax.sim.rollout import EpisodeResult, run_episode, spl
from urbannav_jax.synth.build import Encoders, split_trajectory
from urbannav_jax.synth.walks import POSE_HZ

# Small cities and features: cheap to generate, long enough routes (40-80 m street pitch).
TINY = SynthConfig(train_cities=2, walks_per_city=2, test_seen_walks_per_city=1, test_unseen_cities=1,
                   test_unseen_walks_per_city=1, duration_s=30, city_blocks=3, d_v=24, d_t=16)


@pytest.fixture(scope="module")
def enc():
    return Encoders.of(TINY)


def test_oracle_reaches_the_goal_on_a_fixed_episode_set(enc):
    sim = SimConfig()
    eps = [e for split in E.SPLITS for cond in ("normal", "obstructed") for e in E.episode_set(TINY, split, cond, 5, 0)]
    assert {e.bucket for e in eps} == set(E.BUCKETS)  # every decision bucket is represented
    assert all(E.ROUTE_M[0] <= e.shortest_m <= E.ROUTE_M[1] for e in eps)
    assert all(e.goal_visible_at_start == (e.condition != "obstructed") for e in eps)
    results = [run_episode(e, "oracle", OracleDriver(e, sim, E.city(TINY, e.split, e.city_index)), enc, TINY, sim, 0)
               for e in eps]
    rate = np.mean([r.success for r in results])
    assert rate >= 0.95, [(r.episode_id, r.outcome) for r in results if not r.success]
    assert all(r.path_m > 0.8 * r.shortest_m for r in results if r.success)


def test_buildings_and_pedestrians_are_collisions():
    c = E.city(TINY, "seen", 0)
    centre = np.array([(c.xs[0] + c.xs[1]) / 2, (c.zs[0] + c.zs[1]) / 2])
    assert world.hits_building(c, centre, 0.25)
    walk_line = np.array([c.xs[0] + c.walk_inset, centre[1]])  # the middle of a sidewalk
    assert not world.hits_building(c, walk_line, 0.25)
    facade = np.array([c.xs[0] + c.facade_inset + 0.1, centre[1]])  # just inside a facade
    assert world.hits_building(c, facade, 0.25)
    assert not world.hits_building(c, np.array([c.xs[0], centre[1]]), 0.25)  # a street
    clock = 123.0
    q = c.pedestrians.positions(np.array([clock]))[0]
    assert world.hit_pedestrian(c, q[3] + np.array([0.3, 0.0]), clock, 0.5) >= 0
    far = np.array([-500.0, -500.0])
    assert world.hit_pedestrian(c, far, clock, 0.5) == -1


class _Reckless(PolicyDriver):
    """A policy driver that ignores what it sees and turns hard right: into the block."""

    def __init__(self):
        self.image_size = None
        self.nav = type("Nav", (), {"config": SimConfig()})()  # warm-up reads nav.config.context
        self.nav.config = type("Cfg", (), {"context": 8})()

    def warm_up(self, features, odometry, pixels):
        assert len(features) == len(odometry) == 7  # the walk that led to the start

    def act(self, feature, odometry, pixels):
        return Command(1.4, -0.8), False, 0.0


def test_a_run_into_a_building_ends_the_episode(enc):
    ep = E.draw_episode(TINY, "seen", "normal", 0, 0)
    r = run_episode(ep, "reckless", _Reckless(), enc, TINY, SimConfig(pedestrians_collide=False), 0)
    assert r.outcome == "building" and not r.success and r.collision and r.spl == 0.0
    c = E.city(TINY, "seen", ep.city_index)
    assert world.hits_building(c, r.path[-1], SimConfig().body_radius_m)
    assert not any(world.hits_building(c, p, SimConfig().body_radius_m) for p in r.path[:-1])


def test_spl_arithmetic():
    assert spl(True, 40.0, 50.0) == pytest.approx(0.8)
    assert spl(True, 40.0, 30.0) == 1.0  # a path shorter than the route (cut corners) counts as shortest
    assert spl(False, 40.0, 40.0) == 0.0
    r = EpisodeResult("e", "m", "success", 80.0, 60.0, 2.0, 50, np.zeros((1, 2)))
    assert r.spl == pytest.approx(0.75) and not r.collision


def test_unicycle_matches_the_controllers_integration():
    xz, psi = np.array([3.0, -2.0]), 0.7
    for cmd in (Command(1.2, 0.0), Command(1.0, 0.5), Command(0.8, -0.9)):
        new_xz, new_psi = world.unicycle(xz, psi, cmd, 1.5)
        ref = integrate(world.to_pose2d(xz, psi), cmd, 1.5)
        ref_xz, ref_psi = world.from_pose2d(ref)
        np.testing.assert_allclose(new_xz, ref_xz, atol=1e-9)
        assert math.isclose(math.remainder(new_psi - ref_psi, 2 * math.pi), 0.0, abs_tol=1e-9)
    # a left turn of pi/2 along a unit-radius arc, facing +z at the start: ends at (-1, 1) facing -x
    end, end_psi = world.unicycle(np.zeros(2), 0.0, Command(1.0, 1.0), math.pi / 2)
    np.testing.assert_allclose(end, [-1.0, 1.0], atol=1e-9)
    assert end_psi == pytest.approx(-math.pi / 2)
    assert world.from_pose2d(world.to_pose2d(xz, psi))[1] == pytest.approx(psi)
    assert world.to_pose2d(np.zeros(2), 0.0) == Pose2D(0.0, 0.0, 0.0)


def test_features_of_a_pose_equal_the_stored_frames(enc):
    tr = split_trajectory("train", TINY, 0, 1, enc)
    xz, yaw = tr.walk.frames()
    seq = np.random.SeedSequence(TINY.seed, spawn_key=(20, 0, 1))  # the train walk stream, city 0, walk 1
    _, _, feat_s, _ = seq.spawn(4)
    rng = np.random.default_rng(feat_s)
    c = E.city(TINY, "seen", 0)
    extent = np.stack([xz.min(0), xz.max(0)])  # the walk's extent sets which landmarks the scene sums
    got = np.stack([world.observe(enc, c, xz[i], yaw[i], tr.walk.clock + i, rng, TINY.feature_noise, extent)
                    for i in range(len(xz))])
    np.testing.assert_allclose(got, tr.visual, rtol=1e-5, atol=1e-5)
    # The default box holds every landmark that contributes: the noiseless stored frames, except
    # for the faint ones past VIEW_RANGE that the walk's own box left out.
    clean = enc.visual.project(enc.visual.scene(c, xz, yaw, tr.walk.clock + np.arange(len(xz), dtype=np.float64)))
    alone = world.observe(enc, c, xz[0], yaw[0], tr.walk.clock, None, 0.0)
    np.testing.assert_allclose(alone, clean[0], atol=1e-3)
    assert len(xz) == TINY.duration_s and tr.walk.xz.shape[0] == TINY.duration_s * POSE_HZ


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    from export_runs import make_run_dir

    path = tmp_path_factory.mktemp("runs") / "tiny"
    run = make_run_dir(path, d_v=TINY.d_v, d_t=TINY.d_t)
    cfg = run.config
    run.write_config(dataclasses.replace(cfg, synth=TINY, data=dataclasses.replace(cfg.data, dataset="urbannav_synth"),
                                         train=dataclasses.replace(cfg.train, name="tiny")))
    return path


def test_a_random_policy_runs_end_to_end_through_the_cli_deterministically(tiny_run, tmp_path):
    args = [str(tiny_run), "--episodes", "1", "--split", "seen", "--conditions", "normal", "obstructed"]
    assert main([*args, "--out", str(tmp_path / "a"), "--video", "1"]) == 0
    assert main([*args, "--out", str(tmp_path / "b"), "--video", "0"]) == 0
    for name in ("conditions_seen.csv", "decisions_seen.csv", "episodes.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    rows = (tmp_path / "a" / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3  # header + 2 episodes x (policy, random instruction, oracle)
    assert {r.split(",")[1] for r in rows[1:]} == {"tiny", "tiny (random instruction)", "oracle"}
    assert (tmp_path / "a" / "episodes.mp4").stat().st_size > 1000
    md = (tmp_path / "a" / "conditions_seen.md").read_text()
    assert "oracle" in md and "Obstructed SR" in md


def test_bad_run_dir_is_a_one_line_user_error(tmp_path):
    with pytest.raises(ClosedLoopError, match="config.yaml and params.safetensors"):
        main([str(tmp_path)])


def test_a_pixel_policy_gets_the_benchmarks_drawn_frames(tmp_path):
    from export_runs import make_run_dir

    path = tmp_path / "tiny_image"
    run = make_run_dir(path, fusion="film_image", d_v=TINY.d_v, d_t=TINY.d_t)
    cfg = run.config
    run.write_config(dataclasses.replace(cfg, synth=TINY, data=dataclasses.replace(cfg.data, dataset="urbannav_synth")))
    out = tmp_path / "out"
    assert main([str(path), "--episodes", "1", "--split", "unseen", "--conditions", "night", "--no-oracle",
                 "--no-random-instruction", "--video", "0", "--out", str(out)]) == 0
    rows = (out / "episodes.csv").read_text().splitlines()
    assert len(rows) == 2 and ",unseen,night," in rows[1]


def test_decision_windows_score_the_chosen_splits_walks(tiny_run, tmp_path):
    import json

    from urbannav_jax.sim import decision_windows

    out = tmp_path / "dw.json"
    assert decision_windows.main([str(tiny_run), "--split", "train", "--walks", "2", "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    assert report["split"] == "train" and report["windows"] > 0
    for s in (report["tiny"], report["tiny (shuffled instructions)"]):
        assert 0.0 <= s["turn_side_accuracy"] <= 1.0 and s["final_error_steps"] > 0
    # the tiny unseen city's single 30 s walk has no decision: a clear error, not a NumPy one
    with pytest.raises(decision_windows.ClosedLoopError, match="no decision windows"):
        decision_windows.main([str(tiny_run), "--split", "test_unseen", "--out", str(tmp_path / "u.json")])
    assert not (tmp_path / "u.json").exists()


def test_a_pose_with_no_landmark_in_range_sees_none(enc):
    # an agent that wanders far off the map: the scene has no landmark term, and no shape error
    c = E.city(TINY, "seen", 0)
    scene = enc.visual.scene(c, np.full((3, 2), 1e5), np.zeros(3), np.zeros(3))
    assert scene.shape[0] == 3 and np.isfinite(scene).all()
    feature = world.observe(enc, c, np.array([1e5, 1e5]), 0.0, 0.0, None, 0.0)
    assert feature.shape == (TINY.d_v,) and np.isfinite(feature).all()


@pytest.mark.parametrize("flag, value", [("--arrival-threshold", "1.5"), ("--arrival-steps", "0")])
def test_a_bad_arrival_rule_is_refused_before_any_episode(tiny_run, tmp_path, flag, value):
    with pytest.raises(ClosedLoopError, match=flag):
        main([str(tiny_run), flag, value, "--out", str(tmp_path / "cl")])
    assert not (tmp_path / "cl").exists()
