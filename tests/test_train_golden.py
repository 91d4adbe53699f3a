"""Pinned training behaviour: one step's numbers, overfitting one batch, the logged learning rate,
the schedules (ours and the authors'), and that a NaN state is never checkpointed.

The golden numbers were measured once on CPU (float32) from the fixed params and batch below;
a change to the model, the losses or the optimizer that moves them is a behaviour change and
must update them knowingly.
"""

import functools
import json

import jax
import numpy as np
import pytest
from random_store import make_dataset

from urbannav_jax import config as config_lib
from urbannav_jax.data.batch import Batch
from urbannav_jax.training import checkpointing, loop, optim

TINY = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "optim.lr=1e-3", "optim.warmup_steps=0"]
# One train_step from init(key(0)) on golden_batch(), key(1), a 100-step cosine at lr 1e-3.
GOLDEN = {"loss": 8.894941, "grad_norm": 16.51226, "update_norm": 0.09812739, "param_norm": 16.698496,
          "reg": 2.4009438, "ori": 0.8861593, "arr": 0.72745705, "hall": 2.6292822}


def golden_batch(b=8, t=8, h=8, d_v=16, d_t=8) -> Batch:
    """A fixed batch built from a seeded generator only (no store, no sampler)."""
    rng = np.random.default_rng(0)
    past = np.cumsum(rng.normal(0.0, 0.1, (b, t, 2)) + [0.0, 1.0], axis=1).astype(np.float32)
    past -= past[:, -1:]
    way = (np.arange(1, h + 1)[None, :, None] * np.array([0.1, 1.0])).astype(np.float32)
    way = way + rng.normal(0, 0.05, (b, h, 2)).astype(np.float32)
    return Batch(obs=rng.normal(size=(b, t, d_v)).astype(np.float16),
                 future=rng.normal(size=(b, h, d_v)).astype(np.float16),
                 text=rng.normal(size=(b, d_t)).astype(np.float16), past=past, waypoints=way,
                 arrived=(np.arange(b) % 2).astype(np.float32), goal=rng.normal(size=(b, 2)).astype(np.float32),
                 step_scale=np.ones(b, np.float32), weight=np.ones(b, np.float32), index=np.arange(b))


def _setup(*extra, total_steps=100):
    cfg = config_lib.load_config(None, TINY + list(extra))
    tx = optim.make_optimizer(cfg.optim, total_steps)
    batch = golden_batch()
    with loop.one_off_setup():
        state = loop.create_train_state(jax.random.key(0), batch, cfg.model, tx)
        key = jax.random.key(1)
    step = jax.jit(functools.partial(loop.train_step, cfg=cfg, tx=tx))
    return step, state, jax.device_put(batch), key


def test_golden_single_step():
    step, state, batch, key = _setup()
    new_state, metrics = step(state, batch, key)
    # the norms as the loop takes them on a logged step
    metrics = {**metrics, **jax.jit(loop.update_and_param_norms)(new_state.params, state.params)}
    got = {k: float(v) for k, v in jax.device_get(metrics).items()}
    for name, want in GOLDEN.items():
        # Adam's first update is lr * g / (|g| + eps) per element: for the few gradients within a few
        # eps of zero it swings with the gradient's last bits, which move between installs; on a fresh
        # install (jax 0.10.2) the update norm moved by 1.1e-4 relative while the rest held to 1e-4.
        assert got[name] == pytest.approx(want, rel=1e-3 if name == "update_norm" else 1e-4), name
    assert got["lr"] == pytest.approx(1e-3, rel=1e-6)  # schedule(0): the first update's rate
    assert int(jax.device_get(new_state.step)) == 1


def test_overfits_one_batch():
    step, state, batch, key = _setup("optim.lr=3e-3", total_steps=10_000)
    first = None
    for _ in range(100):
        state, metrics = step(state, batch, key)
        first = float(jax.device_get(metrics["loss"])) if first is None else first
    last = float(jax.device_get(metrics["loss"]))
    # measured: 8.89 -> 0.36 in 100 steps
    assert first == pytest.approx(GOLDEN["loss"], rel=1e-4) and last < 0.6


