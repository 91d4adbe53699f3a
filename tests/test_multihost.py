"""Multi-process training: two processes on loopback (4 fake CPU devices each) train, checkpoint,
resume and evaluate the same job as one process with 8 devices, and agree with it.

Fast tests pin the pieces (per-process data rows, ``dist`` config, process-0-only writes); the slow
test starts the real processes through ``jax.distributed.initialize``.
"""

import json
import os
import socket
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from random_store import make_dataset, make_random_store

from urbannav_jax import config as config_lib
from urbannav_jax import distributed, run_files
from urbannav_jax.config import DistConfig, SamplerConfig
from urbannav_jax.data import pipeline

REPO = Path(__file__).resolve().parent.parent
TINY = ["model.attn_dim=16", "model.num_layers=1", "model.num_heads=2", "model.decoder_dims=16,8",
        "train.batch_size=16", "train.log_every=10", "eval.batch_size=32", "train.progress=false",
        "optim.lr=1e-3", "train.controls=[]", "eval.baselines=[]", "data.eval_splits=[test_seen,test_unseen]",
        "train.steps=60", "train.eval_every=30", "train.checkpoint_every=30"]
SCRIPT = """
import json, sys
from urbannav_jax import config as c
from urbannav_jax.training import loop
cfg = c.load_config(None, sys.argv[1:])
r = loop.train_and_evaluate(cfg)
print("RESULT " + json.dumps(r))
"""


# ----------------------------------------------------------------------------- fast: the pieces


def test_processes_read_the_rows_of_one_global_stream(tmp_path):
    store = make_random_store(tmp_path / "s", n_traj=4, frames=60)
    cfg = SamplerConfig()

    def batches(batch_size, p=0, n=1, k=5):
        it = iter(pipeline.train_dataset(store, cfg, seed=3, batch_size=batch_size, process_index=p, process_count=n))
        return [next(it) for _ in range(k)]

    one = batches(8)
    two = [batches(4, p, 2) for p in (0, 1)]
    for k in range(5):  # global batch k = process 0's rows, then process 1's
        for field in ("index", "obs", "past", "waypoints"):
            joined = np.concatenate([getattr(two[0][k], field), getattr(two[1][k], field)])
            np.testing.assert_array_equal(joined, getattr(one[k], field))


def test_dist_config_is_checked_at_load():
    assert config_lib.load_config(None, []).dist == DistConfig()
    for bad, key in (("dist.coordinator_address=nohost", "dist.coordinator_address"),
                     ("dist.num_processes=-1", "dist.num_processes"), ("train.fsdp=0", "train.fsdp")):
        with pytest.raises(config_lib.ConfigError, match=key):
            config_lib.load_config(None, [bad])
    with pytest.raises(config_lib.ConfigError, match="dist.process_id=2: expected < dist.num_processes=2"):
        config_lib.load_config(None, ["dist.num_processes=2", "dist.process_id=2"])


def test_initialize_on_a_plain_machine_does_nothing(monkeypatch):
    for var in distributed.ENV.values():
        monkeypatch.delenv(var, raising=False)
    assert distributed.initialize(DistConfig(initialize="off")) is False
    assert distributed.initialize(DistConfig()) is False  # auto, no cluster, no values
    with pytest.raises(distributed.DistributedInitError, match="needs dist.coordinator_address"):
        distributed.initialize(DistConfig(initialize="explicit", num_processes=2, process_id=0))
    monkeypatch.setenv("JAX_NUM_PROCESSES", "two")
    with pytest.raises(distributed.DistributedInitError, match="JAX_NUM_PROCESSES='two'"):
        distributed.initialize(DistConfig())


def test_only_process_zero_writes_run_files(tmp_path, monkeypatch):
    run = run_files.RunDir(tmp_path / "r")
    cfg = config_lib.load_config(None, [])
    monkeypatch.setattr(run_files.jax, "process_index", lambda: 1)
    run.write_config(cfg)
    run.log({"step": 1})
    run.write_results({"a": 1})
    digest = run.save_params({"params": {"w": np.ones(3, np.float32)}})
    assert len(digest) == 64 and not (tmp_path / "r").exists()
    monkeypatch.setattr(run_files.jax, "process_index", lambda: 0)
    assert run.save_params({"params": {"w": np.ones(3, np.float32)}}) == digest
    run.write_results({"a": 1})
    assert run.finished


# ----------------------------------------------------------------------------- slow: real processes


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _launch(args: list[str], devices: int) -> subprocess.Popen:
    """Each process writes its output to files, not pipes: the pipes would be read one process at a
    time, and a process that filled its own (64 KiB of warnings) would block while its peer
    waited for it in a collective."""
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    out, err = tempfile.TemporaryFile("w+"), tempfile.TemporaryFile("w+")
    p = subprocess.Popen([sys.executable, "-c", SCRIPT, *args], env=env, cwd=REPO, text=True, stdout=out, stderr=err)
    p.output_files = (out, err)
    return p


def _results(procs: list[subprocess.Popen], timeout: float = 240) -> list[dict]:
    out = []
    try:
        for p in procs:
            p.wait(timeout=timeout)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()  # a hung process must not outlive the test
                p.wait()
    for p in procs:
        for f in p.output_files:
            f.seek(0)
        stdout, stderr = (f.read() for f in p.output_files)
        assert p.returncode == 0, stderr[-4000:]
        out.append(json.loads(next(ln for ln in stdout.splitlines() if ln.startswith("RESULT "))[7:]))
    return out


