"""``urbannav summary``: parameter counts by module, feature widths from manifest / synth / official."""

from __future__ import annotations

import json
from pathlib import Path

import jax
import pytest

from urbannav_jax import cli
from urbannav_jax import config as config_lib
from urbannav_jax.models import summary

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_official_config_uses_the_official_widths_and_lists_modules():
    cfg = config_lib.load_config(CONFIGS / "official.yaml")
    text, total = summary.summarize(cfg, max_depth=2)
    assert total == 66_970_145  # the film model at official dims (docs/configuration.md's table)
    assert "official widths" in text and "D_v 1024, D_t 512" in text
    lines = text.splitlines()
    assert any(line.split()[:2] == ["encoder", "50,384,896"] for line in lines)
    assert any(line.split()[:2] == ["encoder/layer_3", "12,596,224"] for line in lines)
    assert any(line.startswith("total (trainable)") and line.endswith("66,970,145") for line in lines)
    assert not any("layer_3/self_attn" in line for line in lines)  # depth 2 stops there


def test_rows_sum_to_the_total_at_every_depth():
    cfg = config_lib.load_config(CONFIGS / "authors.yaml")
    widths = summary.feature_widths(cfg)
    variables = summary.variable_shapes(cfg, widths)
    assert all(isinstance(x, jax.ShapeDtypeStruct) for x in jax.tree.leaves(variables))  # nothing allocated
    for depth in (1, 3):
        rows = summary.module_rows(variables["params"], depth)
        assert sum(r.params for r in rows if r.depth == 0) == 84_226_833
        assert max(r.depth for r in rows) == depth - 1
    assert any(r.path == "obsgoal_encoder/block_7/conv2" for r in summary.module_rows(variables["params"], 3))


def test_widths_come_from_the_store_manifest_then_synth(tmp_path):
    store = tmp_path / "mine" / "train"
    store.mkdir(parents=True)
    (store / "manifest.json").write_text(json.dumps({"d_v": 64, "d_t": 32}))
    cfg = config_lib.load_config(None, [f"data.root={tmp_path}", "data.dataset=mine", "model.attn_dim=64",
                                        "model.num_heads=4"])
    w = summary.feature_widths(cfg)
    assert (w.d_v, w.d_t) == (64, 32) and "manifest" in w.source
    text, _ = summary.summarize(cfg)
    assert "D_v 64, D_t 32" in text

    synth = config_lib.load_config(None, [f"data.root={tmp_path}", "data.dataset=urbannav_synth", "synth.d_v=96"])
    w = summary.feature_widths(synth)
    assert (w.d_v, w.d_t) == (96, synth.synth.d_t) and "synth.d_v" in w.source

    (store / "manifest.json").write_text("{}")
    with pytest.raises(config_lib.ConfigError, match="manifest.json: expected a feature store manifest"):
        summary.feature_widths(cfg)


def test_summary_command(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["summary", "--config", str(CONFIGS / "official.yaml"), "model.fusion=mlp",
                  "model.orientation_head=false", "--depth", "1"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "model.fusion=mlp" in out and out.rstrip().splitlines()[-2].endswith("63,245,329")
