"""Preemption-safe training: SIGTERM stops with a checkpoint, SIGKILL resumes bit-identically,
the best validation checkpoint survives resumes, and ``train.init_from`` fine-tunes.

Fast tests run in process (a SIGTERM sent to this process at a chosen step); the slow ones kill
real train commands (``python -m urbannav_jax.cli train``) with SIGKILL and SIGTERM.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import warnings
from pathlib import Path

import jax
import numpy as np
import pytest
from random_store import TINY_TRAIN, make_dataset
from safetensors.numpy import load_file

from urbannav_jax import config as config_lib
from urbannav_jax import run_files
from urbannav_jax.data import pipeline
from urbannav_jax.data.store import FeatureStore
from urbannav_jax.training import checkpointing, loop, optim, preemption
from urbannav_jax.training.checkpointing import CheckpointMismatchError, InitFromError

REPO = Path(__file__).resolve().parent.parent
TINY = TINY_TRAIN


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "rand")


def tiny_args(data_root, run_dir, *extra) -> list[str]:
    return TINY + [f"data.root={data_root.parent}", f"data.dataset={data_root.name}", f"train.run_dir={run_dir}",
                   *extra]


def tiny_cfg(data_root, run_dir, *extra):
    return config_lib.load_config(None, tiny_args(data_root, run_dir, *extra))


def steps_of(checkpoints: Path) -> list[int]:
    return sorted(int(p.name) for p in checkpoints.iterdir() if p.name.isdigit())


# ----------------------------------------------------------------------------- the handler


def test_notice_sets_a_flag_and_restores_the_previous_handlers():
    before = {s: signal.getsignal(s) for s in preemption.SIGNALS}
    with preemption.notice() as flag:
        assert not flag.requested
        os.kill(os.getpid(), signal.SIGTERM)  # would end this test process without the handler
        deadline = time.monotonic() + 5
        while not flag.requested and time.monotonic() < deadline:
            time.sleep(0.01)
        assert flag.requested and flag.signal_name == "SIGTERM"
        os.kill(os.getpid(), signal.SIGTERM)  # a repeated notice changes nothing
        time.sleep(0.05)
        assert flag.signal_name == "SIGTERM"
    assert {s: signal.getsignal(s) for s in preemption.SIGNALS} == before


def test_first_ctrl_c_asks_for_a_checkpoint_the_second_interrupts():
    # what SIGINT did before: Python's default, or ignored when pytest was started in the background
    before = signal.getsignal(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt):
        with preemption.notice() as flag:
            signal.raise_signal(signal.SIGINT)
            assert flag.requested and flag.signal_name == "SIGINT"
            signal.raise_signal(signal.SIGINT)
            pytest.fail("the second SIGINT must raise KeyboardInterrupt")
    assert signal.getsignal(signal.SIGINT) is before


# ----------------------------------------------------------------------------- SIGTERM in the loop

STRAIGHT = ("train.steps=8", "train.eval_every=2", "train.best_metric=AOE")


@pytest.fixture(scope="module")
def straight(data_root, tmp_path_factory):
    """An uninterrupted 8-step run keeping best/ by validation AOE: (results, run directory)."""
    runs = tmp_path_factory.mktemp("runs")
    return loop.train_and_evaluate(tiny_cfg(data_root, runs, "train.name=s", *STRAIGHT)), runs / "s"


def sigterm_at_step(monkeypatch, step: int) -> None:
    """Send this process SIGTERM (once) just as the compiled step ``step`` is called."""
    real = loop.compile_train_step

    def compile_train_step(*args, **kwargs):
        compiled, calls = real(*args, **kwargs), []

        def step_fn(*a, **k):
            calls.append(1)
            if len(calls) == step:
                os.kill(os.getpid(), signal.SIGTERM)
            return compiled(*a, **k)

        return step_fn

    monkeypatch.setattr(loop, "compile_train_step", compile_train_step)


def test_sigterm_finishes_the_step_saves_and_resumes_bit_identically(data_root, tmp_path, straight, monkeypatch,
                                                                     capsys):
    results, straight_run = straight
    sigterm_at_step(monkeypatch, 3)
    out = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=p", *STRAIGHT))
    monkeypatch.undo()
    ckpts = tmp_path / "p" / "checkpoints"
    assert out == {"name": "p", "preempted_at": 3, "steps": 8, "checkpoint": str(ckpts / "3")}
    assert f"SIGTERM received: stopped at step 3 of 8, checkpoint saved at step 3 in {ckpts / '3'}" \
        in capsys.readouterr().out
    assert steps_of(ckpts) == [3] and not list(ckpts.glob("*tmp*"))  # the async save was waited for
    records = [json.loads(ln) for ln in (tmp_path / "p" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["split"] == "train"] == [2, 3]  # the partial window is logged
    assert checkpointing.read_best(tmp_path / "p").step == 2  # the only validation so far
    resumed = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=p", *STRAIGHT))
    assert resumed["resumed_from"] == 3
    assert resumed["params_sha256"] == results["params_sha256"]
    assert checkpointing.read_best(tmp_path / "p") == checkpointing.read_best(straight_run)


def test_a_half_written_orbax_save_is_ignored(data_root, tmp_path, straight):
    # What SIGKILL during an async save leaves: an uncommitted "<step>.orbax-checkpoint-tmp" dir.
    args = ("train.name=k", "train.checkpoint_every=2", *STRAIGHT)
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, *args, "train.stop_after=4"))
    ckpts = tmp_path / "k" / "checkpoints"
    partial = ckpts / "6.orbax-checkpoint-tmp"
    shutil.copytree(ckpts / "4", partial)
    for p in partial.rglob("*"):
        if p.is_file():
            p.write_bytes(p.read_bytes()[:7])
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # no damaged-checkpoint warning: it never was a step
        resumed = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, *args))
    assert resumed["resumed_from"] == 4 and resumed["params_sha256"] == straight[0]["params_sha256"]
    assert not partial.exists() and not (tmp_path / "k" / checkpointing.DAMAGED_DIR).exists()


def test_keep_checkpoints_keeps_the_newest_n(data_root, tmp_path):
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=n", "train.steps=8",
                                     "train.checkpoint_every=1", "train.keep_checkpoints=3", "train.stop_after=6"))
    assert steps_of(tmp_path / "n" / "checkpoints") == [4, 5, 6]


# ----------------------------------------------------------------------------- best/


def fake_val(value: float, metric: str = "AOE") -> dict:
    return {"exact": {metric: value}}


def test_best_checkpoint_keeps_the_strictly_better_value_across_restarts(tmp_path):
    variables = {"params": {"w": np.arange(3, dtype=np.float32)}, "batch_stats": {}}
    best = checkpointing.BestCheckpoint(tmp_path, "AOE")
    assert best.offer(2, fake_val(10.0), variables)
    assert not best.offer(4, fake_val(12.0), variables) and not best.offer(5, fake_val(float("nan")), variables)
    better = {"params": {"w": np.ones(3, np.float32)}, "batch_stats": {}}
    assert best.offer(6, fake_val(8.0), better)
    record = checkpointing.read_best(tmp_path)
    assert (record.step, record.metric, record.value) == (6, "AOE", 8.0)
    flat = load_file(str(tmp_path / "best" / "params.safetensors"))
    assert run_files.params_digest(flat) == record.params_sha256
    np.testing.assert_array_equal(flat["params/w"], np.ones(3))
    again = checkpointing.BestCheckpoint(tmp_path, "AOE")  # a resumed run continues the comparison
    assert not again.offer(6, fake_val(8.0), better)  # a replayed step with the same value: no rewrite
    assert not again.offer(8, fake_val(9.0), variables)
    assert sorted(p.name for p in (tmp_path / "best").iterdir()) == ["best.json", "params.safetensors"]
    with pytest.warns(UserWarning, match="records the best AOE; train.best_metric=arrival_acc starts a new"):
        acc = checkpointing.BestCheckpoint(tmp_path, "arrival_acc")
    assert acc.offer(9, fake_val(0.5, "arrival_acc"), variables)
    assert acc.offer(10, fake_val(0.7, "arrival_acc"), variables)  # higher is better
    assert not acc.offer(11, fake_val(0.6, "arrival_acc"), variables)
    assert not checkpointing.BestCheckpoint(tmp_path / "off", "").offer(1, fake_val(1.0), variables)
    assert not (tmp_path / "off").exists()


def test_every_best_metric_has_a_direction():
    import typing

    assert set(typing.get_args(config_lib.BestMetric)) - {""} == set(checkpointing.LOWER_IS_BETTER)
    with pytest.raises(config_lib.ConfigError, match="train.best_metric"):
        config_lib.load_config(None, ["train.best_metric=loss"])
    with pytest.raises(config_lib.ConfigError, match="train.keep_checkpoints=0: expected > 0"):
        config_lib.load_config(None, ["train.keep_checkpoints=0"])


def test_the_training_run_keeps_its_best_validation(straight):
    _, run = straight
    vals = [r for r in map(json.loads, (run / "metrics.jsonl").read_text().splitlines()) if r["split"] == "val"]
    assert [r["step"] for r in vals] == [2, 4, 6, 8]
    want = min(vals, key=lambda r: r["AOE"])  # first of equals: only a strictly better value replaces
    record = checkpointing.read_best(run)
    assert (record.step, record.value) == (want["step"], want["AOE"])
    assert run_files.params_digest(load_file(str(run / "best" / "params.safetensors"))) == record.params_sha256


# ----------------------------------------------------------------------------- init_from


def test_init_from_errors_are_one_line_and_name_the_problem(data_root, tmp_path, straight):
    _, source = straight
    cfg = lambda *a: tiny_cfg(data_root, tmp_path, "train.name=ft", "train.steps=2", *a)  # noqa: E731
    with pytest.raises(InitFromError, match=r"train.init_from=.*nowhere: no such directory"):
        loop.train_and_evaluate(cfg(f"train.init_from={tmp_path / 'nowhere'}"))
    unfinished = tmp_path / "unfinished"
    (unfinished / "checkpoints").mkdir(parents=True)
    with pytest.raises(InitFromError, match=r"no params.safetensors \(the run has not finished"):
        loop.train_and_evaluate(cfg(f"train.init_from={unfinished}"))
    with pytest.raises(InitFromError, match=r"params/.* has shape \(.*\) there but \(.*\) in this config$"):
        loop.train_and_evaluate(cfg(f"train.init_from={source}", "model.decoder_dims=16,4"))
    assert not (tmp_path / "ft" / "config.yaml").exists()  # rejected before the run was recorded


def test_init_from_params_takes_the_source_params_with_a_fresh_optimizer(data_root, tmp_path, straight):
    results, source = straight
    cfg = tiny_cfg(data_root, tmp_path, "train.name=ft", f"train.init_from={source}")
    tx = optim.make_optimizer(cfg.optim, 4)
    example = pipeline.example_batch(FeatureStore.open(data_root / "train"), cfg.sampler, 8)
    with loop.one_off_setup():
        fresh = loop.create_train_state(jax.random.key(0), example, cfg.model, tx)
    state, digest = checkpointing.init_from_params(fresh, cfg.train.init_from)
    assert digest == results["params_sha256"] == run_files.params_digest(
        run_files.flatten_variables({"params": state.params, "batch_stats": state.batch_stats}))
    assert state.step is fresh.step and state.opt_state is fresh.opt_state
    with pytest.raises(InitFromError, match="has no params/"):
        checkpointing.init_from_params(fresh._replace(params={"w": jax.numpy.zeros(2)}), str(source))


@pytest.mark.slow
def test_init_from_fine_tunes_and_a_resume_does_not_reapply_it(data_root, tmp_path, straight, capsys):
    _, source = straight
    copy = tmp_path / "source"
    shutil.copytree(source, copy)
    ft = ("train.steps=4", "train.checkpoint_every=2", f"train.init_from={copy}")
    whole = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=ft_whole", *ft))
    assert "fine-tuning from" in capsys.readouterr().out
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=ft", *ft, "train.stop_after=2"))
    assert "fine-tuning from" in capsys.readouterr().out
    shutil.rmtree(copy)  # the resume reads its own checkpoint only: the source is never read again
    resumed = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=ft", *ft))
    assert "fine-tuning from" not in capsys.readouterr().out
    assert resumed["resumed_from"] == 2 and resumed["params_sha256"] == whole["params_sha256"]
    assert whole["params_sha256"] != loop.train_and_evaluate(  # from scratch: not the same run
        tiny_cfg(data_root, tmp_path, "train.name=scratch", *ft[:2]))["params_sha256"]
    with pytest.raises(CheckpointMismatchError, match="differs in train.init_from"):
        loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=ft", *ft[:2]))


# ----------------------------------------------------------------------------- real processes, killed

# The train command itself (``urbannav train``), tiny: 40 steps, a checkpoint every 5, a train
# record every step (the parent watches metrics.jsonl to know the step), validation every 10.
KILL_RUN = ("train.name=kill", "train.steps=40", "train.checkpoint_every=5", "train.log_every=1",
            "train.eval_every=10", "train.best_metric=AOE")


def train_command(data_root, run_dir, *extra) -> list[str]:
    return [sys.executable, "-m", "urbannav_jax.cli", "train", *tiny_args(data_root, run_dir, *extra)]


def child_env(cache: Path) -> dict[str, str]:
    # One persistent compilation cache for every child: each restart compiles the same step.
    return dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(cache), JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0.2",
                PYTHONUNBUFFERED="1")


def last_train_step(metrics: Path, skip_lines: int) -> int:
    """The newest train step logged after the first ``skip_lines`` lines (a line being written is skipped)."""
    if not metrics.is_file():
        return -1
    newest = -1
    for line in metrics.read_text().splitlines()[skip_lines:]:
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if rec.get("split") == "train":
            newest = max(newest, rec["step"])
    return newest


def run_until(cmd: list[str], env: dict, metrics: Path, step: int, sig: int, timeout: float = 150.0):
    """Start ``cmd``, send ``sig`` once it has logged train step >= ``step``; (returncode, output, step seen)."""
    skip = len(metrics.read_text().splitlines()) if metrics.is_file() else 0
    proc = subprocess.Popen(cmd, env=env, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline, seen = time.monotonic() + timeout, -1
    try:
        while proc.poll() is None and time.monotonic() < deadline:
            seen = last_train_step(metrics, skip)
            if seen >= step:
                proc.send_signal(sig)
                break
            time.sleep(0.02)
        out, _ = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    return proc.returncode, out, seen


def run_to_the_end(cmd: list[str], env: dict) -> None:
    proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True, timeout=170)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]


@pytest.fixture(scope="module")
def kill_straight(data_root, tmp_path_factory):
    """The uninterrupted run of KILL_RUN in a child process: (results, best record, compilation cache)."""
    runs, cache = tmp_path_factory.mktemp("kill_straight"), tmp_path_factory.mktemp("cache")
    run_to_the_end(train_command(data_root, runs, *KILL_RUN), child_env(cache))
    return json.loads((runs / "kill" / "results.json").read_text()), checkpointing.read_best(runs / "kill"), cache


@pytest.mark.slow
def test_sigkill_at_three_random_steps_then_resume_ends_bit_identical(data_root, tmp_path, kill_straight):
    straight_results, straight_best, cache = kill_straight
    targets = sorted(np.random.default_rng(20261215).choice(np.arange(3, 33), size=3, replace=False).tolist())
    metrics, env = tmp_path / "kill" / "metrics.jsonl", child_env(cache)
    for target in targets:
        code, out, seen = run_until(train_command(data_root, tmp_path, *KILL_RUN), env, metrics, target,
                                    signal.SIGKILL)
        assert code == -signal.SIGKILL, f"killed at step {target}? rc={code}, seen={seen}\n{out[-3000:]}"
    run_to_the_end(train_command(data_root, tmp_path, *KILL_RUN), env)
    results = json.loads((tmp_path / "kill" / "results.json").read_text())
    assert 0 < results["resumed_from"] < 40
    records = [json.loads(line) for line in metrics.read_text().splitlines()]  # every line whole
    assert [r["step"] for r in records if r["split"] == "train"] == list(range(1, 41))  # each step once
    assert [r["step"] for r in records if r["split"] == "val"] == [10, 20, 30, 40]
    assert results["params_sha256"] == straight_results["params_sha256"]
    assert checkpointing.read_best(tmp_path / "kill") == straight_best  # the comparison survived the kills


@pytest.mark.slow
def test_sigterm_to_the_train_command_exits_0_with_a_checkpoint_and_resumes(data_root, tmp_path, kill_straight):
    straight_results, straight_best, cache = kill_straight
    metrics, env = tmp_path / "kill" / "metrics.jsonl", child_env(cache)
    code, out, seen = run_until(train_command(data_root, tmp_path, *KILL_RUN), env, metrics, 12, signal.SIGTERM)
    assert code == 0, out[-3000:]
    line = next(ln for ln in out.splitlines() if "SIGTERM received" in ln)
    step = int(line.split("stopped at step ")[1].split()[0])
    assert step >= seen >= 12
    assert f"checkpoint saved at step {step} in {tmp_path / 'kill' / 'checkpoints' / str(step)}" in line
    assert "main job preempted" in out and "Run the same command" in out
    assert step in steps_of(tmp_path / "kill" / "checkpoints")
    assert not list((tmp_path / "kill" / "checkpoints").glob("*tmp*"))
    run_to_the_end(train_command(data_root, tmp_path, *KILL_RUN), env)
    results = json.loads((tmp_path / "kill" / "results.json").read_text())
    assert results["resumed_from"] == step
    assert results["params_sha256"] == straight_results["params_sha256"]
    assert checkpointing.read_best(tmp_path / "kill") == straight_best
