"""Grain training pipeline (determinism, resume, sharding) and the fixed evaluation set."""

import dataclasses

import grain
import numpy as np
import pytest
from random_store import make_random_store

from urbannav_jax.config import SamplerConfig
from urbannav_jax.data.batch import Batch
from urbannav_jax.data.pipeline import (
    GoalSource,
    build_eval_set,
    ensure_eval_set,
    eval_batches,
    eval_set_path,
    example_batch,
    load_eval_set,
    num_eval_batches,
    num_usable_goals,
    save_eval_set,
    split_trajectories,
    train_dataset,
)
from urbannav_jax.data.sampling import build_sample, build_samples, draw_spec, input_noise, specs_of, usable_goals
from urbannav_jax.data.store import StoreError, Target
from urbannav_jax.data.store_writer import StoreWriter

D_V, D_T, FRAMES = 8, 4, 80
CFG = SamplerConfig()


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_random_store(tmp_path_factory.mktemp("pipeline") / "train", n_traj=12, frames=FRAMES,
                             d_v=D_V, d_t=D_T, step=0.1, first_goal=0)


def take(it, n):
    return [next(it) for _ in range(n)]


def assert_batches_equal(a, b):
    for x, y in zip(a, b, strict=True):
        for f in Batch._fields:
            np.testing.assert_array_equal(getattr(x, f), getattr(y, f), err_msg=f)


def test_batch_structure(store):
    (b,) = take(iter(train_dataset(store, CFG, seed=0, batch_size=4)), 1)
    assert isinstance(b, Batch)
    assert b.image is None  # pixels only when asked for
    shapes = {f: (getattr(b, f).shape, getattr(b, f).dtype.name) for f in Batch._fields if f != "image"}
    assert shapes == {"obs": ((4, 8, D_V), "float16"), "future": ((4, 8, D_V), "float16"),
                      "text": ((4, D_T), "float16"), "past": ((4, 8, 2), "float32"),
                      "waypoints": ((4, 8, 2), "float32"), "arrived": ((4,), "float32"),
                      "goal": ((4, 2), "float32"), "step_scale": ((4,), "float32"),
                      "weight": ((4,), "float32"), "index": ((4,), "int64")}
    assert (b.weight == 1).all() and set(b.index) <= set(usable_goals(store, CFG))


def test_same_seed_same_batches_other_seed_differs(store):
    a = take(iter(train_dataset(store, CFG, seed=3, batch_size=4)), 5)
    b = take(iter(train_dataset(store, CFG, seed=3, batch_size=4)), 5)
    c = take(iter(train_dataset(store, CFG, seed=4, batch_size=4)), 5)
    assert_batches_equal(a, b)
    assert not all(np.array_equal(x.index, y.index) for x, y in zip(a, c))


def test_epochs_cover_every_goal_and_redraw(store):
    goals = usable_goals(store, CFG)
    n = len(goals) // 4
    it = iter(train_dataset(store, CFG, seed=0, batch_size=4))
    e1, e2 = take(it, n), take(it, n)
    seen = np.concatenate([b.index for b in e1])
    assert len(np.unique(seen)) == len(seen) and set(seen) <= set(goals)  # a permutation per epoch
    assert not np.array_equal(seen, np.concatenate([b.index for b in e2]))  # a new one the next epoch


class _PerElement(grain.transforms.RandomMap):
    """Each sample's draws in Grain's per-element map: the composition whose stream
    ``TrainBatches`` reproduces."""

    def __init__(self, store):
        self.store = store

    def random_map(self, goal, rng):
        return draw_spec(self.store, int(goal), rng, CFG), input_noise(rng, CFG)


def test_the_stream_is_grains_per_element_composition(store):
    """source -> shuffle(seed) -> repeat -> random_map -> batch, element for element, across an
    epoch's end and for each process's rows."""
    seed, n = 7, len(usable_goals(store, CFG)) // 4 + 3
    sample_seed = int(np.random.SeedSequence([seed, 0]).generate_state(1)[0])
    reference = (grain.MapDataset.source(GoalSource(store, CFG)).shuffle(seed=seed).repeat(None)
                 .random_map(_PerElement(store), seed=sample_seed).batch(4, drop_remainder=True, batch_fn=list))
    ours = take(iter(train_dataset(store, CFG, seed=seed, batch_size=4)), n)
    halves = [take(iter(train_dataset(store, CFG, seed=seed, batch_size=2, process_index=p, process_count=2)), n)
              for p in (0, 1)]
    for k, b in enumerate(ours):
        drawn = reference[k]
        specs = specs_of([spec for spec, _ in drawn])
        fields = build_samples(store, specs, np.stack([noise for _, noise in drawn]), CFG)
        np.testing.assert_array_equal(b.index, specs.goal_index)
        for f, v in fields.items():
            np.testing.assert_array_equal(getattr(b, f), v, err_msg=f)
            np.testing.assert_array_equal(np.concatenate([getattr(h[k], f) for h in halves]), v, err_msg=f)


