import dataclasses
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from urbannav_jax import config as config_lib

ROOT = Path(__file__).resolve().parent.parent


def test_defaults_are_the_authors_values():
    cfg = config_lib.Config()
    assert (cfg.optim.lr, cfg.optim.weight_decay, cfg.train.batch_size) == (1e-4, 1e-2, 16)
    assert (cfg.loss.w_reg, cfg.loss.w_ori, cfg.loss.w_arr, cfg.loss.w_hall) == (1.0, 5.0, 1.0, 0.1)
    assert (cfg.sampler.context, cfg.sampler.pred, cfg.sampler.arrived_prob) == (8, 8, 0.3)
    assert (cfg.model.attn_dim, cfg.model.num_layers, cfg.model.num_heads) == (1024, 4, 8)


def test_yaml_then_overrides(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("model:\n  attn_dim: 64\ntrain:\n  steps: 5\n")
    cfg = config_lib.load_config(path, ["train.steps=7", "model.decoder_dims=16,8", "optim.lr=3e-4",
                                        "data.eval_splits=[test_unseen]"])
    assert cfg.model.attn_dim == 64 and cfg.train.steps == 7
    assert cfg.model.decoder_dims == (16, 8)
    assert cfg.optim.lr == pytest.approx(3e-4) and isinstance(cfg.optim.lr, float)
    assert cfg.data.eval_splits == ("test_unseen",)


def test_int_is_accepted_for_float_but_not_the_reverse():
    assert config_lib.load_config(None, ["optim.lr=1"]).optim.lr == 1.0
    with pytest.raises(config_lib.ConfigError, match="train.steps: expected int, got 1.5"):
        config_lib.load_config(None, ["train.steps=1.5"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("model.atn_dim=3", "unknown key 'model.atn_dim' \\(did you mean 'attn_dim'\\?\\)"),
        ("modle.attn_dim=3", "unknown key 'modle' \\(did you mean 'model'\\?\\)"),
        ("model.fusion=foo", "model.fusion: expected 'film' \\| .*'mlp' \\| 'cross_attention'"),
        ("model.film=maybe", "model.film: expected bool"),
        ("train.steps", "expected key=value"),
    ],
)
def test_bad_overrides_are_clear_errors(override, message):
    with pytest.raises(config_lib.ConfigError, match=message):
        config_lib.load_config(None, [override])


def test_bad_file_names_the_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("model:\n  attn_dimm: 3\n")
    with pytest.raises(config_lib.ConfigError, match=f"{path}: unknown key 'model.attn_dimm'"):
        config_lib.load_config(path)
    with pytest.raises(config_lib.ConfigError, match="does not exist"):
        config_lib.load_config(tmp_path / "missing.yaml")


def test_shipped_configs_load_and_round_trip(tmp_path):
    names = sorted(p.name for p in (ROOT / "configs").glob("*.yaml"))
    assert {"small.yaml", "official.yaml", "grounded.yaml", "grounded_closed_loop.yaml"} <= set(names)
    for name in names:
        cfg = config_lib.load_config(ROOT / "configs" / name)
        dumped = tmp_path / name
        dumped.write_text(config_lib.dump_yaml(cfg))
        assert config_lib.load_config(dumped) == cfg


def test_the_closed_loop_recipe_is_grounded_with_its_documented_changes():
    """The reference doc measures configs/grounded.yaml with these overrides; the recipe file must
    stay that and nothing else (but its run name)."""
    recipe = config_lib.load_config(ROOT / "configs" / "grounded_closed_loop.yaml")
    grounded = config_lib.load_config(ROOT / "configs" / "grounded.yaml", [
        "model.film_context=true", "sampler.context=12", "model.waypoint_modes=3", "train.steps=8000",
        "train.eval_every=4000", f"train.name={recipe.train.name}"])
    assert recipe == grounded


def test_help_lists_every_key_without_importing_jax():
    out = subprocess.run(
        [sys.executable, "-c",
         "import sys; from urbannav_jax.cli import train_main; train_main(['--help']); "
         "print('HEAVY', sorted(m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'optax')))"],
        capture_output=True, text=True, cwd=ROOT, check=True,
    ).stdout
    for key, _, _ in config_lib.flat_items(config_lib.Config()):
        assert f"  {key} " in out
    assert "HEAVY []" in out


def test_the_baselines_sizes_have_a_section_and_their_old_keys_still_load(tmp_path):
    """``model.baseline.*`` holds what only the baselines read; a config or run directory written
    with the old flat keys (``model.baseline_dim`` ...) loads to the same config."""
    new = config_lib.load_config(None, ["model.policy=nomad_clip", "model.baseline.dim=64",
                                        "model.baseline.unet_dims=16,32"])
    old = config_lib.load_config(None, ["model.policy=nomad_clip", "model.baseline_dim=64", "model.unet_dims=16,32"])
    assert new == old and new.model.baseline.dim == 64 and new.model.baseline.unet_dims == (16, 32)
    saved = config_lib.to_dict(new)
    moved = saved["model"].pop("baseline")
    saved["model"].update({"baseline_dim": moved["dim"], "unet_dims": moved["unet_dims"], "lelan_blocks": 3})
    run_yaml = tmp_path / "config.yaml"
    run_yaml.write_text(yaml.safe_dump(saved))
    restored = config_lib.load_config(run_yaml)
    assert restored.model.baseline == dataclasses.replace(new.model.baseline, lelan_blocks=3)
    assert "model.baseline.dim" in {k for k, _, _ in config_lib.flat_items(restored)}
    both = tmp_path / "both.yaml"
    both.write_text("model:\n  baseline_dim: 64\n  baseline:\n    dim: 32\n")
    with pytest.raises(config_lib.ConfigError, match="both.yaml: model.baseline_dim is the old name of model.baseline"):
        config_lib.load_config(both)
