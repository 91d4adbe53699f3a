"""The training program end to end on a tiny random store: run dir, determinism, resume."""

import dataclasses
import json

import jax
import numpy as np
import pytest
from random_store import make_dataset

from urbannav_jax import config as config_lib
from urbannav_jax import run_files
from urbannav_jax.training import loop

TINY = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "train.batch_size=8", "train.log_every=2", "eval.batch_size=32", "train.progress=false",
        "optim.lr=1e-3", "train.controls=[]"]


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "rand")


def tiny_cfg(data_root, run_dir, *extra):
    return config_lib.load_config(None, TINY + [f"data.root={data_root.parent}", f"data.dataset={data_root.name}",
                                                f"train.run_dir={run_dir}", *extra])


def test_run_directory_contents_and_results(data_root, tmp_path):
    cfg = tiny_cfg(data_root, tmp_path, "train.steps=6", "train.eval_every=3", "train.name=a")
    res = loop.train_and_evaluate(cfg)
    run = tmp_path / "a"
    assert {"config.yaml", "metrics.jsonl", "params.safetensors", "results.json"} <= {p.name for p in run.iterdir()}
    assert config_lib.load_config(run / "config.yaml") == cfg
    lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
    train_lines = [ln for ln in lines if ln["split"] == "train"]
    assert [ln["step"] for ln in train_lines] == [2, 4, 6]
    assert all(np.isfinite(ln["loss"]) and ln["samples_per_s"] > 0 for ln in train_lines)
    assert {"reg", "ori", "arr", "hall"} <= set(train_lines[0])
    assert [ln["step"] for ln in lines if ln["split"] == "val"] == [3, 6]
    assert res["steps"] == 6 and set(res["splits"]) == {"test_seen", "test_unseen"}
    for split in res["splits"].values():
        assert {"AOE", "MAOE", "ADE", "MADE", "arrival_acc"} <= set(split["exact"])
        assert split["num_samples"] > 0 and "official" in split
    saved = json.loads((run / "results.json").read_text())
    assert saved["params_sha256"] == run_files.params_digest(run_files.flatten_variables(
        run_files.RunDir(run).load_variables()))


def test_same_config_same_params_digest(data_root, tmp_path):
    a = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=4", "train.name=a"))
    b = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=4", "train.name=b"))
    c = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=4", "train.name=c", "train.seed=1"))
    assert a["params_sha256"] == b["params_sha256"] != c["params_sha256"]
    assert a["splits"]["test_unseen"]["exact"] == b["splits"]["test_unseen"]["exact"]


def test_resume_from_checkpoint_is_bit_identical(data_root, tmp_path):
    straight = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=8", "train.name=straight"))
    # Interrupt: a run of 4 steps leaves its final checkpoint at step 4 ...
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=8", "train.name=resumed",
                                     "train.checkpoint_every=4", "train.stop_after=4"))
    # ... and the same command again continues from it.
    resumed = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=8", "train.name=resumed",
                                               "train.checkpoint_every=4"))
    assert resumed["resumed_from"] == 4
    assert resumed["params_sha256"] == straight["params_sha256"]


@pytest.mark.slow
def test_a_resume_after_a_kill_logs_every_step_once(data_root, tmp_path):
    """A kill after the checkpoint at step 4 but with steps 5 and 6 logged: the resume cuts
    metrics.jsonl back to what it held at step 4, so each step is logged once."""
    import shutil

    args = ("train.steps=8", "train.name=killed", "train.checkpoint_every=2", "train.log_every=1",
            "train.eval_every=3")
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, *args, "train.stop_after=6"))
    run = tmp_path / "killed"
    shutil.rmtree(run / "checkpoints" / "6")  # as if killed before the save at step 6 was written
    lines = (run / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines if json.loads(x)["split"] == "train"] == [1, 2, 3, 4, 5, 6]
    with open(run / "metrics.jsonl", "a") as f:
        f.write('{"step": 7, "split": "tr')  # and a record cut off mid-write
    resumed = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, *args))
    assert resumed["resumed_from"] == 4
    records = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["split"] == "train"] == list(range(1, 9))
    assert [r["step"] for r in records if r["split"] == "val"] == [3, 6, 8]


def test_text_blind_ignores_the_instruction(data_root, tmp_path):
    cfg = tiny_cfg(data_root, tmp_path, "train.steps=2", "train.name=blind", "train.text_blind=true")
    loop.train_and_evaluate(cfg)
    variables = run_files.RunDir(tmp_path / "blind").load_variables()
    from urbannav_jax.data import pipeline
    from urbannav_jax.data.store import FeatureStore
    store = FeatureStore.open(data_root / "test_unseen")
    batch = pipeline.example_batch(store, cfg.sampler, 4)
    other = batch._replace(text=np.random.default_rng(0).normal(size=batch.text.shape).astype(batch.text.dtype))
    from urbannav_jax import distributed
    from urbannav_jax.evaluation.predictions import policy_predictor
    predictor = policy_predictor(variables, cfg, distributed.make_mesh())
    waypoints = lambda p, b: jax.device_get(p(b).waypoints)  # noqa: E731
    np.testing.assert_array_equal(waypoints(predictor, batch), waypoints(predictor, other))
    seeing = policy_predictor(variables, dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, text_blind=False)), distributed.make_mesh())
    assert not np.array_equal(waypoints(seeing, batch), waypoints(seeing, other))


