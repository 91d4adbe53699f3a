"""The paper's adapted baselines (model.policy=vint_clip | nomad_clip | lelan) at tiny dims:
shapes, one real train step each, the DDPM schedule and sampler, ViNT's cumulative waypoints,
and the diffusion U-Net against a PyTorch re-creation."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from test_train_golden import golden_batch

from urbannav_jax import config as config_lib
from urbannav_jax import distributed
from urbannav_jax.models import baselines, diffusion, nomad, policy, vint
from urbannav_jax.training import loop, optim

TINY = ["model.baseline.dim=16", "model.baseline.layers=1", "model.baseline.heads=2", "model.baseline.unet_dims=8,8",
        "model.baseline.unet_step_embed=8", "model.baseline.lelan_channels=16", "model.baseline.lelan_blocks=2",
        "optim.lr=1e-3", "optim.warmup_steps=0"]
POLICIES = baselines.BASELINES


def tiny_cfg(policy_name, *extra):
    return config_lib.load_config(None, TINY + [f"model.policy={policy_name}", *extra])


@functools.cache
def _init(policy_name):
    cfg = tiny_cfg(policy_name)
    return cfg, policy.init(jax.random.key(0), golden_batch(), cfg.model)


@functools.cache
def _predict(cfg_model):
    return jax.jit(lambda v, obs, text, past: policy.forward(v, obs, text, past, cfg_model, train=False))


def predict(cfg, variables, batch):
    return _predict(cfg.model)(variables, batch.obs, batch.text, batch.past)


@pytest.mark.parametrize("name", POLICIES)
def test_forward_shapes(name):
    cfg, variables = _init(name)
    batch = golden_batch()
    out = predict(cfg, variables, batch)
    assert out.waypoints.shape == (8, 8, 2) and out.arrival_logit.shape == (8,)
    assert out.features is None and out.noise_pred is None  # no hallucination head; no noise in eval
    assert np.isfinite(np.asarray(out.waypoints)).all() and np.isfinite(np.asarray(out.arrival_logit)).all()
    if name == "vint_clip":  # learn_angle: unit (cos, sin) per step
        np.testing.assert_allclose(np.linalg.norm(np.asarray(out.orientation), axis=-1), 1.0, rtol=1e-5)
    else:
        assert out.orientation is None
    assert policy.count_params(variables["params"]) > 0


# NoMaD's diffusion head makes its step the heaviest of the suite: end to end with the slow tests.
@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n == "nomad_clip" else n
                                  for n in POLICIES])
def test_one_train_step(name):
    cfg = tiny_cfg(name)
    tx = optim.make_optimizer(cfg.optim, 10)
    mesh = distributed.make_mesh(1)
    batch = golden_batch()
    with loop.one_off_setup():
        state = loop.init_train_state(jax.random.key(0), batch, cfg.model, tx, mesh)
        before = jax.tree.map(np.array, state.params)
        step = loop.compile_train_step(cfg, tx, mesh, state, batch, jax.random.key(1))
        new_state, metrics = step(state, distributed.to_global(batch, distributed.batch_sharded(mesh)),
                                  jax.random.key(1))
        metrics = jax.device_get(metrics)
        after = jax.tree.map(np.array, new_state.params)
    assert math.isfinite(float(metrics["loss"])) and float(metrics["grad_norm"]) > 0
    assert "hall" not in metrics  # no hallucination head
    assert ("diffusion" in metrics) == (name == "nomad_clip")
    assert ("heading" in metrics) == (name == "vint_clip")
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after))]
    assert sum(changed) >= 0.9 * len(changed)  # (NoMaD's masked goal paths may leave a few leaves at 0 grad)


def test_squaredcos_schedule_matches_formula():
    steps = 10
    abar = lambda t: np.cos((t + 0.008) / 1.008 * np.pi / 2) ** 2  # noqa: E731
    betas = np.array([min(1 - abar((i + 1) / steps) / abar(i / steps), 0.999) for i in range(steps)])
    want = np.cumprod(1 - betas)
    got = diffusion.squaredcos_schedule(steps)
    np.testing.assert_allclose(got.betas, betas, rtol=1e-6)
    np.testing.assert_allclose(got.alphas_cumprod, want, rtol=5e-5)  # float32 cumprod, as diffusers
    assert got.betas[-1] == pytest.approx(0.999)  # the cap binds at the last step


def test_ddpm_step_with_the_true_noise_recovers_x0():
    sched = diffusion.squaredcos_schedule(10)
    rng = np.random.default_rng(0)
    x0 = jnp.asarray(rng.uniform(-0.9, 0.9, (3, 8, 2)), jnp.float32)
    eps = jnp.asarray(rng.normal(size=(3, 8, 2)), jnp.float32)
    t = jnp.asarray([0, 4, 9])
    x_t = diffusion.add_noise(sched, x0, eps, t)
    np.testing.assert_allclose(diffusion.predicted_x0(sched, x_t, eps, t), x0, atol=2e-3)
    # the last step (t=0) with the exact eps lands on x0
    x1 = diffusion.add_noise(sched, x0, eps, jnp.zeros(3, jnp.int32))
    np.testing.assert_allclose(diffusion.ddpm_step(sched, eps, 0, x1, jnp.zeros_like(x0)), x0, atol=1e-4)


def test_nomad_sampling_is_deterministic_per_seed():
    cfg, variables = _init("nomad_clip")
    batch = golden_batch()
    a, b = predict(cfg, variables, batch), predict(cfg, variables, batch)
    np.testing.assert_array_equal(np.asarray(a.waypoints), np.asarray(b.waypoints))
    other = tiny_cfg("nomad_clip", "model.baseline.sample_seed=7")
    c = predict(other, variables, batch)
    assert c.waypoints.shape == (8, 8, 2)
    assert not np.allclose(np.asarray(a.waypoints), np.asarray(c.waypoints))
    # the (cumsum of unnormalised) deltas are bounded by the action statistics
    deltas = np.diff(np.asarray(a.waypoints), axis=1, prepend=0.0)
    assert (deltas >= nomad.DELTA_MIN - 1e-4).all() and (deltas <= nomad.DELTA_MAX + 1e-4).all()


def test_nomad_targets_roundtrip():
    way = jnp.asarray(golden_batch().waypoints)
    nd = nomad.normalize_deltas(nomad.waypoint_deltas(way))
    np.testing.assert_allclose(jnp.cumsum(nomad.unnormalize_deltas(nd), axis=1), way, atol=1e-5)


def test_vint_waypoints_are_the_cumulative_sum_of_its_deltas():
    cfg, variables = _init("vint_clip")
    deltas = np.arange(8 * 4, dtype=np.float32).reshape(8, 4) / 10.0
    params = dict(variables["params"])
    head = params["action_predictor"]
    params["action_predictor"] = {"kernel": jnp.zeros_like(head["kernel"]), "bias": jnp.asarray(deltas.reshape(-1))}
    out = predict(cfg, {**variables, "params": params}, golden_batch())
    want = np.cumsum(deltas[:, :2], axis=0)
    np.testing.assert_allclose(np.asarray(out.waypoints), np.broadcast_to(want, (8, 8, 2)), rtol=1e-6)
    np.testing.assert_allclose(vint.waypoints_from_deltas(jnp.ones((1, 3, 2))), [[[1, 1], [2, 2], [3, 3]]])


def test_goal_mask_hides_the_goal():
    """A masked goal token changes no output token of NoMaD's encoder but through itself: the
    text has no effect on the pooled condition."""
    enc = vint.ContextGoalEncoder(16, 1, 2, 4)  # NoMaD's tiny encoder: the shapes its init compiled
    batch = golden_batch()
    obs, text = jnp.asarray(batch.obs, jnp.float32), jnp.asarray(batch.text, jnp.float32)
    v = enc.init(jax.random.key(0), obs, text, jnp.zeros(8, bool), deterministic=True)
    masked = jnp.ones(8, bool)
    a = enc.apply(v, obs, text, masked, deterministic=True)[:, :-1]
    b = enc.apply(v, obs, 5.0 * text, masked, deterministic=True)[:, :-1]
    np.testing.assert_allclose(a, b, atol=1e-5)
    c = enc.apply(v, obs, 5.0 * text, jnp.zeros(8, bool), deterministic=True)[:, :-1]
    assert not np.allclose(a, c)


def test_config_validation():
    with pytest.raises(config_lib.ConfigError, match="model.policy"):
        config_lib.load_config(None, ["model.policy=gnm"])
    with pytest.raises(config_lib.ConfigError, match="model.baseline.unet_dims"):
        config_lib.load_config(None, ["model.policy=nomad_clip", "model.baseline.unet_dims=12,24"])
    with pytest.raises(config_lib.ConfigError, match="baseline.heads"):
        config_lib.load_config(None, ["model.policy=vint_clip", "model.baseline.dim=30"])
    cfg = config_lib.load_config(None, list(baselines.SMALL_OVERRIDES) + ["model.policy=lelan"])
    assert baselines.width(cfg.model) == 128
    assert baselines.width(config_lib.load_config(None, ["model.policy=vint_clip"]).model) == 512


def test_unet_matches_a_pytorch_recreation():
    torch = pytest.importorskip("torch")
    from torch_unet1d import Unet1D, flax_params

    torch.manual_seed(0)
    dims, embed, k, cond_dim = (8, 16, 32), 8, 3, 16
    ref = Unet1D(2, cond_dim, dims, embed, k).eval()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(8, 8, 2)).astype(np.float32)
    cond = rng.normal(size=(8, cond_dim)).astype(np.float32)
    t = np.arange(8) % 10
    with torch.no_grad():
        want = ref(torch.from_numpy(x), torch.from_numpy(t), torch.from_numpy(cond)).numpy()
    net = diffusion.ConditionalUnet1D(2, dims, embed, k)
    shapes = jax.eval_shape(net.init, jax.random.key(0), x, t, cond)["params"]
    params = flax_params(ref)
    assert jax.tree.structure(shapes) == jax.tree.structure(params)
    assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(shapes), jax.tree.leaves(params)))
    got = net.apply({"params": params}, x, t, cond)
    np.testing.assert_allclose(np.asarray(got), want, atol=2e-5, rtol=1e-4)
    n_torch = sum(p.numel() for p in ref.parameters())
    assert n_torch == sum(math.prod(a.shape) for a in jax.tree.leaves(shapes))


@pytest.mark.parametrize("name, want", [("vint_clip", 16_719_393), ("nomad_clip", 7_747_747), ("lelan", 4_657_905)])
def test_published_size_parameter_counts(name, want, tmp_path):
    """`urbannav summary model.policy=...` at the published sizes, official widths, C = P = 8 (the
    counts docs/REFERENCE.md, "Baselines" sets beside the originals')."""
    from urbannav_jax.models import summary

    cfg = config_lib.load_config(None, [f"model.policy={name}", f"data.root={tmp_path}", "data.dataset=none"])
    text, total = summary.summarize(cfg)
    assert total == want
    assert f"model.policy={name}" in text.splitlines()[0]


@pytest.mark.slow
def test_nomad_trains_validates_and_checkpoints_through_the_loop(tmp_path):
    """The whole program on a baseline: train steps, periodic validation (the sampler under the
    predictor's jit and shardings), checkpoints holding the horizon buffer, final scoring."""
    from random_store import make_dataset

    root = make_dataset(tmp_path / "data" / "rand")
    cfg = tiny_cfg("nomad_clip", "train.batch_size=8", "train.log_every=2", "eval.batch_size=32",
                   "train.progress=false", "train.controls=[]", f"data.root={root.parent}",
                   f"data.dataset={root.name}", f"train.run_dir={tmp_path / 'runs'}", "train.steps=4",
                   "train.eval_every=2", "train.checkpoint_every=2", "train.name=nomad")
    results = loop.train_and_evaluate(cfg)
    assert results["steps"] == 4
    assert math.isfinite(results["val"]["exact"]["ADE"])