# ----------------------------------------------------------------------------- schedules


def rates(sched, steps) -> np.ndarray:
    """The schedule at each step, evaluated on the host (a test-side read, not a hidden copy)."""
    with jax.transfer_guard("allow"):
        return np.array([float(sched(int(i))) for i in steps])


def test_cosine_schedule_spans_the_run_after_warmup():
    cfg = config_lib.load_config(None, ["optim.lr=1e-3", "optim.warmup_steps=10"]).optim
    sched = optim.learning_rate_schedule(cfg, 110)
    lr = rates(sched, [0, 10, 60, 110])
    assert lr[0] == 0.0 and lr[1] == pytest.approx(1e-3)
    assert lr[2] == pytest.approx(0.5e-3, rel=1e-5) and lr[3] == pytest.approx(0.0, abs=1e-9)


def test_authors_cosine_is_periodic_with_period_twice_t_max():
    cfg = config_lib.load_config(None, ["optim.lr=1e-4", "optim.schedule=authors_cosine"]).optim
    sched = optim.learning_rate_schedule(cfg, 1000)
    t = np.arange(0, 601)
    got = rates(sched, t)
    np.testing.assert_allclose(got, 0.5 * 1e-4 * (1 + np.cos(np.pi * t / 100)), rtol=1e-5, atol=1e-10)
    assert got[0] == pytest.approx(1e-4) and got[100] == pytest.approx(0.0, abs=1e-10)
    assert got[200] == pytest.approx(1e-4) and got[300] == pytest.approx(0.0, abs=1e-10)
    assert rates(sched, [40_000, 40_100]) == pytest.approx([1e-4, 0.0], abs=1e-10)  # still periodic far out
    with pytest.raises(optim.ScheduleError, match="warmup"):
        optim.learning_rate_schedule(config_lib.load_config(
            None, ["optim.schedule=authors_cosine", "optim.warmup_steps=5"]).optim, 1000)


def test_authors_cosine_matches_torch_stepped_per_batch():
    torch = pytest.importorskip("torch")
    p = torch.nn.Parameter(torch.zeros(1))
    opt = torch.optim.AdamW([p], lr=1e-4, weight_decay=1e-2)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=100)  # the authors' call, T_max = epochs
    theirs = []
    for _ in range(450):  # their loop: optimizer.step() with the current rate, then scheduler.step()
        theirs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    cfg = config_lib.load_config(None, ["optim.lr=1e-4", "optim.schedule=authors_cosine"]).optim
    ours = optim.learning_rate_schedule(cfg, 450)
    np.testing.assert_allclose(rates(ours, range(450)), theirs, rtol=1e-5, atol=1e-10)


# ----------------------------------------------------------------------------- the loop


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "rand")


LOOP = TINY + ["train.batch_size=8", "eval.batch_size=32", "train.progress=false", "train.controls=[]",
               "eval.baselines=[]", "data.eval_splits=[test_unseen]"]


def loop_cfg(data_root, run_dir, *extra):
    return config_lib.load_config(None, LOOP + [f"data.root={data_root.parent}", f"data.dataset={data_root.name}",
                                                f"train.run_dir={run_dir}", *extra])


def _train_records(run) -> list[dict]:
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    return [ln for ln in lines if ln["split"] == "train"]


def test_logged_learning_rate_is_the_rate_of_that_step(data_root, tmp_path):
    cfg = loop_cfg(data_root, tmp_path, "train.name=lr", "train.steps=6", "train.log_every=1",
                   "optim.warmup_steps=3", "optim.lr=1e-2")
    loop.train_and_evaluate(cfg)
    sched = optim.learning_rate_schedule(cfg.optim, 6)
    records = _train_records(tmp_path / "lr")
    assert [r["step"] for r in records] == [1, 2, 3, 4, 5, 6]
    # record N: after N updates; its lr is the rate update N applied, schedule(N - 1)
    np.testing.assert_allclose([r["lr"] for r in records], rates(sched, range(6)), rtol=1e-6)
    assert records[0]["lr"] == 0.0 and records[3]["lr"] == pytest.approx(1e-2)
    assert all(r["grad_norm"] > 0 and r["param_norm"] > 0 for r in records)
    assert records[0]["update_norm"] == 0.0 < records[1]["update_norm"]  # warmup starts at lr 0


