"""The evaluation layer: what a predictor sends to the device, scoring, metric modes in tables."""

import jax
import numpy as np
import pytest
from random_store import make_dataset

from urbannav_jax import config as config_lib
from urbannav_jax import distributed
from urbannav_jax.data import pipeline
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.evaluation import baselines, predictions, rescore, scoring
from urbannav_jax.models import policy
from urbannav_jax.training import loop

TINY = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "eval.batch_size=32", "eval.official_batch_size=16"]


@pytest.fixture(scope="module")
def store_and_cfg(tmp_path_factory):
    root = make_dataset(tmp_path_factory.mktemp("data") / "rand", splits=("test_unseen",))
    cfg = config_lib.load_config(None, TINY + [f"data.root={root.parent}", f"data.dataset={root.name}",
                                               "data.eval_splits=[test_unseen]"])
    return FeatureStore.open(root / "test_unseen"), root / "test_unseen", cfg


def test_the_policy_predictor_sends_only_model_inputs(store_and_cfg):
    store, _, cfg = store_and_cfg
    batch = pipeline.example_batch(store, cfg.sampler, 8)
    with loop.one_off_setup():
        variables = policy.init(jax.random.key(0), batch, cfg.model)
    predictor = predictions.policy_predictor(variables, cfg, distributed.make_mesh())
    want = jax.device_get(predictor(batch).waypoints)
    # targets that cannot be transferred at all: the predictor must not touch them
    no_targets = batch._replace(future=object(), waypoints=object(), goal=object(), arrived=object())
    np.testing.assert_array_equal(jax.device_get(predictor(no_targets).waypoints), want)
    assert want.shape == (8, cfg.sampler.pred, 2)


def test_constant_velocity_scores_and_modes(store_and_cfg):
    store, store_dir, cfg = store_and_cfg
    res = baselines.baseline_results(cfg, "constant_velocity", {"test_unseen": (store, store_dir)})["test_unseen"]
    assert res["num_samples"] > 16 and {"exact", "exact_metres", "official"} <= set(res)
    exact = rescore.table_rows({"cv": {"test_unseen": res}}, "exact")["cv"]["test_unseen"]
    official = rescore.table_rows({"cv": {"test_unseen": res}}, "official")["cv"]["test_unseen"]
    assert exact == res["exact"] and official == res["official"] and exact["ADE"] != official["ADE"]
    with pytest.raises(scoring.MissingScoreError, match="cv, test_unseen: no 'official' scores"):
        rescore.table_rows({"cv": {"test_unseen": {"exact": res["exact"], "num_samples": 3}}}, "official")
    with pytest.raises(baselines.UnknownBaselineError, match="unknown baseline 'nope'"):
        baselines.baseline_predictor("nope", 8)


def test_published_caption_names_the_official_mode():
    text = rescore.caption("official", 16, published=True)
    assert "official" in text and "batch 16" in text and "(published)" in text
    assert "per-sample" in rescore.caption("exact", 16, published=False)


def _store_with_frames(path, seed, size=16, n_traj=6, frames=60):
    from urbannav_jax.data.store import Target
    from urbannav_jax.data.store_writer import StoreWriter

    rng = np.random.default_rng(seed)
    with StoreWriter(path, d_v=16, d_t=8, encoders={"visual": "random", "text": "random"}) as w:
        for t in range(n_traj):
            yaw = np.cumsum(rng.normal(0, 0.03, 5 * frames))
            poses = np.zeros((5 * frames, 7))
            poses[:, 0], poses[:, 2] = np.cumsum(0.2 * np.sin(yaw)), np.cumsum(0.2 * np.cos(yaw))
            poses[:, 4], poses[:, 6] = np.sin(yaw / 2), np.cos(yaw / 2)
            targets = [Target(int(g), f"landmark {rng.integers(30)}", 3.0, (0, 0, 1, 1))
                       for g in rng.integers(20, frames, 10)]
            w.add_trajectory(f"traj_{t}", poses, rng.normal(size=(frames, 16)), targets,
                             frames=rng.integers(0, 255, (frames, size, size, 3), dtype=np.uint8))
        w.finish(text_features=lambda s: rng.normal(size=(len(s), 8)))


@pytest.mark.slow
def test_the_pixel_policy_trains_and_scores_through_the_training_program(tmp_path):
    root = tmp_path / "pix"
    for i, split in enumerate(("train", "test_unseen")):
        _store_with_frames(root / split, seed=i)
    cfg = config_lib.load_config(None, TINY + [
        "model.fusion=film_image", "model.image_size=16", "model.image_channels=16", "model.image_blocks=1",
        "model.image_widths=16,16", "data.frame_size=16", "data.frames=store", f"data.root={tmp_path}",
        "data.dataset=pix", "data.eval_splits=[test_unseen]", "train.batch_size=8", "train.steps=3",
        "train.log_every=1", "train.progress=false", f"train.run_dir={tmp_path / 'runs'}"])
    res = loop.train_and_evaluate(cfg)
    assert res["steps"] == 3 and np.isfinite(res["splits"]["test_unseen"]["exact"]["ADE"])
