"""train.log_to=wandb: an offline W&B run in the run directory, one run id across resumes."""

from __future__ import annotations

import importlib.util

import pytest

from urbannav_jax.training import event_writers


def test_without_wandb_an_explicit_wandb_is_one_line(monkeypatch, tmp_path):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "wandb" else real(name, *a))
    with pytest.raises(event_writers.LogToError, match=r"^train.log_to=wandb: wandb is not installed"):
        event_writers.open_event_writers("wandb", tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_records_go_to_an_offline_run_inside_the_run_directory(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    monkeypatch.delenv("WANDB_MODE", raising=False)  # offline is the default: no network, no account
    run = tmp_path / "runs" / "tiny"
    run.mkdir(parents=True)
    writers = event_writers.open_event_writers("wandb", run, config={"train": {"steps": 4}})
    assert [type(w).__name__ for w in writers] == ["WandbWriter"]
    for step, loss in ((2, 0.8125), (4, 0.4375)):
        writers[0].write({"step": step, "split": "train", "loss": loss, "lr": 1e-3, "note": "skipped"})
    writers[0].write({"step": 4, "split": "val", "AOE": 12.5})
    writers[0].close()
    files = sorted((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(files) == 1
    data = files[0].read_bytes()
    for key in (b"train/loss", b"train/lr", b"val/AOE", b"0.8125", b"0.4375", b"12.5"):
        assert key in data, key  # the history records hold each scalar's key and JSON value
    assert b"skipped" not in data

    # a resumed run logs into the same W&B run: its id is the run directory's
    again = event_writers.open_event_writers("wandb", run)
    again[0].write({"step": 6, "split": "train", "loss": 0.25})
    again[0].close()
    runs = sorted((run / "wandb").glob("offline-run-*/run-*.wandb"))
    assert len(runs) == 2 and len({p.name for p in runs}) == 1


@pytest.mark.slow
def test_training_with_log_to_wandb_logs_every_record(tmp_path, monkeypatch):
    pytest.importorskip("wandb")
    import json

    from random_store import make_dataset
    from test_training import tiny_cfg

    from urbannav_jax.training import loop

    monkeypatch.delenv("WANDB_MODE", raising=False)
    root = make_dataset(tmp_path / "data" / "rand")
    loop.train_and_evaluate(tiny_cfg(root, tmp_path / "runs", "train.steps=4", "train.eval_every=2",
                                     "train.log_to=wandb", "train.name=wb"))
    run = tmp_path / "runs" / "wb"
    data = b"".join(p.read_bytes() for p in (run / "wandb").glob("offline-run-*/run-*.wandb"))
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert {r["split"] for r in records} == {"train", "val"}
    for r in records:
        for key in r:
            if key not in ("step", "split") and isinstance(r[key], float):
                assert f"{r['split']}/{key}".encode() in data, key
    assert not (run / event_writers.EVENTS_DIR).exists()  # wandb instead of TensorBoard, not beside it