def test_a_nan_state_is_never_checkpointed(data_root, tmp_path, monkeypatch):
    # A poisoned third batch; checkpoint_every is not a multiple of log_every, so only a check
    # before each save keeps the NaN state of step 3 out of the checkpoints.
    real = loop.pipeline.train_dataset
    seen = []

    def poison(batch):
        seen.append(1)
        return batch._replace(obs=np.full_like(batch.obs, np.nan)) if len(seen) == 3 else batch

    monkeypatch.setattr(loop.pipeline, "train_dataset", lambda *a, **k: real(*a, **k).map(poison))
    cfg = loop_cfg(data_root, tmp_path, "train.name=nan", "train.steps=8", "train.log_every=4",
                   "train.checkpoint_every=1")
    with pytest.raises(loop.NonFiniteLossError, match="non-finite training metrics at step 3") as err:
        loop.train_and_evaluate(cfg)
    assert "last checkpoint (if any) is intact" in str(err.value)
    ckpt = checkpointing.Checkpointer(tmp_path / "nan" / "checkpoints")
    try:
        assert ckpt.latest_step() == 2  # the last finite state; step 3 was refused
    finally:
        ckpt.close()


def test_profile_window_writes_a_trace_with_the_named_scopes(data_root, tmp_path):
    cfg = loop_cfg(data_root, tmp_path, "train.name=prof", "train.steps=4", "train.log_every=2",
                   "train.profile=1:3")
    loop.train_and_evaluate(cfg)
    traces = sorted((tmp_path / "prof" / "profile" / "plugins" / "profile").glob("*/*.xplane.pb"))
    assert len(traces) == 1, traces  # one window, one trace, in the layout xprof and TensorBoard read
    raw = traces[0].read_bytes()
    for scope in (b"data wait", b"forward", b"backward", b"optimizer"):
        assert scope in raw, scope


def test_the_text_blind_control_runs_the_policys_program_on_zeroed_text():
    """The loop zeroes a text-blind run's instruction on the host and compiles the policy's step
    (text_blind=False): the same executable serves both runs, with the in-program control's numbers."""
    from urbannav_jax import distributed

    cfg = config_lib.load_config(None, TINY)
    blind_cfg = config_lib.load_config(None, TINY + ["train.text_blind=true"])
    tx = optim.make_optimizer(cfg.optim, 100)
    mesh = distributed.make_mesh()
    batch = golden_batch()
    with loop.one_off_setup():
        a, b = (loop.init_train_state(jax.random.key(0), batch, cfg.model, tx, mesh) for _ in range(2))
        key = jax.random.key(1)
    policy_step = loop.compile_train_step(cfg, tx, mesh, a, batch, key, text_blind=False)
    shared = loop.compile_train_step(blind_cfg, tx, mesh, a, batch, key, text_blind=False)
    assert shared is policy_step  # one compile for the policy and its control
    in_program = loop.compile_train_step(blind_cfg, tx, mesh, b, batch, key)  # zeroes inside
    assert in_program is not policy_step
    zeroed = batch._replace(text=np.zeros_like(batch.text))
    for _ in range(3):
        a, ma = shared(a, distributed.to_global(zeroed, distributed.batch_sharded(mesh)), key)
        b, mb = in_program(b, distributed.to_global(batch, distributed.batch_sharded(mesh)), key)
    for x, y in zip(jax.tree.leaves(jax.device_get((a, ma))), jax.tree.leaves(jax.device_get((b, mb)))):
        np.testing.assert_array_equal(x, y)
