"""urbannav plot: the curves PNG read back, panel by panel and run by run."""

from __future__ import annotations

import json

import numpy as np
import pytest

from urbannav_jax import cli, plot

pytest.importorskip("matplotlib")

# matplotlib's first two line colours (tab:blue, tab:orange), one per run
RUN_COLOURS = ((0.122, 0.467, 0.706), (1.0, 0.498, 0.055))


def write_run(path, seed: int, steps: int = 60) -> None:
    rng = np.random.default_rng(seed)
    path.mkdir(parents=True)
    lines = []
    for step in range(10, steps + 1, 10):
        lines.append({"step": step, "split": "train", "loss": float(2.0 / step + rng.uniform(0, 0.01)),
                      "lr": 1e-4 * (1 + seed) * min(1.0, step / 30), "samples_per_s": 900.0})
        if step % 20 == 0:
            lines.append({"step": step, "split": "val", "AOE": float(30 - step / 4 + seed),
                          "ADE": 1.0 - step / 200 + seed / 10})
    text = "\n".join(json.dumps(r) for r in lines) + '\n{"step": 70, "split": "tr'  # and a torn last line
    (path / "metrics.jsonl").write_text(text)


def test_two_runs_overlaid_in_four_panels(tmp_path, capsys):
    import matplotlib.image

    write_run(tmp_path / "a", 0)
    write_run(tmp_path / "b", 1)
    with pytest.raises(SystemExit) as e:
        cli.main(["plot", str(tmp_path / "a"), str(tmp_path / "b"), "--no-predictions"])
    assert e.value.code == 0
    out = tmp_path / "a" / "plots" / plot.CURVES_FILE
    assert capsys.readouterr().out.strip() == str(out)
    img = matplotlib.image.imread(out)[..., :3]
    assert img.shape == (700, 1000, 3) and img.std() > 0.05
    h, w = img.shape[0] // 2, img.shape[1] // 2
    for r in range(2):
        for c in range(2):
            panel = img[r * h:(r + 1) * h, c * w:(c + 1) * w]
            for colour in RUN_COLOURS:  # each panel holds a line of each run, not just its legend swatch
                near = np.all(np.abs(panel - np.asarray(colour)) < 0.08, axis=-1)
                assert near.sum() > 300, (r, c, colour, int(near.sum()))


def test_a_folder_without_metrics_is_one_line_and_writes_nothing(tmp_path, capsys):
    write_run(tmp_path / "a", 0)
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit) as e:
        cli.main(["plot", str(tmp_path / "a"), str(tmp_path / "empty")])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.count("\n") == 0
    assert err.startswith("error: ") and "empty/metrics.jsonl: no such file" in err
    assert not (tmp_path / "a" / "plots").exists()


# matplotlib's tab:green (the true waypoints) and tab:red (the predicted ones)
TRUE, PREDICTED = (0.173, 0.627, 0.173), (0.839, 0.153, 0.157)


def test_a_finished_run_gets_a_grid_of_test_windows_seen_and_unseen(tmp_path, capsys):
    import matplotlib.image
    from export_runs import make_run_dir
    from random_store import make_dataset

    make_dataset(tmp_path / "data" / "store", d_v=24, d_t=16)  # make_run_dir's feature widths
    run = make_run_dir(tmp_path / "run", data_root=tmp_path / "data", dataset="store")
    (run.path / "metrics.jsonl").write_text(json.dumps({"step": 10, "split": "train", "loss": 1.0, "lr": 1e-4}))
    write_run(tmp_path / "unfinished", 0)
    with pytest.raises(SystemExit) as e:
        cli.main(["plot", str(run.path), str(tmp_path / "unfinished"), "--out", str(tmp_path / "pngs")])
    assert e.value.code == 0
    lines = capsys.readouterr().out.strip().splitlines()
    png = tmp_path / "pngs" / "run" / plot.PREDICTIONS_FILE
    assert lines == [str(tmp_path / "pngs" / plot.CURVES_FILE), str(png),
                     f"{tmp_path / 'unfinished'}: no final params yet (the run has not finished): curves only"]
    img = matplotlib.image.imread(png)[..., :3]
    rows, cols = 2, plot.WINDOWS_PER_SPLIT  # test_seen and test_unseen, six windows each
    assert img.shape == (290 * rows, 260 * cols, 3) and img.std() > 0.05
    h, w = img.shape[0] // rows, img.shape[1] // cols
    for r in range(rows):
        for c in range(cols):
            panel = img[r * h:(r + 1) * h, c * w:(c + 1) * w]
            for colour in (TRUE, PREDICTED):  # every window draws both paths
                near = np.all(np.abs(panel - np.asarray(colour)) < 0.08, axis=-1)
                assert near.sum() > 20, (r, c, colour, int(near.sum()))
    # the windows are a seeded draw: the same seed draws the same picture, another seed others
    again = plot.plot_predictions(run.path, tmp_path / "again.png")
    other = plot.plot_predictions(run.path, tmp_path / "other.png", seed=1)
    assert again.read_bytes() == png.read_bytes() != other.read_bytes()


def test_a_finished_run_whose_data_moved_is_one_line_and_writes_nothing(tmp_path, capsys):
    from export_runs import make_run_dir

    run = make_run_dir(tmp_path / "run", data_root=tmp_path / "gone", dataset="store")
    (run.path / "metrics.jsonl").write_text(json.dumps({"step": 10, "split": "train", "loss": 1.0, "lr": 1e-4}))
    with pytest.raises(SystemExit) as e:
        cli.main(["plot", str(run.path)])
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.count("\n") == 0 and "pass --no-predictions" in err, err
    assert not (run.path / "plots").exists()
