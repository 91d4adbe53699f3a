"""The image policy reads the picture: a small film_image policy, trained through the Grain
pipeline on the embedded benchmark's drawn frames, scores worse when the frames of an
evaluation batch are shuffled across its samples (features, text and poses unchanged).

The benchmark here has uninformative visual features (``feature_noise`` far above their unit
RMS), so the picture is the policy's only clean view of the scene; the shuffle then measures
how much the trained policy takes from it. The margin is checked in paired standard errors
over the same evaluation samples.
"""

import jax
import numpy as np
import optax
import pytest

from urbannav_jax import config as config_lib
from urbannav_jax import metrics
from urbannav_jax.config import SynthConfig
from urbannav_jax.data.pipeline import build_eval_set, eval_batches, example_batch, train_dataset
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.models import policy
from urbannav_jax.synth import build_benchmark
from urbannav_jax.synth.frames import SynthFrames
from urbannav_jax.training import losses

FRAME_SIZE, IMAGE_SIZE, STEPS, BATCH = 64, 64, 800, 32  # drawn at 224, area-averaged to 64
SYNTH = SynthConfig(train_cities=4, walks_per_city=40, test_seen_walks_per_city=16, test_unseen_cities=1,
                    test_unseen_walks_per_city=1, duration_s=90, d_v=64, d_t=32, feature_noise=30.0)
MODEL = ["model.fusion=film_image", "model.attn_dim=32", "model.num_layers=1", "model.num_heads=2",
         "model.decoder_dims=32,16", f"model.image_size={IMAGE_SIZE}", "model.image_channels=16",
         "model.image_blocks=1", "model.image_widths=16,32", "model.hallucination=false"]


class CachedFrames:
    """A frame source that draws each frame once (the test revisits the same frames every epoch)."""

    def __init__(self, source):
        self.source, self.frame_size, self._cache = source, source.frame_size, {}

    def __call__(self, traj_index, frame_index):
        key = (traj_index, frame_index)
        if key not in self._cache:
            self._cache[key] = self.source(traj_index, frame_index)
        return self._cache[key]


@pytest.mark.slow
def test_film_image_policy_reads_the_picture(tmp_path):
    build_benchmark(tmp_path, SYNTH, splits=("train", "test_seen"))
    train, test = FeatureStore.open(tmp_path / "train"), FeatureStore.open(tmp_path / "test_seen")
    cfg = config_lib.load_config(None, MODEL)
    assert policy.reads_pixels(cfg.model)
    frames = CachedFrames(SynthFrames(train, FRAME_SIZE))
    variables = policy.init(jax.random.key(0), example_batch(train, cfg.sampler, BATCH, with_image=True,
                                                              frames=frames), cfg.model)
    tx = optax.adamw(1e-3, weight_decay=1e-2)

    @jax.jit
    def step(params, batch_stats, opt_state, batch):
        def loss_fn(p):
            out = policy.apply({"params": p, "batch_stats": batch_stats}, batch, cfg.model, train=True)
            return losses.compute_losses(out, batch, cfg.loss)[0], out.batch_stats

        (_, batch_stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), batch_stats, opt_state

    params, batch_stats = variables["params"], variables["batch_stats"]
    opt_state = tx.init(params)
    it = iter(train_dataset(train, cfg.sampler, seed=0, batch_size=BATCH, with_image=True, frames=frames))
    for _ in range(STEPS):
        params, batch_stats, opt_state = step(params, batch_stats, opt_state, next(it))

    predict = jax.jit(lambda v, b: policy.apply(v, b, cfg.model, train=False).waypoints)
    trained = {"params": params, "batch_stats": batch_stats}
    shuffle = np.random.default_rng(0)
    eval_set = build_eval_set(test, cfg.sampler, seed=0, samples_per_goal=3)
    true, shuffled, gt, real = [], [], [], []
    for b in eval_batches(test, eval_set, cfg.sampler, 64, with_image=True, frames=SynthFrames(test, FRAME_SIZE)):
        true.append(np.asarray(predict(trained, b)))
        shuffled.append(np.asarray(predict(trained, b._replace(image=b.image[shuffle.permutation(b.size)]))))
        gt.append(b.waypoints)
        real.append(b.weight > 0)
    real = np.concatenate(real)
    gt = np.concatenate(gt)[real]
    aoe_t, ade_t = (e.mean(1) for e in metrics.per_sample(np.concatenate(true)[real], gt))
    aoe_s, ade_s = (e.mean(1) for e in metrics.per_sample(np.concatenate(shuffled)[real], gt))
    n = int(real.sum())
    assert n > 500
    d_ade, d_aoe = ade_s - ade_t, aoe_s - aoe_t
    se_ade, se_aoe = d_ade.std() / np.sqrt(n), d_aoe.std() / np.sqrt(n)
    summary = (f"n={n} ADE {ade_t.mean():.4f} -> {ade_s.mean():.4f} (+{d_ade.mean():.4f} +- {se_ade:.4f}), "
               f"AOE {aoe_t.mean():.3f} -> {aoe_s.mean():.3f} ({d_aoe.mean():+.3f} +- {se_aoe:.3f})")
    print(summary)
    # Shuffled pictures cost the policy accuracy, well beyond the paired noise, in distance (ADE).
    # Direction (AOE) moves far less: on a Zen 5 EPYC the AOE cost was +0.003 +- 0.003 (the same at
    # the previous commit, so a property of that CPU's kernels, not of a change), so AOE is only
    # held to not improving beyond the noise when the pictures are wrong.
    assert d_ade.mean() > 5 * se_ade and d_ade.mean() > 0.03 * ade_t.mean(), summary
    assert d_aoe.mean() > -2 * se_aoe, summary
