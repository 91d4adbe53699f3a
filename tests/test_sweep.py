"""Loss-weight sweeps: the grid, the refused keys, and a member against a standalone run of its config."""

import functools
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from event_files import read_scalars
from random_store import make_dataset
from test_train_golden import golden_batch

from urbannav_jax import config as config_lib
from urbannav_jax import run_files
from urbannav_jax.evaluation import rescore
from urbannav_jax.models import policy
from urbannav_jax.training import event_writers, loop, losses, optim, sweep

TINY = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "model.dropout=0.1", "train.batch_size=8", "train.log_every=2", "eval.batch_size=32", "train.progress=false",
        "optim.lr=1e-3", "train.steps=6", "train.controls=[]", "eval.baselines=[]", "data.eval_splits=[test_unseen]"]
LR, STEPS = 1e-3, 6


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "rand")


def sweep_args(data_root, run_dir, *extra):
    return TINY + [f"data.root={data_root.parent}", f"data.dataset={data_root.name}", f"train.run_dir={run_dir}",
                   "train.name=sw", *extra]


# ----------------------------------------------------------------------------- the grid (fast)


def test_grid_axes_overrides_and_member_configs(tmp_path):
    overrides, axes = sweep.split_grid(["loss.w_ori=1,5,10", "model.decoder_dims=16,8", "loss.w_hall=0.2",
                                        "train.seed=0,1", f"train.run_dir={tmp_path}", "train.name=s",
                                        "train.data_seed=-1"])
    assert axes == [sweep.Axis("loss.w_ori", (1.0, 5.0, 10.0)), sweep.Axis("train.seed", (0, 1))]
    # a tuple field's commas are its own syntax, and a single value is a plain override
    assert overrides == ["model.decoder_dims=16,8", "loss.w_hall=0.2", f"train.run_dir={tmp_path}", "train.name=s",
                         "train.data_seed=-1"]
    base, members = sweep.build_members(None, overrides + ["train.seed=7"], axes[:1])
    assert [m.name for m in members] == ["w_ori=1", "w_ori=5", "w_ori=10"]
    base, members = sweep.build_members(None, overrides, axes)
    assert [m.name for m in members] == ["w_ori=1_seed=0", "w_ori=1_seed=1", "w_ori=5_seed=0", "w_ori=5_seed=1",
                                         "w_ori=10_seed=0", "w_ori=10_seed=1"]
    m = members[3]
    assert (m.cfg.loss.w_ori, m.cfg.train.seed, m.cfg.loss.w_hall) == (5.0, 1, 0.2)
    assert m.cfg.model.decoder_dims == (16, 8)
    # the data stream is the sweep's (base seed 0), recorded so the member's config reproduces it alone
    assert m.cfg.train.data_seed == 0 and loop.data_seed(m.cfg) == 0 != m.cfg.train.seed
    assert loop.run_path(m.cfg) == tmp_path / "s" / "members" / "w_ori=5_seed=1"
    assert m.cfg.train.controls == ()
    assert not (tmp_path / "s").exists()  # parsing writes nothing


def test_data_seed_defaults_to_the_train_seed():
    cfg = config_lib.load_config(None, ["train.seed=4"])
    assert cfg.train.data_seed == -1 and loop.data_seed(cfg) == 4
    assert loop.data_seed(config_lib.load_config(None, ["train.seed=4", "train.data_seed=2"])) == 2
    with pytest.raises(config_lib.ConfigError, match="train.data_seed=-2: expected >= -1"):
        config_lib.load_config(None, ["train.data_seed=-2"])


