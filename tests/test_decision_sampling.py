"""train.decision_share: the decision windows it draws from, and the default stream it leaves alone."""

import numpy as np
import pytest
from random_store import make_random_store

from urbannav_jax.config import SamplerConfig
from urbannav_jax.data import pipeline
from urbannav_jax.data.sampling import usable_goals
from urbannav_jax.data.store import FeatureStore, Target
from urbannav_jax.data.store_writer import StoreWriter
from urbannav_jax.projects.grounding.decisions import DecisionWindows, decision_starts, headings

CFG = SamplerConfig()


def _poses(yaw: np.ndarray, step: float = 0.26) -> np.ndarray:
    """5 Hz pose rows of a walk with these headings (yaw about the camera's y axis)."""
    poses = np.zeros((len(yaw), 7))
    poses[:, 0], poses[:, 2] = np.cumsum(step * np.sin(yaw)), np.cumsum(step * np.cos(yaw))
    poses[:, 4], poses[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
    return poses


def _write(path, yaw: np.ndarray, goal_t: int, copies: int = 8) -> FeatureStore:
    with StoreWriter(path, d_v=4, d_t=4, encoders={"visual": "random", "text": "random"}) as w:
        for i in range(copies):  # one global batch of usable goals
            w.add_trajectory(f"walk_{i}", _poses(yaw), np.zeros((len(yaw) // 5, 4)),
                             [Target(goal_t, "the cafe", 10.0, (0, 0, 1, 1))])
        w.finish(text_features=lambda s: np.ones((len(s), 4)))
    return FeatureStore.open(path)


def _turn_store(path, turn: float = np.pi / 2, goal_t: int = 52) -> FeatureStore:
    """80 s walks straight on, a right turn of ``turn`` over seconds 40-45, straight on again; the
    goal ``goal_t`` seconds in: 52 s puts it round the corner, inside the view before the turn."""
    t = np.arange(80 * 5) / 5.0
    return _write(path, np.clip((t - 40.0) / 5.0, 0.0, 1.0) * turn, goal_t)


def test_headings_follow_yaw_quaternions():
    yaw = np.linspace(-3.0, 6.0, 50)  # past +-pi: unwrapped
    np.testing.assert_allclose(headings(_poses(yaw)), yaw, atol=1e-9)


def test_decision_starts_are_the_straight_windows_before_the_turn(tmp_path):
    store = _turn_store(tmp_path / "s")
    goals = usable_goals(store, CFG)
    starts = decision_starts(store, goals, CFG)[int(goals[0])]
    cur = starts + CFG.context - 1  # the current frame of each window
    # current frame at or before the turn's start (straight context), the turn inside the horizon
    assert cur.max() <= 40 and cur.min() >= 40 + 3 - CFG.pred  # >= 45 deg of the 90 by the horizon's end
    assert (starts >= 0).all() and (cur - CFG.context + 1 == starts).all()
    # with the goal well to the right but inside 60 degrees of the view from those frames
    assert len(starts) >= 3


def test_no_decision_when_the_goal_is_out_of_view(tmp_path):
    # 30 s after the corner the goal is 40 m to the right of the walker's view before it: out of view
    store = _turn_store(tmp_path / "s", goal_t=70)
    assert decision_starts(store, usable_goals(store, CFG), CFG) == {}


def test_no_decision_without_a_turn(tmp_path):
    store = _turn_store(tmp_path / "s", turn=np.deg2rad(30))
    assert decision_starts(store, usable_goals(store, CFG), CFG) == {}


def _batches(store, share: float, n: int = 3):
    rule = DecisionWindows(decision_starts(store, usable_goals(store, CFG), CFG), share)
    it = iter(pipeline.train_dataset(store, CFG, seed=3, batch_size=8, extensions=[rule]))
    return [next(it) for _ in range(n)]


def test_share_zero_is_the_default_stream(tmp_path):
    store = make_random_store(tmp_path / "r", n_traj=6)
    default = iter(pipeline.train_dataset(store, CFG, seed=3, batch_size=8))
    for a, b in zip(_batches(store, 0.0), [next(default) for _ in range(3)]):
        np.testing.assert_array_equal(a.past, b.past)
        np.testing.assert_array_equal(a.waypoints, b.waypoints)


@pytest.mark.parametrize("share, expect_turning", [(0.0, False), (1.0, True)])
def test_share_one_draws_every_non_arrival_sample_from_the_decisions(tmp_path, share, expect_turning):
    store = _turn_store(tmp_path / "s")
    batches = _batches(store, share, n=4)
    wp = np.concatenate([b.waypoints for b in batches])
    arrived = np.concatenate([b.arrived for b in batches]) > 0.5
    lateral = wp[~arrived, -1, 0]  # x of the last waypoint: right of the current view when turning right
    turning = (lateral > 1.0).mean()
    if expect_turning:
        assert turning == 1.0
    else:  # uniform starts over the 50 s before the goal: most windows are straight or already turned
        assert turning < 0.5


def test_a_goal_seen_only_by_an_earlier_context_frame_still_makes_a_decision(tmp_path):
    # 60 s in, the goal is far enough round the corner that the frames nearest the turn no longer
    # see it, while the ones a few seconds earlier do
    store = _turn_store(tmp_path / "s", goal_t=60)
    goals = usable_goals(store, CFG)
    starts = decision_starts(store, goals, CFG)[int(goals[0])]
    poses = store.poses_1hz(0)
    cur = starts + CFG.context - 1
    rel = poses[60, [0, 2]] - poses[cur][:, [0, 2]]
    yaw = headings(poses)[cur]
    forward = rel[:, 0] * np.sin(yaw) + rel[:, 1] * np.cos(yaw)
    right = rel[:, 0] * np.cos(yaw) - rel[:, 1] * np.sin(yaw)
    bearing = np.rad2deg(np.arctan2(right, forward))
    assert (bearing > 60.0).any()  # outside the current view: kept for the earlier frames' sake
    first = starts.min()  # ... and the first frame of the earliest window does see it
    rel0 = poses[60, [0, 2]] - poses[first, [0, 2]]
    y0 = headings(poses)[first]
    assert np.rad2deg(np.arctan2(rel0[0] * np.cos(y0) - rel0[1] * np.sin(y0),
                                 rel0[0] * np.sin(y0) + rel0[1] * np.cos(y0))) <= 60.0