def test_resume_from_iterator_state(store):
    it = iter(train_dataset(store, CFG, seed=1, batch_size=4))
    take(it, 3)
    state = it.get_state()
    expected = take(it, 4)
    resumed = iter(train_dataset(store, CFG, seed=1, batch_size=4))
    resumed.set_state(state)
    assert_batches_equal(take(resumed, 4), expected)


def test_trajectory_subset_and_process_shards(store):
    train, val = split_trajectories(store, val_fraction=0.25, seed=0)
    it = iter(train_dataset(store, CFG, seed=0, batch_size=4, trajectories=train))
    assert set(np.concatenate([b.index for b in take(it, 10)]).tolist()) <= set(
        usable_goals(store, CFG, train).tolist())
    # batch_size is per process: two processes of 2 rows each see disjoint halves of the goals
    shards = [np.concatenate([b.index for b in take(iter(train_dataset(
        store, CFG, seed=0, batch_size=2, process_index=p, process_count=2)), 6)]) for p in (0, 1)]
    assert len(shards[0]) == 12 and not set(shards[0]) & set(shards[1])


def test_example_batch(store):
    b = example_batch(store, CFG, 5)
    assert b.obs.shape == (5, 8, D_V) and (b.weight == 1).all()
    assert_batches_equal([b], [example_batch(store, CFG, 5)])
    assert num_usable_goals(store, CFG) == len(usable_goals(store, CFG)) > 0


def test_no_usable_goals_is_an_error(store):
    with pytest.raises(ValueError, match="no usable goals"):
        train_dataset(store, dataclasses.replace(CFG, context=80), seed=0, batch_size=4)


def test_split_trajectories(store):
    train, val = split_trajectories(store, val_fraction=0.25, seed=7)
    assert len(train) == 9 and len(val) == 3  # int(12 * 0.75)
    assert sorted(np.r_[train, val].tolist()) == list(range(12))
    again, _ = split_trajectories(store, val_fraction=0.25, seed=7)
    np.testing.assert_array_equal(train, again)
    small, val_small = split_trajectories(store, val_fraction=0.25, seed=7, max_train_trajectories=4)
    np.testing.assert_array_equal(small, train[:4])  # nested prefixes for data scaling
    np.testing.assert_array_equal(val_small, val)


def test_eval_set_round_trip_and_path(store, tmp_path):
    es = build_eval_set(store, CFG, seed=0, samples_per_goal=2)
    assert len(es) == 2 * len(GoalSource(store, CFG))
    path = eval_set_path(tmp_path, CFG, 0, samples_per_goal=2)
    assert path.name.startswith("eval_set-seed0-") and path.suffix == ".npz"
    assert eval_set_path(tmp_path, dataclasses.replace(CFG, search_upper=50), 0, samples_per_goal=2) != path
    assert eval_set_path(tmp_path, CFG, 1, samples_per_goal=2) != path
    assert eval_set_path(tmp_path, CFG, 0) != path
    save_eval_set(path, es)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left
    back = load_eval_set(path)
    for a, b in zip(es.specs, back.specs):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(es.noise_seed, back.noise_seed)
    assert (back.seed, back.key, back.fingerprint) == (es.seed, es.key, es.fingerprint)
    path.write_bytes(b"garbage")
    with pytest.raises(StoreError, match="not a readable evaluation set"):
        load_eval_set(path)


def test_ensure_eval_set_builds_once(store, tmp_path):
    a = ensure_eval_set(store, tmp_path, CFG, seed=2)
    (path,) = tmp_path.iterdir()
    mtime = path.stat().st_mtime_ns
    b = ensure_eval_set(store, tmp_path, CFG, seed=2)
    assert path.stat().st_mtime_ns == mtime
    np.testing.assert_array_equal(a.specs.start, b.specs.start)