@pytest.mark.parametrize("token, message", [
    ("model.attn_dim=16,32", "changes the model's shapes or the training data.*run one sweep .*per value of "
                             "model.attn_dim"),
    ("data.val_fraction=0.1,0.2", "changes the model's shapes or the training data"),
    ("sampler.input_noise=0,0.1", "changes the model's shapes or the training data"),
    ("train.batch_size=8,16", "changes the model's shapes or the training data"),
    ("optim.lr=1e-3,1e-4", "optim.lr' is not a traced value of the train step"),
])
def test_a_key_that_cannot_share_the_program_is_one_clear_error(token, message, tmp_path, capsys):
    with pytest.raises(sweep.SweepError, match=message):
        sweep.split_grid(["loss.w_ori=1,5", token])
    # through the command: one error line, exit code 2, nothing written
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    if token.startswith("model."):  # one subprocess is enough to pin the command's error layer
        proc = subprocess.run([sys.executable, "-m", "urbannav_jax.sweep", "loss.w_ori=1,5", token,
                               f"train.run_dir={tmp_path}"], env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, proc.stderr
        lines = proc.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: grid key 'model.attn_dim'"), proc.stderr
        assert not any(tmp_path.iterdir())


@pytest.mark.parametrize("tokens, message", [
    (["loss.w_ori=1,5", "loss.w_ori=2,3"], "given twice"),
    (["loss.w_ori=1,5", "loss.w_ori=2"], "both a grid axis and an override"),
    (["loss.w_ori=1,,5"], "an empty value"),
    (["loss.w_ori=1,1"], "a value is given twice"),
    (["loss.w_ori=1,high"], "expected float"),
    (["train.seed=0,1.5"], "expected int"),
    (["loss.w_ori=0.1234567,0.1234568"], "both be named 'w_ori=0.123457'"),
    (["loss.w_ori=1,[5"], r"grid 'loss.w_ori=1,\[5': '\[5' is not a YAML value"),
    (["loss.w_hall=0,{a"], r"grid 'loss.w_hall=0,\{a': '\{a' is not a YAML value"),
    (["loss.w_ori=1,5", "model.attn_dim=[16"], r"override 'model.attn_dim=\[16': '\[16' is not a YAML value"),
    (["train.seed=0,true"], "expected int"),
], ids=["twice", "axis-and-override", "empty", "repeated", "word", "fraction-seed", "same-name", "yaml-list",
        "yaml-map", "yaml-override", "bool-seed"])
def test_malformed_grids(tokens, message):
    kind = config_lib.ConfigError if "expected" in message or "YAML" in message else sweep.SweepError
    with pytest.raises(kind, match=message):
        sweep.build_members(None, *sweep.split_grid(tokens))


def test_a_sweep_needs_a_grid_and_refuses_stop_after(tmp_path):
    with pytest.raises(sweep.SweepError, match="nothing to sweep"):
        sweep.run_sweep(None, [f"train.run_dir={tmp_path}", "loss.w_ori=5"])
    with pytest.raises(sweep.SweepError, match="train.stop_after=3: a sweep keeps no intermediate checkpoints"):
        sweep.run_sweep(None, [f"train.run_dir={tmp_path}", "loss.w_ori=1,5", "train.stop_after=3"])
    assert not any(tmp_path.iterdir())
    (tmp_path / "urbannav").mkdir()
    (tmp_path / "urbannav" / "config.yaml").write_text("{}")  # a normal run's directory
    with pytest.raises(sweep.SweepError, match="is the run directory of a normal run.*train.name=urbannav_sweep"):
        sweep.run_sweep(None, [f"train.run_dir={tmp_path}", "train.name=urbannav", "loss.w_ori=1,5"])
    assert sorted(p.name for p in (tmp_path / "urbannav").iterdir()) == ["config.yaml"]


# ----------------------------------------------------------------------------- training


# Biases whose true gradient is zero: a Linear's bias right before a BatchNorm (the norm removes
# it) and the attention key bias (softmax ignores a constant per query). Their gradient is
# rounding noise, which Adam scales up to an update of about +-lr whatever its size, so vmapped
# and unbatched arithmetic (equal to ~1e-7) move them apart by up to ~lr per step; the running
# means of the norms after them follow. Every other array must agree to float32 rounding.
GRADIENT_FREE = ("fusion/linear1/bias", "fusion/linear2/bias", "text_compress/bias", "in_proj_bias", "/mean")


def assert_params_close(a: dict, b: dict, steps: int = STEPS) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if any(s in k for s in GRADIENT_FREE):
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=2 * LR * steps, err_msg=k)
        else:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-4, atol=1e-5, err_msg=k)


def flat_params(run_path: Path) -> dict:
    return run_files.flatten_variables(run_files.RunDir(run_path).load_variables())


