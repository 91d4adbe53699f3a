"""The closed-loop simulator: oracle success, collisions, SPL, the unicycle, the benchmark's own
features of a pose, and a random-init policy run end to end through the CLI."""

import dataclasses
import json
import math
from collections import deque

import numpy as np
import pytest

from urbannav_jax.config import SimConfig, SynthConfig
from urbannav_jax.runtime.controller import Command, Pose2D, integrate
from urbannav_jax.sim import episodes as E
from urbannav_jax.sim import world
from urbannav_jax.sim.agents import (
    MODE_PROBS,
    MODES,
    OracleDriver,
    PathMemory,
    PolicyDriver,
    steps_after_arrival,
)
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


def test_routes_never_come_back_through_a_corner():
    for split in E.SPLITS:
        for e in E.episode_set(TINY, split, "obstructed", 8, 0):  # unseen 5 used to turn back
            corners = [tuple(np.round(v, 6)) for v in e.route[1:-1]]
            assert len(set(corners)) == len(corners), (e.episode_id, e.route)


def _oncoming(c, ep, ahead_m: float, speed: float = 1.2):
    """One pedestrian on the walking line of the start's block face, ``ahead_m`` in front of the
    start at t = 0 and walking towards it."""
    from urbannav_jax.synth.city import Pedestrians

    i = int(np.searchsorted(c.xs, ep.start_xz[0])) - 1
    j = int(np.searchsorted(c.zs, ep.start_xz[1])) - 1
    x0, z0 = c.xs[i] + c.walk_inset, c.zs[j] + c.walk_inset
    x1, z1 = c.xs[i + 1] - c.walk_inset, c.zs[j + 1] - c.walk_inset
    w, d = x1 - x0, z1 - z0
    ahead = np.array([math.sin(ep.start_psi), math.cos(ep.start_psi)])
    x, z = ep.start_xz + ahead_m * ahead
    # Arc length along the loop (counter-clockwise from (x0, z0), as Pedestrians.positions walks it)
    # and the loop's direction there.
    sides = [(abs(z - z0), x - x0, (1, 0)), (abs(x - x1), w + z - z0, (0, 1)),
             (abs(z - z1), w + d + x1 - x, (-1, 0)), (abs(x - x0), 2 * w + d + z1 - z, (0, -1))]
    _, u, way = min(sides, key=lambda t: t[0])
    v = -speed if np.dot(way, ahead) > 0 else speed
    return Pedestrians(rect=np.array([[x0, z0, x1, z1]]), speed=np.array([v]), phase=np.array([u - v * ep.clock]))


def test_the_oracle_steps_aside_for_a_pedestrian_walking_its_line(enc, monkeypatch):
    from urbannav_jax.sim import rollout

    ep = next(e for e in (E.draw_episode(TINY, "seen", "normal", i, 0) for i in range(40))
              if np.linalg.norm(e.route[1] - e.route[0]) >= 25.0)
    c = E.city(TINY, "seen", ep.city_index)
    one = _oncoming(c, ep, ahead_m=12.0)
    lone = dataclasses.replace(c, pedestrians=one)
    monkeypatch.setattr(rollout, "city", lambda *args: lone)
    sim = SimConfig()
    r = run_episode(ep, "oracle", OracleDriver(ep, sim, lone), enc, TINY, sim, 0)
    assert r.outcome == "success"
    dt = 1.0 / (sim.obs_hz * sim.substeps)
    times = ep.clock + dt * np.arange(len(r.path))
    gap = np.linalg.norm(one.positions(times)[:, 0] - r.path, axis=1)
    assert 2 * sim.body_radius_m < gap.min() < 3.0  # it met the pedestrian, and passed it
    # Walking the line at the walkers' pace without stepping aside would have hit it.
    ahead = np.array([math.sin(ep.start_psi), math.cos(ep.start_psi)])
    line = ep.start_xz + (sim.step_length_m * (times - ep.clock))[:, None] * ahead
    assert np.linalg.norm(one.positions(times)[:, 0] - line, axis=1).min() < 2 * sim.body_radius_m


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


