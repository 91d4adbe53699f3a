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
        cli.main(["plot", str(tmp_path / "a"), str(tmp_path / "b")])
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