def _two_processes(args: list[str]) -> list[dict]:
    port = _free_port()
    dist = [f"dist.coordinator_address=127.0.0.1:{port}", "dist.num_processes=2"]
    return _results([_launch([*args, *dist, f"dist.process_id={i}"], devices=4) for i in (0, 1)])


@pytest.mark.slow
def test_two_processes_train_resume_and_evaluate_like_one_process_of_eight_devices(tmp_path):
    data = make_dataset(tmp_path / "data" / "rand")
    base = TINY + [f"data.root={data.parent}", f"data.dataset={data.name}"]
    multi = base + [f"train.run_dir={tmp_path / 'multi'}", "train.name=m"]

    stopped = _two_processes([*multi, "train.stop_after=30"])  # a checkpoint at 30, written collectively
    assert [r["stopped_at"] for r in stopped] == [30, 30]
    # Both processes started at once: the single-process reference shares the two cores after them.
    two = _two_processes(multi)
    (one,) = _results([_launch([*base, f"train.run_dir={tmp_path / 'single'}", "train.name=s"], devices=8)])

    assert [r["resumed_from"] for r in two] == [30, 30]
    # Every process scored the same table (predictions gathered across processes) ...
    assert two[0]["splits"] == two[1]["splits"] and two[0]["val"] == two[1]["val"]
    assert two[0]["params_sha256"] == two[1]["params_sha256"]
    # ... and the job is the one-process job: the same batches, the same 8-device program. The
    # gradient all-reduce crosses processes (Gloo) in another order than within one process, so
    # the two agree to float32 rounding, not bit for bit (measured: the step-1 grad norms differ
    # in the 7th digit). Adam turns the sign of a near-zero gradient into a whole +-lr step, so
    # single weights differ by a few lr (measured after 60 steps, resumed or not: |params| differ
    # by 0.30% in L2, losses equal to 5 digits, ADE to 1e-6 relative).
    a = run_files.flatten_variables(run_files.RunDir(tmp_path / "multi" / "m").load_variables())
    b = run_files.flatten_variables(run_files.RunDir(tmp_path / "single" / "s").load_variables())
    assert a.keys() == b.keys()
    diff = np.sqrt(sum(np.sum((a[k] - b[k]) ** 2) for k in a)) / np.sqrt(sum(np.sum(b[k] ** 2) for k in b))
    assert diff < 1e-2, diff
    # With weights apart by up to 1% the metrics agree to about 1e-4 on one install and 3e-4 on a fresh
    # one (angle_5 12.5509 vs 12.5473), so they are held to 1e-3, ten times closer than the params.
    for split in ("test_seen", "test_unseen"):
        for k, v in one["splits"][split]["exact"].items():
            assert two[0]["splits"][split]["exact"][k] == pytest.approx(v, rel=1e-3, abs=1e-5), (split, k)
    # Process 0 alone wrote the run's files: each logged step once, with the one-process losses.
    def train_losses(run):
        lines = [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]
        return {ln["step"]: ln["loss"] for ln in lines if ln["split"] == "train"}

    multi_losses, single_losses = train_losses(tmp_path / "multi" / "m"), train_losses(tmp_path / "single" / "s")
    assert list(multi_losses) == [10, 20, 30, 40, 50, 60]
    np.testing.assert_allclose(list(multi_losses.values()), list(single_losses.values()), rtol=1e-4)
    saved = json.loads((tmp_path / "multi" / "m" / "results.json").read_text())
    assert saved["params_sha256"] == two[0]["params_sha256"]


@pytest.mark.slow
def test_a_preemption_notice_to_one_process_stops_every_process_at_the_same_step(tmp_path):
    """SIGTERM reaching one host only: the processes compare their flags at the log boundary and
    all stop after the same step with one collective checkpoint, instead of one host leaving the
    other waiting in the next collective."""
    import signal
    import time

    data = make_dataset(tmp_path / "data" / "rand")
    args = [a for a in TINY if not a.startswith(("train.steps", "train.eval_every", "train.checkpoint_every"))]
    args += [f"data.root={data.parent}", f"data.dataset={data.name}", f"train.run_dir={tmp_path / 'runs'}",
             "train.name=p", "train.steps=2000"]
    port = _free_port()
    dist = [f"dist.coordinator_address=127.0.0.1:{port}", "dist.num_processes=2"]
    procs = [_launch([*args, *dist, f"dist.process_id={i}"], devices=2) for i in (0, 1)]
    metrics = tmp_path / "runs" / "p" / "metrics.jsonl"
    deadline = time.monotonic() + 240
    while not (metrics.is_file() and '"train"' in metrics.read_text()):  # training is under way
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "training never started"
        time.sleep(0.2)
    procs[1].send_signal(signal.SIGTERM)  # process 1 only
    results = _results(procs)
    steps = [r["preempted_at"] for r in results]
    assert steps[0] == steps[1] and steps[0] % 10 == 0 and steps[0] < 2000, steps
    assert (tmp_path / "runs" / "p" / "checkpoints" / str(steps[0])).is_dir()