def test_eval_batches_fixed_shape_padded_and_deterministic(store):
    es = build_eval_set(store, CFG, seed=0)
    n, bs = len(es), 16
    assert n % bs, "the fixture must leave a ragged last batch"
    first = list(eval_batches(store, es, CFG, bs))
    assert len(first) == num_eval_batches(es, bs) == -(-n // bs)
    assert all(b.obs.shape == (bs, 8, D_V) for b in first)
    last = first[-1]
    real = n - bs * (len(first) - 1)
    np.testing.assert_array_equal(last.weight, np.r_[np.ones(real), np.zeros(bs - real)])
    np.testing.assert_array_equal(last.index, np.r_[np.arange(n - real, n), -np.ones(bs - real)])
    assert np.isfinite(last.waypoints).all() and (last.step_scale > 0).all()
    np.testing.assert_array_equal(np.concatenate([b.index for b in first])[:n], np.arange(n))
    assert_batches_equal(first, list(eval_batches(store, es, CFG, bs)))
    # the noise is the stored per-sample noise; without it past is the clean normalised track
    quiet = next(eval_batches(store, es, dataclasses.replace(CFG, eval_input_noise=False), bs))
    clean = build_sample(store, es.specs[0], None, CFG)
    np.testing.assert_array_equal(quiet.past[0], clean["past"])
    assert not np.array_equal(first[0].past[0], clean["past"])
    np.testing.assert_array_equal(quiet.waypoints, first[0].waypoints)


def test_eval_batches_split_over_processes(store):
    es = build_eval_set(store, CFG, seed=0)
    parts = [list(eval_batches(store, es, CFG, 8, process_index=p, process_count=2)) for p in (0, 1)]
    assert len(parts[0]) == len(parts[1]) == num_eval_batches(es, 8, process_count=2) == -(-len(es) // 16)
    assert all(b.obs.shape[0] == 8 for p in parts for b in p)
    idx = np.concatenate([b.index for p in parts for b in p])
    assert sorted(idx[idx >= 0].tolist()) == list(range(len(es)))


def test_eval_set_from_another_store_is_rejected(store, tmp_path):
    es = build_eval_set(store, CFG, seed=0)
    with StoreWriter(tmp_path / "other", d_v=D_V, d_t=D_T) as w:
        w.add_trajectory("x", np.tile([0, 0, 0, 0, 0, 0, 1.0], (400, 1)), np.zeros((80, D_V)),
                         [Target(40, "y", 1.0, (0, 0, 1, 1))])
        other = w.finish(text_features=np.zeros((1, D_T)))
    with pytest.raises(StoreError, match="drawn from a different store"):
        eval_batches(other, es, CFG, 4)  # checked when called, not at the first batch


# ----------------------------------------------------------------------------- pixels and workers


class TaggedFrames:
    """A frame source whose pixels name their frame: channel 0 trajectory, 1 frame, 2 = 7."""

    frame_size = 4

    def __call__(self, traj_index, frame_index):
        img = np.full((4, 4, 3), 7, np.uint8)
        img[..., 0], img[..., 1] = traj_index, frame_index
        return img


def assert_current_frames(store, batch):
    """Every row's image is the frame of its obs[-1] (features are random: equal rows, same frame)."""
    assert batch.image.shape == (batch.size, 4, 4, 3) and batch.image.dtype == np.uint8
    for row in range(batch.size):
        traj, frame = int(batch.image[row, 0, 0, 0]), int(batch.image[row, 0, 0, 1])
        np.testing.assert_array_equal(store.frame_features(traj, [frame])[0], batch.obs[row, -1])


def test_train_batches_carry_the_current_frame(store):
    it = iter(train_dataset(store, CFG, seed=0, batch_size=4, with_image=True, frames=TaggedFrames()))
    for b in take(it, 3):
        assert_current_frames(store, b)
        np.testing.assert_array_equal(b.image[:, 0, 0, 0], store.goal_traj[b.index])
    plain = take(iter(train_dataset(store, CFG, seed=0, batch_size=4)), 3)
    tagged = take(iter(train_dataset(store, CFG, seed=0, batch_size=4, with_image=True, frames=TaggedFrames())), 3)
    assert_batches_equal(plain, [b._replace(image=None) for b in tagged])  # pixels change nothing else
    ex = example_batch(store, CFG, 3, with_image=True, frames=TaggedFrames())
    assert_current_frames(store, ex)


def test_eval_batches_carry_the_current_frame(store):
    es = build_eval_set(store, CFG, seed=0)
    batches = list(eval_batches(store, es, CFG, 16, with_image=True, frames=TaggedFrames()))
    for b in batches:
        assert_current_frames(store, b)
    real = np.concatenate([b.image[b.weight > 0, 0, 0, 1] for b in batches])
    np.testing.assert_array_equal(real, es.specs.start + CFG.context - 1)
    assert next(eval_batches(store, es, CFG, 16)).image is None


def test_workers_give_the_same_batches_and_resume(store):
    """Two Grain workers yield the serial batches, and iterator states move freely between
    runs with and without workers (one worker pool: each costs seconds to start)."""
    kw = dict(seed=5, batch_size=4, with_image=True, frames=TaggedFrames())
    serial = take(iter(train_dataset(store, CFG, **kw)), 10)
    plain = iter(train_dataset(store, CFG, **kw))
    take(plain, 2)
    it = iter(train_dataset(store, CFG, num_workers=2, **kw))
    it.set_state(plain.get_state())  # saved without workers, resumed with them
    assert_batches_equal(take(it, 5), serial[2:7])
    state = it.get_state()
    assert state == {"next_index": 7}  # the same state as without workers
    it.close()
    back = iter(train_dataset(store, CFG, **kw))  # saved with workers, resumed without
    back.set_state(state)
    assert_batches_equal(take(back, 3), serial[7:10])