def test_non_finite_loss_stops_with_a_clear_message(data_root, tmp_path):
    cfg = tiny_cfg(data_root, tmp_path, "train.steps=6", "train.name=nan", "optim.lr=1e30", "optim.grad_clip=0")
    with pytest.raises(loop.NonFiniteLossError, match="non-finite training metrics at step"):
        loop.train_and_evaluate(cfg)


def test_resuming_under_another_config_is_a_clear_error(data_root, tmp_path):
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=2", "train.name=x"))
    from urbannav_jax.training.checkpointing import CheckpointMismatchError
    with pytest.raises(CheckpointMismatchError, match="differs in model.attn_dim"):
        loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=2", "train.name=x", "model.attn_dim=8"))


@pytest.mark.slow  # a subprocess over eight host devices: tens of seconds
def test_data_parallel_over_eight_devices_matches_one_device(data_root, tmp_path):
    """The same job on a mesh of 8 fake CPU devices: batch split 8 ways, gradients all-reduced."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    args = TINY + [f"data.root={data_root.parent}", f"data.dataset={data_root.name}", "train.steps=3",
                   "data.eval_splits=[test_unseen]"]
    script = (
        "import sys, json, jax; from urbannav_jax import config as c; from urbannav_jax.training import loop; "
        "cfg = c.load_config(None, sys.argv[2:] + [f'train.run_dir={sys.argv[1]}']); "
        "r = loop.train_and_evaluate(cfg); "
        "print(json.dumps({'devices': jax.device_count(), 'ADE': r['splits']['test_unseen']['exact']['ADE']}))"
    )
    out = {}
    for n in (1, 8):
        env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={n}")
        proc = subprocess.run([sys.executable, "-c", script, str(tmp_path / f"d{n}"), *args], env=env,
                              capture_output=True, text=True, cwd=Path(__file__).resolve().parent.parent)
        assert proc.returncode == 0, proc.stderr[-3000:]
        out[n] = json.loads(proc.stdout.strip().splitlines()[-1])
    assert out[8]["devices"] == 8 and out[1]["devices"] == 1
    assert out[8]["ADE"] == pytest.approx(out[1]["ADE"], rel=1e-3)


def test_tables_command_rescores_runs_on_one_evaluation_set(data_root, tmp_path):
    from urbannav_jax.evaluation import rescore
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=2", "train.name=full"))
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.steps=2", "train.name=nofilm", "model.film=false"))
    written = rescore.main([tmp_path / "full", tmp_path / "nofilm"], tmp_path / "tables",
                                    ["constant_velocity"], published=False, samples_per_goal=2)
    assert {p.name for p in written} == {f"table{i}.{e}" for i in (1, 3) for e in ("md", "csv", "tex")}
    rows = [ln.split(",")[0] for ln in (tmp_path / "tables" / "table1.csv").read_text().splitlines()]
    assert {"full", "nofilm", "constant velocity"} <= set(rows)
    table3 = (tmp_path / "tables" / "table3.md").read_text()
    assert "| full | ✓ | ✓ |" in table3 and "| nofilm | ✗ | ✓ |" in table3
    assert "exact metrics" in (tmp_path / "tables" / "table1.md").read_text()  # eval.mode, said in the caption
    rescore.main([tmp_path / "full"], tmp_path / "published", [], published=True, samples_per_goal=2)
    published = (tmp_path / "published" / "table1.md").read_text()
    assert "official metrics (the authors' per-batch means, batch 16" in published
    assert "UrbanNav (published)" in published


def test_snapshot_copies_every_leaf_into_its_own_buffer_and_outlives_a_donating_step():
    tree = jax.device_put({"a": np.arange(6.0, dtype=np.float32).reshape(2, 3),
                           "b": {"c": np.ones((4,), jax.numpy.bfloat16)}})
    copy = loop.snapshot(tree)
    for x, y in zip(jax.tree.leaves(tree), jax.tree.leaves(copy)):
        assert y.sharding == x.sharding and y.dtype == x.dtype
        assert y.unsafe_buffer_pointer() != x.unsafe_buffer_pointer()
    expected = jax.tree.map(np.asarray, tree)
    donate = jax.jit(lambda t: jax.tree.map(lambda v: v * 0, t), donate_argnums=0)
    jax.block_until_ready(donate(tree))  # the original's buffers are gone
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, copy), expected)
