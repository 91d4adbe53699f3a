"""Sharded params and optimizer state (FSDP) on a data x fsdp mesh.

The rule (which dimension of which array is sharded) is pinned here in-process; the training
test runs in a subprocess on 8 fake CPU devices, like the data-parallel test of test_training.py.
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import pytest
from jax.sharding import PartitionSpec as P
from random_store import make_dataset

from urbannav_jax import distributed

REPO = Path(__file__).resolve().parent.parent


def test_fsdp_shards_the_largest_dividing_dimension_of_large_arrays():
    big = distributed.MIN_FSDP_SIZE
    assert distributed.fsdp_spec((128, 512), 4) == P(None, "fsdp")
    assert distributed.fsdp_spec((512, 128), 4) == P("fsdp", None)
    assert distributed.fsdp_spec((big // 4 * 3, 3), 4) == P("fsdp", None)  # 3 does not divide: the other dim
    assert distributed.fsdp_spec((big - 1,), 1) == P() == distributed.fsdp_spec((big - 1,), 4)  # small: replicated
    assert distributed.fsdp_spec((big + 1,), 2) == P()  # no dividing dimension: replicated
    assert distributed.fsdp_spec((128, 512), 1) == P()


def test_mesh_shape_and_a_bad_fsdp_is_one_clear_line():
    mesh = distributed.make_mesh(fsdp=1)
    assert mesh.axis_names == distributed.AXES and mesh.devices.shape == (jax.device_count(), 1)
    with pytest.raises(distributed.MeshError, match=r"train.fsdp=3: expected a divisor of the 2 devices"):
        distributed.make_mesh(2, fsdp=3)


TINY = ["model.attn_dim=128", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "train.batch_size=16", "train.log_every=5", "eval.batch_size=32", "train.progress=false",
        "optim.lr=1e-3", "train.controls=[]", "eval.baselines=[]", "data.eval_splits=[test_unseen]",
        "train.steps=50", "model.dropout=0.0"]
SCRIPT = """
import json, sys
import jax
from urbannav_jax import config as c
from urbannav_jax.data import pipeline
from urbannav_jax import distributed
from urbannav_jax.training import checkpointing, loop, optim
out = {}
for fsdp in (1, 4):
    args = sys.argv[2:] + [f"train.run_dir={sys.argv[1]}", f"train.name=f{fsdp}", f"train.fsdp={fsdp}"]
    if fsdp == 4:  # stop half way and resume: the checkpoint restores onto the sharded layout
        loop.train_and_evaluate(c.load_config(None, args + ["train.stop_after=25"]))
    cfg = c.load_config(None, args)
    r = loop.train_and_evaluate(cfg)
    losses = [json.loads(l)["loss"] for l in open(f"{sys.argv[1]}/f{fsdp}/metrics.jsonl") if '"train"' in l]
    # the layout a restored state gets: that of the (sharded) state it restores into
    mesh = distributed.make_mesh(fsdp=fsdp)
    data = loop.open_datasets(cfg)
    example = pipeline.example_batch(data.train, cfg.sampler, 16)
    tx = optim.make_optimizer(cfg.optim, 50)
    with loop.one_off_setup():
        state = loop.init_train_state(jax.random.key(0), example, cfg.model, tx, mesh)
        it = iter(pipeline.train_dataset(data.train, cfg.sampler, seed=0, batch_size=16))
        ck = checkpointing.Checkpointer(cfg.train.run_dir + f"/f{fsdp}/checkpoints")
        restored, _ = ck.restore_latest(state, it, cfg)
        ck.close()
    leaves, restored_leaves = jax.tree.leaves(state), jax.tree.leaves(restored)
    out[fsdp] = {"losses": losses, "resumed_from": r["resumed_from"], "ADE": r["splits"]["test_unseen"]["exact"]["ADE"],
                 "sharded": sum("fsdp" in str(a.sharding.spec) for a in leaves), "leaves": len(leaves),
                 "restored_same_layout": all(a.sharding == b.sharding for a, b in zip(leaves, restored_leaves)),
                 "restored_step": int(jax.device_get(restored.step)),
                 "param_bytes_per_device": sum(a.addressable_shards[0].data.nbytes
                                               for a in jax.tree.leaves(state.params))}
print("RESULT " + json.dumps(out))
"""


@pytest.mark.slow  # three short trainings on 8 fake devices: about 2.5 min on 2 loaded cores
def test_fsdp4_trains_like_fsdp1_on_eight_devices(tmp_path):
    data = make_dataset(tmp_path / "data" / "rand")
    args = TINY + [f"data.root={data.parent}", f"data.dataset={data.name}"]
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=8", JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "runs"), *args], env=env,
                          capture_output=True, text=True, cwd=REPO, timeout=600)
    assert proc.returncode == 0, proc.stderr[-4000:]
    out = json.loads(next(ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT "))[7:])
    one, four = out["1"], out["4"]
    assert one["sharded"] == 0 and four["sharded"] > 0  # fsdp=4 really shards (params and both Adam moments)
    assert four["param_bytes_per_device"] < 0.5 * one["param_bytes_per_device"]
    assert four["resumed_from"] == 25 and four["restored_same_layout"] and four["restored_step"] == 50
    # Same batches, same math, another partitioning: the reductions run in another order, so the
    # loss curves agree to float32 rounding (measured: 8e-7 relative at most, through a resume),
    # not bit for bit.
    assert len(one["losses"]) == len(four["losses"]) == 10
    assert four["losses"] == pytest.approx(one["losses"], rel=1e-3)
    assert four["ADE"] == pytest.approx(one["ADE"], rel=1e-3)
