"""The training stream's extension points: projects found through their entry points, their
factories asked under a config, and a project-owned key refused when its project is missing."""

import numpy as np
import pytest
from random_store import make_random_store

from urbannav_jax import config as config_lib
from urbannav_jax.data import extensions, pipeline
from urbannav_jax.data.store import StoreError
from urbannav_jax.projects.grounding.decisions import DecisionWindows
from urbannav_jax.projects.grounding.recorded import RecordedSamples


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return make_random_store(tmp_path_factory.mktemp("ext") / "train", n_traj=6, frames=80, d_v=8, d_t=4)


def test_the_grounding_project_is_installed_and_owns_its_keys():
    assert "grounding" in extensions.load_projects()
    owned = {key: owner for key, _, _, owner in config_lib.owned_keys(config_lib.Config())}
    assert owned == {"train.decision_share": "grounding", "train.dagger_samples": "grounding",
                     "train.dagger_share": "grounding"}


def test_factories_answer_only_when_their_config_asks(store, tmp_path):
    assert extensions.stream_extensions(config_lib.Config(), store) == []
    cfg = config_lib.load_config(None, ["train.decision_share=0.5"])
    (rule,) = extensions.stream_extensions(cfg, store)
    assert isinstance(rule, DecisionWindows) and rule.share == 0.5
    missing = config_lib.load_config(None, [f"train.dagger_samples={tmp_path / 'none.npz'}", "train.dagger_share=0.2"])
    with pytest.raises(StoreError, match="train.dagger_samples=.*none.npz: no such file"):
        extensions.stream_extensions(missing, store)


def test_a_project_key_without_its_project_is_refused(monkeypatch, store):
    monkeypatch.setattr(extensions, "load_projects", lambda: ())
    extensions.check_owners(config_lib.Config())  # defaults need no project
    cfg = config_lib.load_config(None, ["train.decision_share=0.5"])
    with pytest.raises(ValueError, match=r"train.decision_share=0.5: this key belongs to the 'grounding' project, "
                                         r"which is not installed"):
        extensions.stream_extensions(cfg, store)


def test_a_mixed_source_takes_its_share_of_the_rows_in_its_own_order(store):
    """One mixed-in row every 1 / share elements (the drawn rows keep their own stream), each
    recorded sample once per pass, with the input noise on its past only."""
    n, t, h = 10, 8, 8
    arrays = {"obs": np.zeros((n, t, 8), np.float16), "future": np.zeros((n, h, 8), np.float16),
              "text": np.zeros((n, 4), np.float16), "past": np.zeros((n, t, 2), np.float32),
              "waypoints": np.broadcast_to(np.arange(n, dtype=np.float32)[:, None, None], (n, h, 2)).copy(),
              "arrived": np.zeros(n, np.float32), "goal": np.zeros((n, 2), np.float32),
              "step_scale": np.ones(n, np.float32)}
    rec = RecordedSamples(store.path / "rec.npz", arrays, share=0.25)
    cfg = config_lib.SamplerConfig()
    batches = [b for b, _ in zip(pipeline.train_dataset(store, cfg, seed=2, batch_size=8, extensions=[rec]),
                                 range(5), strict=False)]
    index = np.concatenate([b.index for b in batches])
    assert np.flatnonzero(index == extensions.MIXED_INDEX).tolist() == list(range(3, 40, 4))
    mixed = np.concatenate([b.waypoints[b.index == extensions.MIXED_INDEX, 0, 0] for b in batches])
    assert sorted(mixed.tolist()) == list(range(n))  # the first pass over the 10 samples
    plain = [b for b, _ in zip(pipeline.train_dataset(store, cfg, seed=2, batch_size=8), range(4), strict=False)]
    drawn = np.concatenate([b.index for b in batches])[index != extensions.MIXED_INDEX]
    np.testing.assert_array_equal(drawn, np.concatenate([b.index for b in plain])[:len(drawn)])
    past = np.concatenate([b.past[b.index == extensions.MIXED_INDEX] for b in batches])
    assert past.std() > 0 and np.abs(past).max() < 1.0