def test_the_vmapped_step_is_the_train_step_per_member():
    """Two members (weights, seeds) through the sweep's program against loop.train_step alone, 3 steps."""
    cfg = config_lib.load_config(None, TINY)
    tx = optim.make_optimizer(cfg.optim, 100)
    batch = jax.device_put(golden_batch())
    weights = [dict(losses.loss_weights(cfg.loss), ori=2.0), dict(losses.loss_weights(cfg.loss), ori=5.0, hall=0.0)]
    states = [loop.create_train_state(jax.random.key(s), batch, cfg.model, tx) for s in (0, 1)]
    keys = [jax.random.key(10 + s) for s in (0, 1)]
    mesh = sweep.sweep_mesh(2, 8)
    stacked_w = {t: jnp.asarray([w[t] for w in weights], jnp.float32) for t in weights[0]}
    stacked_keys = jax.random.wrap_key_data(jnp.stack([jax.random.key_data(k) for k in keys]))
    state = jax.device_put(sweep.stacked(states))
    compiled = sweep.compile_sweep_step(cfg, tx, mesh, state, batch, stacked_keys, stacked_w)
    alone = jax.jit(functools.partial(loop.train_step, cfg=cfg, tx=tx))
    for _ in range(3):
        state, m = compiled(state, jax.device_put(golden_batch()), stacked_keys, stacked_w)
        for i in range(2):
            states[i], mi = alone(states[i], batch, keys[i], weights=weights[i])
            for k in mi:  # the norms see the gradient-free biases' +-lr updates (GRADIENT_FREE)
                rel = 2e-3 if k in ("update_norm", "param_norm") else 1e-4
                assert float(m[k][i]) == pytest.approx(float(mi[k]), rel=rel, abs=1e-6), k
    for i in range(2):
        assert_params_close(run_files.flatten_variables(sweep.member_slice(state.params, i)),
                            run_files.flatten_variables(states[i].params), steps=3)
    assert float(m["hall"][1]) > 0 and float(m["loss"][0]) != pytest.approx(float(m["loss"][1]))


def test_traced_weights_replace_the_config_weights():
    cfg = config_lib.load_config(None, ["loss.w_ori=3", "loss.w_heading=0.5"]).loss
    b = golden_batch()
    rng = np.random.default_rng(1)
    out = policy.Outputs(waypoints=rng.normal(size=b.waypoints.shape).astype(np.float32),
                         orientation=rng.normal(size=b.waypoints.shape).astype(np.float32),
                         arrival_logit=rng.normal(size=b.arrived.shape).astype(np.float32),
                         features=rng.normal(size=b.future.shape).astype(np.float32), batch_stats={})
    total, terms = losses.compute_losses(out, b, cfg)
    same, _ = jax.jit(lambda w: losses.compute_losses(out, b, cfg, w))(losses.loss_weights(cfg))
    assert float(same) == pytest.approx(float(total), rel=1e-6)
    other, _ = jax.jit(lambda w: losses.compute_losses(out, b, cfg, w))(dict(losses.loss_weights(cfg), ori=0.0))
    assert float(other) == pytest.approx(float(total) - 3 * float(terms["ori"]), rel=1e-5)
    with pytest.raises(ValueError, match="unknown terms"):
        losses.compute_losses(out, b, cfg, {"orientation": 1.0})


@pytest.mark.slow
def test_member_matches_a_standalone_run_of_its_config(data_root, tmp_path):
    out = sweep.run_sweep(None, sweep_args(data_root, tmp_path, "loss.w_ori=2,5", "train.seed=0,1"))
    names = ["w_ori=2_seed=0", "w_ori=2_seed=1", "w_ori=5_seed=0", "w_ori=5_seed=1"]
    assert list(out["members"]) == names and all(m["status"] == "trained" for m in out["members"].values())
    members = tmp_path / "sw" / "members"

    # The member with a non-default weight and a seed other than the data seed, trained alone
    # from its own config.yaml (moved: run_dir is not identity).
    member = members / "w_ori=2_seed=1"
    cfg = config_lib.load_config(member / "config.yaml", [f"train.run_dir={tmp_path / 'alone'}"])
    assert (cfg.loss.w_ori, cfg.train.seed, cfg.train.data_seed) == (2.0, 1, 0)
    alone = loop.train_and_evaluate(cfg)
    assert_params_close(flat_params(tmp_path / "alone" / "w_ori=2_seed=1"), flat_params(member))
    mine = out["results"]["w_ori=2_seed=1"]
    assert sorted(mine) == sorted(alone)  # results.json has a normal run's keys
    for split_a, split_b in ((alone["val"], mine["val"]), (alone["splits"]["test_unseen"],
                                                            mine["splits"]["test_unseen"])):
        a, b = split_a["exact"], split_b["exact"]
        assert a["AOE"] == pytest.approx(b["AOE"], abs=0.2) and a["ADE"] == pytest.approx(b["ADE"], rel=2e-3)
    logs = [[json.loads(ln) for ln in (run / "metrics.jsonl").open()] for run in (tmp_path / "alone" / member.name,
                                                                                   member)]
    assert [(r["step"], r["split"]) for r in logs[0]] == [(r["step"], r["split"]) for r in logs[1]]
    train_a, train_b = ([r for r in log if r["split"] == "train"] for log in logs)
    assert [r["step"] for r in train_b] == [2, 4, 6]
    assert [r["loss"] for r in train_a] == pytest.approx([r["loss"] for r in train_b], rel=1e-5)
    if event_writers.tensorboard_available():  # train.log_to=auto: the member's curves for TensorBoard too
        scalars = read_scalars(member / event_writers.EVENTS_DIR)
        assert sorted(scalars["train/loss"]) == [2, 4, 6] and list(scalars["val/AOE"]) == [6]

    # the weight and the seed each change the member
    p = {n: flat_params(members / n) for n in names}
    assert not np.allclose(p["w_ori=2_seed=1"]["params/fusion/linear1/kernel"],
                           p["w_ori=5_seed=1"]["params/fusion/linear1/kernel"], atol=1e-4)
    assert run_files.params_digest(p["w_ori=2_seed=0"]) != run_files.params_digest(p["w_ori=2_seed=1"])

    # the table: every member, the best by validation AOE marked
    csv = (tmp_path / "sw" / "sweep.csv").read_text().splitlines()
    assert csv[0].startswith("member,loss.w_ori,train.seed,status,best,val_AOE")
    assert len(csv) == 5 and sum(",best," in ln for ln in csv[1:]) == 1
    best = min(names, key=lambda n: out["results"][n]["val"]["exact"]["AOE"])
    assert out["best"] == best and f"| {best} |" in (tmp_path / "sw" / "sweep.md").read_text()

    # a member directory is a run directory for the tables and rescoring
    _, scores, _ = rescore.evaluate_run(member)
    assert scores["test_unseen"]["exact"] == mine["splits"]["test_unseen"]["exact"]

    # a rerun reports the finished members, training nothing
    before = (member / "params.safetensors").stat().st_mtime_ns
    again = sweep.run_sweep(None, sweep_args(data_root, tmp_path, "loss.w_ori=2,5", "train.seed=0,1"))
    assert all(m["status"] == "finished before" for m in again["members"].values())
    assert "train_s" not in again["timing"] and (member / "params.safetensors").stat().st_mtime_ns == before
    assert again["best"] == best


