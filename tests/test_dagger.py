"""Training on a policy's own closed-loop states: the walkers' way from a pose (the label), the
recorded file's checks, and how its samples join the training stream."""

import dataclasses
import json

import numpy as np
import pytest
from random_store import make_random_store

from urbannav_jax.config import ConfigError, SamplerConfig, load_config
from urbannav_jax.data.pipeline import train_dataset
from urbannav_jax.data.store import StoreError
from urbannav_jax.projects.grounding.dagger import RETURN_M, WalkerWay, label
from urbannav_jax.projects.grounding.recorded import RECORDED_INDEX, RecordedSamples

D_V, D_T = 8, 4
CFG = SamplerConfig()
STEP_M = 1.3


def test_the_label_walks_the_line_at_one_step_a_second_and_returns_to_it():
    way = WalkerWay.of(np.array([[0.0, 0.0], [0.0, 80.0]]))  # straight north (+z)
    wp, xz_k, psi_k, off = label(way, np.array([0.5, 10.0]), 0.0, 10.0, 8, STEP_M)
    s_k = STEP_M * np.arange(1, 9)
    np.testing.assert_allclose(wp[:, 1], s_k, atol=1e-6)  # forward: one step a second on a straight
    np.testing.assert_allclose(wp[:, 0], 0.5 * (np.exp(-s_k / RETURN_M) - 1.0), atol=1e-6)  # back to the line
    assert off == pytest.approx(0.5) and np.allclose(psi_k, 0.0)
    *_, behind = label(way, np.array([0.0, -2.0]), 0.0, 0.0, 8, STEP_M)
    assert behind == pytest.approx(2.0)  # behind the start: the distance to its first point


def test_the_label_turns_with_the_route_slower_in_the_turn():
    way = WalkerWay.of(np.array([[0.0, 0.0], [0.0, 30.0], [30.0, 30.0]]))  # north, then right (east)
    before = 24.0
    wp, xz_k, psi_k, _ = label(way, np.array([0.0, before]), 0.0, before, 8, STEP_M)
    assert wp[-1, 0] > 3.0 and wp[-1, 1] < 8.0  # bends right, towards +x
    assert psi_k[-1] > np.deg2rad(60)
    steps = np.linalg.norm(np.diff(np.r_[[[0.0, before]], xz_k], axis=0), axis=1)
    assert steps.min() < 0.95 * STEP_M and steps.max() <= STEP_M + 1e-6  # the walkers slow in turns


def _samples(n: int, t: int = 8, h: int = 8, d_v: int = D_V) -> dict:
    rng = np.random.default_rng(0)
    return {"obs": rng.normal(size=(n, t, d_v)).astype(np.float16), "future": np.zeros((n, h, d_v), np.float16),
            "text": np.ones((n, D_T), np.float16), "past": np.zeros((n, t, 2), np.float32),
            "waypoints": np.ones((n, h, 2), np.float32), "arrived": np.zeros(n, np.float32),
            "goal": np.ones((n, 2), np.float32), "step_scale": np.full(n, STEP_M, np.float32)}


def _write(path, arrays: dict, synth: dict | None = None):
    meta = {"format": "urbannav-dagger/1", "synth": synth or {}}
    np.savez(path, meta=np.array(json.dumps(meta)), **arrays)
    return path


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_random_store(tmp_path_factory.mktemp("dagger") / "train", n_traj=12, frames=80,
                             d_v=D_V, d_t=D_T, step=0.1, first_goal=0)


def test_recorded_samples_join_the_stream_at_their_share_deterministically(store, tmp_path):
    arrays = _samples(20)
    rec = RecordedSamples.open(_write(tmp_path / "s.npz", arrays), store, CFG, None)

    def stream():
        return iter(train_dataset(store, CFG, seed=0, batch_size=16, extensions=[rec.with_share(0.25)]))

    it = stream()
    batches = [next(it) for _ in range(25)]
    index = np.concatenate([b.index for b in batches])
    assert 0.2 <= np.mean(index == RECORDED_INDEX) <= 0.3
    b = next(b for b in batches if (b.index == RECORDED_INDEX).any())
    row = int(np.flatnonzero(b.index == RECORDED_INDEX)[0])
    match = [i for i in range(20) if np.array_equal(arrays["obs"][i], b.obs[row])]
    assert len(match) == 1 and b.obs.dtype == np.float16 and b.weight[row] == 1
    assert np.allclose(b.past[row], 0.0, atol=0.6) and b.past[row].std() > 0  # the sampler's input noise
    for r in np.flatnonzero(b.index != RECORDED_INDEX):  # drawn rows stay beside their own goal's index
        g = int(b.index[r])
        first, count = int(store.goal_target_offset[g]), int(store.goal_target_count[g])
        texts = store.text_features(store.target_instr[first: first + count])
        assert any(np.array_equal(t, b.text[r]) for t in texts), (r, g)
    # the same stream again, and resumed from a saved state
    again = stream()
    for x in batches[:3]:
        np.testing.assert_array_equal(next(again).obs, x.obs)
    it2 = stream()
    for _ in range(10):
        next(it2)
    state = it2.get_state()
    resumed = stream()
    resumed.set_state(state)
    np.testing.assert_array_equal(next(resumed).index, batches[10].index)
    # without a share the stream is the store's alone
    plain = next(iter(train_dataset(store, CFG, seed=0, batch_size=16)))
    assert (plain.index >= 0).all()


@pytest.mark.parametrize("change, field", [
    (lambda a: {**a, "obs": a["obs"][:, :, :5]}, "'obs'"),
    (lambda a: {k: v for k, v in a.items() if k != "goal"}, "'goal'"),
    (lambda a: {**a, "waypoints": np.full_like(a["waypoints"], np.nan)}, "'waypoints'"),
    (lambda a: {**a, "past": a["past"][:, :4]}, "'past'"),
])
def test_a_bad_recorded_file_names_the_field(store, tmp_path, change, field):
    path = _write(tmp_path / "bad.npz", change(_samples(4)))
    with pytest.raises(StoreError, match=field):
        RecordedSamples.open(path, store, CFG, None)


def test_samples_from_other_cities_or_a_missing_file_are_refused(store, tmp_path):
    synth = dataclasses.asdict(load_config(None).synth)
    path = _write(tmp_path / "s.npz", _samples(4), synth={**synth, "seed": 5})
    with pytest.raises(StoreError, match="synth.seed=0"):
        RecordedSamples.open(path, store, CFG, synth)
    with pytest.raises(StoreError, match="no such file"):
        RecordedSamples.open(tmp_path / "none.npz", store, CFG, synth)


@pytest.mark.parametrize("overrides", [["train.dagger_share=0.25"], ["train.dagger_samples=s.npz"],
                                       ["train.dagger_samples=s.npz", "train.dagger_share=1.0"],
                                       ["train.dagger_samples=s.npz", "train.dagger_share=0.2",
                                        "model.fusion=film_image"]])
def test_the_share_and_the_file_come_together(overrides):
    with pytest.raises(ConfigError, match="train.dagger_s"):
        load_config(None, overrides)