def test_a_pedestrian_contact_counts_when_the_agent_drives_into_it():
    from urbannav_jax.sim.rollout import _pedestrian_collision

    c = E.city(TINY, "seen", 0)
    clock = 50.0
    ped = c.pedestrians.positions(np.array([clock]))[0, 0]
    psi = 0.3  # faces (sin psi, cos psi)
    ahead = np.array([math.sin(psi), math.cos(psi)])
    walking, standing = Command(1.2, 0.0), Command(0.0, 0.4)

    def hit(xz, command, rule="at_fault"):
        return _pedestrian_collision(c, xz, psi, command, clock, SimConfig(pedestrian_collisions=rule))

    behind_it, in_front_of_it = ped - 0.3 * ahead, ped + 0.3 * ahead  # the pedestrian ahead / behind
    assert hit(behind_it, walking)
    assert not hit(behind_it, standing)  # it walked into an agent standing still
    assert not hit(in_front_of_it, walking)  # it caught up with the agent from behind
    assert hit(in_front_of_it, walking, "any") and hit(behind_it, standing, "any")
    assert not hit(behind_it, walking, "none")
    assert not hit(ped + np.array([5.0, 5.0]), walking, "any")  # nobody there
    with pytest.raises(ValueError, match="pedestrian_collisions"):
        SimConfig(pedestrian_collisions="sometimes")