def test_a_member_dir_holding_another_config_stops_the_sweep_before_work(data_root, tmp_path):
    members = tmp_path / "sw" / "members" / "w_ori=2"
    members.mkdir(parents=True)
    other = config_lib.load_config(None, sweep_args(data_root, tmp_path, "model.attn_dim=8", "train.name=w_ori=2"))
    (members / "config.yaml").write_text(config_lib.dump_yaml(other))
    from urbannav_jax.training.checkpointing import CheckpointMismatchError
    with pytest.raises(CheckpointMismatchError, match="differs in .*model.attn_dim"):
        sweep.run_sweep(None, sweep_args(data_root, tmp_path, "loss.w_ori=2,5"))
    assert sorted(p.name for p in (tmp_path / "sw" / "members").iterdir()) == ["w_ori=2"]


@pytest.mark.slow
def test_a_diverging_member_is_reported_and_the_others_finish(data_root, tmp_path):
    # 3e38 x a regression loss of ~2 overflows float32: that member's loss is inf from step 1.
    out = sweep.run_sweep(None, sweep_args(data_root, tmp_path, "loss.w_reg=1,3e38"))
    assert out["members"]["w_reg=1"]["status"] == "trained"
    assert out["members"]["w_reg=3e+38"]["status"] == "diverged at step 1"
    bad = tmp_path / "sw" / "members" / "w_reg=3e+38"
    assert (bad / "config.yaml").is_file() and not run_files.RunDir(bad).finished
    assert run_files.RunDir(tmp_path / "sw" / "members" / "w_reg=1").finished
    assert out["best"] == "w_reg=1" and "diverged at step 1" in (tmp_path / "sw" / "sweep.md").read_text()


@pytest.mark.slow
def test_members_spread_over_a_sweep_mesh_axis_match_one_device(data_root, tmp_path):
    """Eight fake CPU devices: 2 members on the "sweep" axis, each batch split 4 ways on "data"."""
    args = sweep_args(data_root, tmp_path / "d8", "loss.w_ori=2,5")
    script = ("import sys, json, jax; from urbannav_jax.training import sweep; "
              "out = sweep.run_sweep(None, sys.argv[1:]); print(json.dumps({'devices': jax.device_count()}))")
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8",
               PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    proc = subprocess.run([sys.executable, "-c", script, *args], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert json.loads(proc.stdout.strip().splitlines()[-1]) == {"devices": 8}
    summary = json.loads((tmp_path / "d8" / "sw" / "sweep.json").read_text())
    assert summary["mesh"] == {"sweep": 2, "data": 4}
    sweep.run_sweep(None, sweep_args(data_root, tmp_path / "d1", "loss.w_ori=2,5"))
    for name in ("w_ori=2", "w_ori=5"):
        assert_params_close(flat_params(tmp_path / "d8" / "sw" / "members" / name),
                            flat_params(tmp_path / "d1" / "sw" / "members" / name))
