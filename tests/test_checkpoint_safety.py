"""Nothing a rejected command touches is lost; moved and damaged runs still resume or report.

Every check on "untouched" hashes every file of the run directory (and lists every folder), so a
rewrite with the same bytes passes but any new, removed or changed file fails.
"""

import hashlib
import json
import shutil
import warnings

import pytest
from random_store import TINY_TRAIN, make_dataset

from urbannav_jax import config as config_lib
from urbannav_jax import run_files
from urbannav_jax.evaluation import rescore
from urbannav_jax.training import checkpointing, experiment, loop
from urbannav_jax.training.checkpointing import (
    CheckpointMismatchError,
    NoRestorableCheckpointError,
    restore_newest_intact,
)

TINY = TINY_TRAIN


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return make_dataset(tmp_path_factory.mktemp("data") / "rand")


@pytest.fixture(scope="module")
def straight(data_root, tmp_path_factory):
    """An uninterrupted 6-step run: every resumed run below must end with its params, bit for bit."""
    return loop.train_and_evaluate(tiny_cfg(data_root, tmp_path_factory.mktemp("runs"), "train.name=s",
                                            "train.steps=6"))


def tiny_cfg(data_root, run_dir, *extra):
    return config_lib.load_config(None, TINY + [f"data.root={data_root.parent}", f"data.dataset={data_root.name}",
                                                f"train.run_dir={run_dir}", *extra])


def tree_digest(root) -> dict[str, str]:
    """{relative path: sha256 of the bytes, or "dir"} for everything under ``root``."""
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        out[rel] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def truncate_step(run, step: int) -> None:
    """Damage a kept checkpoint as a full disk or a killed copy would: every state file cut in half."""
    for p in (run / "checkpoints" / str(step) / "state").rglob("*"):
        if p.is_file():
            data = p.read_bytes()
            p.write_bytes(data[: len(data) // 2])


# ----------------------------------------------------------------------------- rejected commands


@pytest.mark.parametrize("finished", [False, True])
def test_rejected_command_leaves_the_run_directory_byte_identical(data_root, tmp_path, finished):
    extra = ("train.steps=4",) if finished else ("train.steps=4", "train.stop_after=2")
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=x", *extra))
    before = tree_digest(tmp_path)
    assert (tmp_path / "x" / "config.yaml").is_file() and any("checkpoints" in k for k in before)
    bad = tiny_cfg(data_root, tmp_path, "train.name=x", "train.steps=4", "model.attn_dim=64")
    with pytest.raises(CheckpointMismatchError, match="differs in model.attn_dim"):
        loop.train_and_evaluate(bad)
    with pytest.raises(CheckpointMismatchError, match="differs in model.attn_dim"):
        experiment.run_main_job(bad)  # the main job checks before it builds or opens any data
    assert tree_digest(tmp_path) == before


def test_main_job_checks_every_run_before_touching_data(data_root, tmp_path):
    # A control's run directory written under another config rejects the whole job up front,
    # before the policy's own (new) run directory is created.
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=m_text_blind", "train.steps=2",
                                     "train.text_blind=true"))
    before = tree_digest(tmp_path)
    job = tiny_cfg(data_root, tmp_path, "train.name=m", "train.steps=4", "train.controls=[text_blind]",
                   "model.num_layers=2")
    with pytest.raises(CheckpointMismatchError, match="m_text_blind.*differs in model.num_layers"):
        experiment.run_main_job(job)
    assert tree_digest(tmp_path) == before


def test_stop_after_in_the_main_job_stops_cleanly_and_resumes(data_root, tmp_path, capsys):
    args = ("train.name=job", "train.steps=4", "train.controls=[text_blind]", "eval.baselines=[constant_velocity]")
    out = experiment.run_main_job(tiny_cfg(data_root, tmp_path, *args, "train.stop_after=2"))
    printed = capsys.readouterr().out
    assert out == {"stopped_at": 2, "steps": 4}
    assert "stopped at step 2 of 4" in printed and "to resume" in printed
    assert "skipped: the text-blind control, the baselines and the tables" in printed
    assert not (tmp_path / "job" / "tables").exists() and not (tmp_path / "job_text_blind").exists()
    summary = experiment.run_main_job(tiny_cfg(data_root, tmp_path, *args))
    assert set(summary["methods"]) == {"UrbanNav (ours)", "UrbanNav, text-blind", "constant velocity"}
    assert json.loads((tmp_path / "job" / "results.json").read_text())["resumed_from"] == 2
    assert (tmp_path / "job" / "tables" / "table1.md").is_file()


# ----------------------------------------------------------------------------- moved runs