def test_after_the_arrival_rule_fires_the_agent_drives_on_to_the_labels_goal_frame():
    """An arrived sample's current frame is pred + 1 frames before its goal frame: a policy that
    reports arrival from its first frame on is driven pred + 1 steps, then stops."""
    from types import SimpleNamespace

    sim, pred = SimConfig(), 8
    driver = PolicyDriver.__new__(PolicyDriver)
    streak = iter(range(1, 100))
    driver.nav = SimpleNamespace(step=lambda **_: SimpleNamespace(
        arrived_streak=next(streak), command=Command(1.3, 0.0), arrival_prob=0.9, waypoints=np.zeros((pred, 2))))
    driver.arrival_steps, driver.countdown = sim.arrival_steps, None
    driver.horizon = steps_after_arrival(pred, sim)  # as PolicyDriver.__init__ sets it
    driver.memory = None  # one path: no memory over path scores
    driver.context = deque(maxlen=8)
    moves = 0
    while not driver.act(None, None, None)[1]:
        moves += 1
    assert moves == pred + 1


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
    r = run_episode(ep, "reckless", _Reckless(), enc, TINY, SimConfig(pedestrian_collisions="none"), 0)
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
    assert main([*args, "--out", str(tmp_path / "b"), "--video", "0", "--maps", "0"]) == 0
    for name in ("conditions_seen.csv", "decisions_seen.csv", "episodes.csv"):
        assert (tmp_path / "a" / name).read_text() == (tmp_path / "b" / name).read_text()
    rows = (tmp_path / "a" / "episodes.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 3  # header + 2 episodes x (policy, random instruction, oracle)
    assert {r.split(",")[1] for r in rows[1:]} == {"tiny", "tiny (random instruction)", "oracle"}
    assert (tmp_path / "a" / "episodes.mp4").stat().st_size > 1000
    # a map per episode of the run's own policy (2 episodes: seen x normal, obstructed), none with --maps 0
    maps = sorted((tmp_path / "a" / "maps").glob("*.png"))
    ids = sorted(r.split(",")[0] for r in rows[1:] if r.split(",")[1] == "tiny")
    assert [m.stem for m in maps] == ids and not (tmp_path / "b" / "maps").exists()
    import cv2

    for m in maps:
        img = cv2.imread(str(m))
        walk_px = np.all(img == (220, 60, 60), axis=-1).sum()  # the agent's path and its end (BGR)
        cross_px = np.all(img == (0, 255, 255), axis=-1).sum()  # or the cross where it collided
        goal_px = np.all(img == (30, 30, 220), axis=-1).sum()  # the goal's circle
        assert img.shape[0] > 100 and img.shape[1] > 100 and img.std() > 10 and goal_px > 10
        assert walk_px + cross_px > 30, (m.name, walk_px, cross_px)
    md = (tmp_path / "a" / "conditions_seen.md").read_text()
    assert "oracle" in md and "Obstructed SR" in md
    tests = json.loads((tmp_path / "a" / "closed_loop.json").read_text())["significance"]
    assert tests["seen"]["oracle"]["against"] == "tiny" and tests["seen"]["oracle"]["shared_episodes"] == 2
    assert "McNemar p" in (tmp_path / "a" / "significance.md").read_text()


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

    from urbannav_jax.projects.grounding import decision_windows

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


@pytest.mark.parametrize("flag, value", [("--arrival-threshold", "1.5"), ("--arrival-steps", "0"),
                                         ("--drive-on", "soon"), ("--drive-on", "-3"), ("--mode-memory", "1.0"),
                                         ("--arrival-threshold", "nan"), ("--video", "-1")])
def test_a_bad_arrival_rule_is_refused_before_any_episode(tiny_run, tmp_path, flag, value):
    with pytest.raises(ClosedLoopError, match=flag):
        main([str(tiny_run), flag, value, "--out", str(tmp_path / "cl")])
    assert not (tmp_path / "cl").exists()


def test_options_are_checked_before_any_policy_loads(tmp_path):
    (tmp_path / "afile").write_text("keep")
    missing = str(tmp_path / "no_run")  # never read: each bad option is found first
    with pytest.raises(ClosedLoopError, match=r"^--out .*afile: is a file; expected an output directory$"):
        main([missing, "--out", str(tmp_path / "afile")])
    with pytest.raises(ClosedLoopError, match=r"^--mode-memory nan: expected a number in \[0, 1\)$"):
        main([missing, "--mode-memory", "nan"])
    assert (tmp_path / "afile").read_text() == "keep"


def test_sim_overrides_then_the_flags_set_the_closed_loops_constants(tmp_path):
    from urbannav_jax.config import ConfigError
    from urbannav_jax.sim.cli import _parser, sim_config

    args = _parser().parse_intermixed_args(["run", "sim.max_v=1.1", "--arrival-steps", "3", "sim.arrival_steps=5"])
    sim = sim_config(args, [])
    assert (sim.max_v, sim.arrival_steps, sim.substeps) == (1.1, 3, SimConfig().substeps)  # the flag wins
    missing = str(tmp_path / "no_run")  # never read: the overrides are checked first
    with pytest.raises(ConfigError, match=r"^override 'sim.max_v=-1': sim.max_v=-1.0: expected > 0$"):
        main([missing, "sim.max_v=-1"])
    with pytest.raises(ClosedLoopError, match="override 'train.steps=3': only sim.\\* keys apply here"):
        main([missing, "--compare", "other_run", "train.steps=3"])
    with pytest.raises(ConfigError, match="sim.facing_deg=200.0: expected in \\(0, 180\\] degrees"):
        SimConfig(facing_deg=200.0)  # built in code, checked all the same


class _ConstantArrival:
    """A run's policy (its config) whose arrival head says ``prob`` on every window."""

    def __init__(self, cfg, prob: float):
        self.cfg, self.prob = cfg, prob

    def __call__(self, **inputs):
        from urbannav_jax.runtime import bundle

        n = len(inputs[bundle.OBS_FEATURES])
        assert inputs[bundle.OBS_FEATURES].shape[1] == inputs[bundle.PAST_POSES].shape[1] == self.cfg.sampler.context
        np.testing.assert_allclose(inputs[bundle.PAST_POSES][:, -1], 0.0, atol=1e-6)  # the current frame's own
        return {bundle.ARRIVAL_PROB: np.full(n, self.prob, np.float32)}


class _PixelPolicy(_ConstantArrival):
    reads_pixels = True

    def __call__(self, **inputs):
        raise AssertionError("a policy that reads pixels is not run on the training walks")


def test_drive_on_is_calibrated_on_the_training_walks(tiny_run, enc):
    from urbannav_jax.run_files import RunDir
    from urbannav_jax.sim.arrival import calibrate

    cfg = RunDir(tiny_run).config
    sim, look_back = SimConfig(), 12  # the tiny walks last 30 s
    always = calibrate(_ConstantArrival(cfg, 0.9), enc, sim, walks_per_city=2, look_back=look_back, min_firings=1)
    assert always.approaches > 0 and always.fired == always.approaches
    # fires on the second frame of each look-back (two arrived frames in a row): look_back - 1 ahead
    assert set(always.offsets) == {look_back - 1} and always.drive_on == look_back - 1
    never = calibrate(_ConstantArrival(cfg, 0.1), enc, sim, walks_per_city=2, look_back=look_back)
    rare = calibrate(_ConstantArrival(cfg, 0.9), enc, sim, walks_per_city=2, look_back=look_back,
                     min_firings=always.fired + 1)  # too few firings for a median: the label's count
    assert rare.fired == always.fired and rare.drive_on == steps_after_arrival(cfg.sampler.pred, sim)
    pixels = calibrate(_PixelPolicy(cfg, 0.9), enc, sim, walks_per_city=2, look_back=look_back, min_firings=1)
    assert pixels.approaches == 0 and pixels.drive_on == steps_after_arrival(cfg.sampler.pred, sim)
    assert never.fired == 0 and never.drive_on == steps_after_arrival(cfg.sampler.pred, sim)
    assert never.to_json()["offset_counts"] == {} and always.to_json()["offset_counts"] == {look_back - 1: always.fired}


def test_reach_counts_coming_by_the_landmark_even_without_stopping(enc):
    from urbannav_jax.sim.scoring import breakdown, decisions_table

    ep = E.draw_episode(TINY, "seen", "normal", 0, 0)
    sim = SimConfig(pedestrian_collisions="none")
    walker = OracleDriver(ep, sim, E.city(TINY, ep.split, ep.city_index))
    walker.act = lambda xz, psi, clock, act=walker.act: (act(xz, psi, clock)[0], False)  # never stops
    r = run_episode(ep, "walker", walker, enc, TINY, sim, 0)
    assert r.outcome == "timeout" and r.reached and not r.success
    reckless = run_episode(ep, "reckless", _Reckless(), enc, TINY, sim, 0)
    assert not reckless.reached
    table = decisions_table(breakdown([ep], [r, reckless]), "seen")
    col = [c.key for c in table.columns].index(f"d{ep.bucket}_reach")
    assert [row[col] for row in table.rows] == [100.0, 0.0]


def test_a_turn_counts_as_taken_only_along_the_routes_way():
    from urbannav_jax.sim.rollout import turn_vertices, turns

    route = np.array([[0.0, 0.0], [0.0, 20.0], [15.0, 20.0], [15.0, 21.0]])  # a right turn at (0, 20)
    assert list(turn_vertices(route)) == [1]  # the last one, 1 m before the end, is the stop's business
    line = lambda a, b, n=80: np.linspace(a, b, n)  # noqa: E731
    followed = np.concatenate([line([0, 0], [0, 20]), line([0, 20], [10, 20])])
    straight_on = line([0, 0], [0, 40])
    short = line([0, 0], [0, 14])
    cut = np.concatenate([line([0, 0], [0, 17.5]), line([0, 17.5], [2.5, 20]), line([2.5, 20], [10, 20])])
    sight = np.array([True])
    assert turns(route, followed, sight) == (1, 1, 1, 1)  # came to the turn and took it
    assert turns(route, straight_on, sight) == (1, 0, 1, 0)  # came to it and walked on across the street
    assert turns(route, short, sight) == (0, 0, 0, 0)  # stopped (or collided) before the corner
    assert turns(route, cut) == (1, 1, 0, 0)  # rounding the corner is still taking it; not in sight
    assert turns(np.array([[0.0, 0.0], [0.0, 30.0]]), straight_on) == (0, 0, 0, 0)  # no turn on the route


def test_the_approach_scores_the_side_the_plan_bends_to_before_a_turn_in_sight():
    from urbannav_jax.sim.rollout import approach_sides

    route = np.array([[0.0, 0.0], [0.0, 20.0], [15.0, 20.0], [15.0, 40.0]])  # right at (0, 20), then left
    poses = [np.array([0.0, z]) for z in range(0, 20)]  # walking up to the first corner
    right, left = np.array([[0.0, 1.0], [3.0, 4.0]]), np.array([[0.0, 1.0], [-3.0, 4.0]])
    sight = np.array([True, False])
    assert approach_sides(route, poses, [right] * 20, sight) == (7, 7)  # 8 to 1 m before: z = 12 .. 18
    assert approach_sides(route, poses, [left] * 20, sight) == (7, 0)
    assert approach_sides(route, poses, [right] * 20, np.array([False, False])) == (0, 0)
    off = [np.array([0.0, z]) if z < 10 else np.array([8.0, z]) for z in range(0, 20)]
    assert approach_sides(route, off, [right] * 20, sight) == (0, 0)  # left the route before the approach
    # the second corner turns left: a plan bending left is right there
    poses2 = [np.array([x, 20.0]) for x in np.arange(0.0, 15.0)]
    assert approach_sides(route, poses + poses2, [right] * 20 + [left] * 15, np.array([False, True])) == (7, 7)


def test_a_turn_is_in_sight_when_the_goal_shows_on_the_approach(monkeypatch):
    from urbannav_jax.sim import rollout

    route = np.array([[0.0, 0.0], [0.0, 20.0], [15.0, 20.0], [15.0, 40.0]])  # right, then left
    seen_from = {}

    def visibility(c, xz, yaw, idx):  # "visible" from cameras facing +z whose z passes a threshold
        return ((np.abs(yaw) < 0.1) & (xz[:, 1] >= seen_from["z"]))[:, None].astype(float)

    monkeypatch.setattr(rollout, "landmark_visibility", visibility)
    seen_from["z"] = 12.0  # within the last 15 m before the first corner, facing along the street
    assert list(rollout.turns_in_sight(None, route, 0)) == [True, False]  # the second approach faces +x
    seen_from["z"] = 4.0  # only from farther back than the walkers choose their goals
    monkeypatch.setattr(rollout, "landmark_visibility",
                        lambda c, xz, yaw, idx: (xz[:, 1] < seen_from["z"])[:, None].astype(float))
    assert list(rollout.turns_in_sight(None, route, 0)) == [False, False]


def test_the_decisions_table_scores_the_turns():
    from urbannav_jax.sim.scoring import breakdown, decisions_table

    ep = E.draw_episode(TINY, "seen", "normal", 0, 0)
    rs = [EpisodeResult(ep.episode_id, m, "timeout", 1.0, 1.0, 1.0, 1, np.zeros((0, 2)), False, came, took)
          for m, came, took in (("a", 2, 1), ("b", 0, 0))]
    table = decisions_table(breakdown([ep], rs), "seen")
    keys = [c.key for c in table.columns]
    assert [row[keys.index("turns_taken")] for row in table.rows][0] == 50.0
    assert [row[keys.index("turns_n")] for row in table.rows] == [2.0, 0.0]
    assert np.isnan(table.rows[1][keys.index("turns_taken")])
    rs = [dataclasses.replace(rs[0], approach_steps=8, approach_right=6), rs[1]]
    table = decisions_table(breakdown([ep], rs), "seen")
    assert table.rows[0][keys.index("approach_side")] == 75.0 and table.rows[0][keys.index("approach_n")] == 8.0
    assert np.isnan(table.rows[1][keys.index("approach_side")])


def test_recorded_states_carry_what_the_policy_saw_and_the_walkers_way(tiny_run, tmp_path):
    from random_store import make_random_store

    from urbannav_jax.projects.grounding import dagger
    from urbannav_jax.projects.grounding.recorded import RecordedSamples
    from urbannav_jax.run_files import RunDir

    out, near_turns = tmp_path / "states.npz", tmp_path / "turns.npz"
    assert dagger.main([str(tiny_run), "--episodes", "2", "--out", str(out), "--all-states"]) == 0
    assert dagger.main([str(tiny_run), "--episodes", "2", "--out", str(near_turns)]) == 0
    cfg = RunDir(tiny_run).config
    store = make_random_store(tmp_path / "store", n_traj=2, frames=40, d_v=TINY.d_v, d_t=TINY.d_t, step=1.0,
                              first_goal=0)
    rec = RecordedSamples.open(out, store, cfg.sampler, dataclasses.asdict(TINY))
    a = rec.arrays
    n, t = len(rec), cfg.sampler.context
    assert n > 0 and a["obs"].shape == (n, t, TINY.d_v) and (a["arrived"] == 0).all()
    np.testing.assert_allclose(a["past"][:, -1], 0.0, atol=1e-6)  # the current pose is the origin
    # the walkers' next 1 Hz position: a step ahead on the line, at most a few off it
    step = np.linalg.norm(a["waypoints"][:, 0], axis=1)
    assert 0.9 < np.median(step) < 1.1 and step.max() < 3.2, step
    # the context's last feature is the current frame, what the policy saw at that step
    assert not np.allclose(a["obs"][:, -1], a["obs"][:, 0])
    with np.load(out) as f:
        meta = json.loads(str(f["meta"]))
    assert meta["context"] == t and len(meta["episodes"]) == 3 * 2
    assert sum(r["samples"] for r in meta["episodes"]) == n
    # by default only the states about the route's turns: a subset of the same drive's states
    with np.load(near_turns) as f:
        some = f["obs"]
    assert 0 < len(some) < n and all((a["obs"] == x).all(axis=(1, 2)).any() for x in some)


class _TwoPaths:
    """A two-path policy: a left and a right turn, with the scores given step by step."""

    spec = None

    def __init__(self, scores):
        self.scores = iter(scores)

    def __call__(self, **inputs):
        from urbannav_jax.runtime import bundle

        bend = np.linspace(0.0, 2.0, 8) ** 2 / 4
        z = np.arange(1.0, 9.0)
        modes = np.stack([np.stack([-bend, z], -1), np.stack([bend, z], -1)])[None]  # (1, 2, 8, 2)
        p = next(self.scores)
        return {bundle.WAYPOINTS: modes[:, int(p < 0.5)], MODES: modes, MODE_PROBS: np.array([[p, 1 - p]])}


def _follow(memory: float, scores) -> list[str]:
    """Walk straight ahead one step per call; which way each step's chosen path bends."""
    from urbannav_jax.runtime import bundle

    mem = PathMemory(_TwoPaths(scores), memory, metres_per_step=1.3)
    sides = []
    for k in range(len(scores)):
        mem.pose = (np.array([0.0, 1.3 * k]), 0.0)
        sides.append("left" if mem()[bundle.WAYPOINTS][0, -1, 0] < 0 else "right")
    return sides


def test_a_memory_over_the_path_scores_keeps_a_lasting_preference_through_close_calls():
    scores = [0.9, 0.8, 0.45, 0.55, 0.45, 0.4, 0.3, 0.2, 0.1]  # left, then close calls, then right
    assert _follow(0.0, scores) == ["left", "left", "right", "left", "right", "right", "right", "right", "right"]
    with_memory = _follow(0.7, scores)
    assert with_memory[:6] == ["left"] * 6  # the close calls no longer flip the turn
    assert with_memory[-1] == "right"  # a lasting change of preference still wins


def test_the_mode_memory_drives_a_several_path_policy_and_leaves_a_one_path_policy_be(tiny_run, tmp_path, monkeypatch):
    from export_runs import make_run_dir

    calls, call = [], PathMemory.__call__
    monkeypatch.setattr(PathMemory, "__call__", lambda self, **inputs: calls.append(1) or call(self, **inputs))

    path = tmp_path / "tiny_modes"
    run = make_run_dir(path, d_v=TINY.d_v, d_t=TINY.d_t, waypoint_modes=3)
    cfg = run.config
    run.write_config(dataclasses.replace(cfg, synth=TINY, data=dataclasses.replace(cfg.data, dataset="urbannav_synth")))
    args = ["--episodes", "1", "--split", "seen", "--conditions", "normal", "--no-oracle", "--no-random-instruction",
            "--video", "0"]
    assert main([str(path), *args, "--mode-memory", "0.7", "--out", str(tmp_path / "modes")]) == 0
    assert len((tmp_path / "modes" / "episodes.csv").read_text().splitlines()) == 2 and calls
    calls.clear()
    assert main([str(tiny_run), *args, "--out", str(tmp_path / "plain")]) == 0
    assert main([str(tiny_run), *args, "--mode-memory", "0.7", "--out", str(tmp_path / "memory")]) == 0
    assert ((tmp_path / "plain" / "episodes.csv").read_text()
            == (tmp_path / "memory" / "episodes.csv").read_text()) and not calls


def test_from_relative_inverts_relative_to():
    rng = np.random.default_rng(0)
    pts, origin = rng.normal(size=(3, 5, 2)) * 10, np.array([4.0, -2.0])
    q = world.relative_to(pts, origin, 0.7, 1.35)
    assert np.allclose(world.from_relative(q, origin, 0.7, 1.35), pts)
    # a point one step straight ahead of a camera facing +x (yaw pi/2) lies 1.35 m along +x
    assert np.allclose(world.from_relative(np.array([0.0, 1.0]), origin, np.pi / 2, 1.35), origin + [1.35, 0.0])
