"""train.log_to: TensorBoard event files beside metrics.jsonl, read back record by record."""

from __future__ import annotations

import json

import pytest
from event_files import read_scalars
from random_store import make_dataset

from urbannav_jax.training import event_writers, loop

pytest.importorskip("tensorboardX")


def test_the_writer_turns_each_record_into_scalars_under_its_split(tmp_path):
    writer = event_writers.TensorBoardWriter(tmp_path)
    writer.write({"step": 100, "split": "train", "loss": 0.5, "lr": 1e-4, "note": "x", "nan": float("nan")})
    writer.write({"step": 100, "split": "val", "AOE": 12.5})
    writer.write({"split": "train", "loss": 1.0})  # no step: not a point on a curve
    writer.close()
    scalars = read_scalars(tmp_path)
    assert scalars == {"train/loss": {100: 0.5}, "train/lr": {100: pytest.approx(1e-4)}, "val/AOE": {100: 12.5}}


def test_explicit_tensorboard_without_the_package_is_an_error_and_auto_falls_back(monkeypatch, tmp_path):
    monkeypatch.setattr(event_writers, "tensorboard_available", lambda: False)
    with pytest.raises(event_writers.LogToError, match="train.log_to=tensorboard: tensorboardX is not installed"):
        event_writers.open_event_writers("tensorboard", tmp_path)
    assert event_writers.open_event_writers("auto", tmp_path) == []
    assert event_writers.open_event_writers("jsonl", tmp_path) == []
    assert not (tmp_path / event_writers.EVENTS_DIR).exists()


@pytest.mark.slow
def test_training_writes_every_logged_record_as_tensorboard_scalars(tmp_path):
    from test_training import tiny_cfg

    root = make_dataset(tmp_path / "data" / "rand")
    loop.train_and_evaluate(tiny_cfg(root, tmp_path / "runs", "train.steps=6", "train.eval_every=3",
                                     "train.log_to=tensorboard", "train.name=tb"))
    run = tmp_path / "runs" / "tb"
    records = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    scalars = read_scalars(run / event_writers.EVENTS_DIR)
    for r in records:
        for key, value in r.items():
            if key not in ("step", "split") and isinstance(value, float):
                assert scalars[f"{r['split']}/{key}"][r["step"]] == pytest.approx(value, rel=1e-6), (r["split"], key)
    assert sorted(scalars["train/loss"]) == [2, 4, 6]
    assert sorted(scalars["val/AOE"]) == [3, 6]


def test_two_writers_opened_in_the_same_second_keep_both_files(tmp_path):
    # tensorboardX names a file by the second it opened in: a sweep member's training writer and
    # its scoring writer used to share one file, the second truncating the first
    first = event_writers.TensorBoardWriter(tmp_path)
    first.write({"step": 2, "split": "train", "loss": 0.5})
    first.close()
    second = event_writers.TensorBoardWriter(tmp_path)
    second.write({"step": 2, "split": "val", "AOE": 9.0})
    second.close()
    scalars = read_scalars(tmp_path)
    assert scalars["train/loss"] == {2: 0.5} and scalars["val/AOE"] == {2: 9.0}