def test_a_moved_and_renamed_run_directory_resumes(data_root, tmp_path, straight):
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path / "a", "train.name=r", "train.steps=6", "train.stop_after=2"))
    shutil.copytree(tmp_path / "a" / "r", tmp_path / "b" / "moved")
    shutil.rmtree(tmp_path / "a" / "r")
    resumed = loop.train_and_evaluate(tiny_cfg(data_root, tmp_path / "b", "train.name=moved", "train.steps=6"))
    assert resumed["resumed_from"] == 2
    assert resumed["params_sha256"] == straight["params_sha256"]
    assert "resumable" in str(config_lib.TrainConfig.__dataclass_fields__["run_dir"].metadata)
    assert {"train.run_dir", "train.name", "train.stop_after"} <= config_lib.resumable_keys()
    assert "model.attn_dim" not in config_lib.resumable_keys()


# ----------------------------------------------------------------------------- damaged checkpoints


def test_restore_newest_intact_tries_each_step_newest_first():
    tried = []

    def restore(step):
        tried.append(step)
        if step > 4:
            raise OSError(f"step {step} truncated")
        return f"state@{step}"

    with pytest.warns(UserWarning, match="checkpoint step 8 does not restore") as record:
        found = restore_newest_intact([2, 8, 4, 6], restore, where="ckpts")
    assert found == checkpointing.Restored(4, "state@4", (8, 6)) and tried == [8, 6, 4]
    assert any("step 6 does not restore" in str(w.message) for w in record)
    assert restore_newest_intact([], restore, where="ckpts") is None

    def broken(step):
        raise OSError(f"step {step} truncated")

    with pytest.warns(UserWarning), pytest.raises(NoRestorableCheckpointError, match="step 3: OSError: step 3 trunc"):
        restore_newest_intact([3], broken, where="ckpts")

    def mismatch(step):
        raise CheckpointMismatchError("another run")

    with pytest.raises(CheckpointMismatchError):  # a checkpoint of another run is not "damaged"
        restore_newest_intact([1, 2], mismatch, where="ckpts")


def test_a_truncated_latest_checkpoint_falls_back_to_the_previous_one(data_root, tmp_path, straight):
    cfg = tiny_cfg(data_root, tmp_path, "train.name=d", "train.steps=6", "train.checkpoint_every=2")
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=d", "train.steps=6",
                                     "train.checkpoint_every=2", "train.stop_after=4"))
    run = tmp_path / "d"
    assert sorted(int(p.name) for p in (run / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4]
    truncate_step(run, 4)
    damaged = tree_digest(run / "checkpoints" / "4")
    with pytest.warns(UserWarning, match="checkpoint step 4 does not restore"):
        resumed = loop.train_and_evaluate(cfg)
    assert resumed["resumed_from"] == 2
    assert resumed["params_sha256"] == straight["params_sha256"]
    # kept, byte for byte, out of the way of the steps the resumed run wrote again
    assert tree_digest(run / checkpointing.DAMAGED_DIR / "4") == damaged


def test_no_restorable_checkpoint_is_a_clear_error_and_deletes_nothing(data_root, tmp_path):
    cfg = tiny_cfg(data_root, tmp_path, "train.name=z", "train.steps=6", "train.checkpoint_every=2")
    loop.train_and_evaluate(tiny_cfg(data_root, tmp_path, "train.name=z", "train.steps=6",
                                     "train.checkpoint_every=2", "train.stop_after=4"))
    for step in (2, 4):
        truncate_step(tmp_path / "z", step)
    before = tree_digest(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(NoRestorableCheckpointError, match=r"no kept checkpoint restores \(step 4: .*; step 2: "):
            loop.train_and_evaluate(cfg)
    assert tree_digest(tmp_path) == before


def test_a_finished_run_with_damaged_checkpoints_still_reports_its_results(data_root, tmp_path, capsys):
    cfg = tiny_cfg(data_root, tmp_path, "train.name=f", "train.steps=4", "train.checkpoint_every=2")
    first = loop.train_and_evaluate(cfg)
    for step in (2, 4):
        truncate_step(tmp_path / "f", step)
    before = tree_digest(tmp_path)
    again = loop.train_and_evaluate(cfg)  # the finished command, rerun
    assert again["splits"]["test_unseen"]["exact"]["ADE"] == first["splits"]["test_unseen"]["exact"]["ADE"]
    assert again["params_sha256"] == first["params_sha256"]
    assert tree_digest(tmp_path) == before
    rescore.main([tmp_path / "f"], tmp_path / "tables", [], published=False)
    assert "already finished" in capsys.readouterr().out
    assert "f" in (tmp_path / "tables" / "table1.csv").read_text()
    assert run_files.RunDir(tmp_path / "f").finished
