"""``urbannav import-torch``: the authors' PyTorch checkpoints (film, mlp, cross_attention), re-created
in torch at small widths, become run directories whose model computes what theirs computes."""

from __future__ import annotations

import dataclasses
import functools
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

try:  # the parity tests need torch; without it each one is skipped (and counted) on its own
    import authors_torch_models as authors
    import torch
except ModuleNotFoundError as e:
    if e.name != "torch":
        raise
    torch = authors = None
pytestmark = pytest.mark.skipif(torch is None, reason="could not import 'torch': parity test")

from urbannav_jax import config as config_lib  # noqa: E402
from urbannav_jax.interop import torch_import  # noqa: E402
from urbannav_jax.models import policy, summary  # noqa: E402
from urbannav_jax.run_files import RunDir  # noqa: E402

A, D_T, LAYERS, HEADS, FF, C, P, DEC = 32, 24, 2, 2, 2, 8, 8, (64, 32)
IMAGE, BLOCKS, CHANNELS, WIDTHS = 48, 2, 16, (16, 32)  # 48 px -> 6x6 blocks -> 2x2 x 32 = 128 features


def build(fusion: str) -> torch.nn.Module:
    torch.manual_seed(0)
    common = (A, D_T, A, LAYERS, HEADS, FF, C, P)  # D_v == attn_dim, as the authors' film requires
    if fusion == "film_image":
        model = authors.AuthorsFiLM(*common, dec_dims=DEC, blocks=BLOCKS, channels=CHANNELS, widths=WIDTHS,
                                    film_feat=WIDTHS[-1] * 2 * 2)
    elif fusion == "mlp":
        model = authors.AuthorsMLP(*common, dec_dims=DEC)
    else:
        model = authors.AuthorsCrossAttention(*common, dec_dims=DEC)
    with torch.no_grad():  # non-trivial norms, biases and running statistics
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
        for name, b in model.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(0.3 * torch.randn_like(b))
            elif name.endswith("running_var"):
                b.copy_(torch.rand_like(b) + 0.5)
    return model.eval()


def inputs(seed: int = 0, b: int = 4):
    r = np.random.default_rng(seed)
    obs = r.normal(size=(b, C, A)).astype(np.float16)  # the store's dtype, exact in float32
    text = r.normal(size=(b, D_T)).astype(np.float16)
    past = np.cumsum(r.normal(size=(b, C, 2)), axis=1).astype(np.float32)
    image = r.integers(0, 256, (b, IMAGE, IMAGE, 3), dtype=np.uint8)
    return obs, text, past, image


def torch_outputs(model, obs, text, past, image):
    pixels = torch.tensor(image).permute(0, 3, 1, 2).float() / 255.0
    mean, std = torch.tensor([0.485, 0.456, 0.406]), torch.tensor([0.229, 0.224, 0.225])
    pixels = (pixels - mean[:, None, None]) / std[:, None, None]
    with torch.no_grad():
        wp, arr, feats = model(torch.tensor(text.astype(np.float32)), torch.tensor(obs.astype(np.float32)), pixels,
                               torch.tensor(past))
    return wp.numpy(), arr[:, 0].numpy(), feats.numpy()


def base_config(*extra: str) -> config_lib.Config:
    return config_lib.load_config(None, [f"model.num_heads={HEADS}", f"model.image_size={IMAGE}", *extra])


@pytest.mark.parametrize("fusion", ["film_image", "mlp", "cross_attention"])
def test_imported_checkpoint_reproduces_the_authors_outputs(tmp_path, fusion):
    model = build(fusion)
    ckpt = tmp_path / "last.pth"
    sd = model.state_dict()
    if fusion == "mlp":  # also the wrapped, DDP-prefixed form
        sd = {"model": {f"module.{k}": v for k, v in sd.items()}}
    torch.save(sd, ckpt)
    cfg, changed = torch_import.import_checkpoint(ckpt, base_config(), tmp_path / "run")
    assert f"model.fusion={fusion!r}" in changed and "model.orientation_head=False" in changed
    run = RunDir(tmp_path / "run")
    assert run.config == cfg and cfg.model.fusion == fusion and not cfg.model.orientation_head
    variables = run.load_variables()
    obs, text, past, image = inputs()
    forward = jax.jit(functools.partial(policy.forward, cfg=cfg.model, train=False))  # one compile, not one per op
    ours = forward(variables, obs, text, past, image=image)
    wp, arr, feats = torch_outputs(model, obs, text, past, image)
    np.testing.assert_allclose(ours.waypoints, wp, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(ours.arrival_logit, arr, rtol=1e-4, atol=1e-4)
    if fusion != "cross_attention":  # their slice there yields C-1 tokens for P targets
        np.testing.assert_allclose(ours.features, feats, rtol=1e-4, atol=1e-4)
    assert policy.count_params(variables["params"]) == authors.used_parameter_count(model)


def test_cross_attention_layers_are_not_chained_in_the_authors_loop(tmp_path):
    model = build("cross_attention")
    torch.save(model.state_dict(), tmp_path / "ca.pth")
    cfg, _ = torch_import.import_checkpoint(tmp_path / "ca.pth", base_config(), tmp_path / "run")
    assert cfg.model.cross_attention_chained is False and cfg.model.pose_token
    variables = RunDir(tmp_path / "run").load_variables()
    obs, text, past, _ = inputs()
    theirs = policy.forward(variables, obs, text, past, cfg.model, train=False)
    chained = dataclasses.replace(cfg.model, cross_attention_chained=True)
    other = policy.forward(variables, obs, text, past, chained, train=False)
    assert np.abs(np.asarray(theirs.waypoints - other.waypoints)).max() > 1e-5


def _saved(tmp_path, edit) -> str:
    sd = build("film_image").state_dict()
    edit(sd)
    torch.save(sd, tmp_path / "bad.pth")
    return str(tmp_path / "bad.pth")


def test_unknown_missing_and_mis_shaped_keys_are_named(tmp_path):
    out = tmp_path / "run"
    with pytest.raises(torch_import.TorchImportError, match=r"'obsgoal_encoder\.extra\.weight' is not part"):
        torch_import.import_checkpoint(_saved(tmp_path, lambda sd: sd.update({"obsgoal_encoder.extra.weight":
                                                                             torch.zeros(2)})), base_config(), out)
    with pytest.raises(torch_import.TorchImportError, match=r"block_1/norm2"):
        torch_import.import_checkpoint(_saved(tmp_path, lambda sd: sd.pop("obsgoal_encoder.residual_blocks.1."
                                                                          "norm2.bias")), base_config(), out)
    with pytest.raises(torch_import.TorchImportError, match=r"'obsgoal_compress\.weight': shape \(32, 128\)"):
        torch_import.import_checkpoint(_saved(tmp_path, lambda sd: None), base_config("model.image_size=32"), out)
    with pytest.raises(torch_import.TorchImportError, match=r"sampler\.context"):
        torch_import.import_checkpoint(_saved(tmp_path, lambda sd: None), base_config("sampler.context=6"), out)
    with pytest.raises(torch_import.TorchImportError, match="none of the authors' models"):
        torch_import.import_checkpoint(_saved(tmp_path, lambda sd: [sd.pop(k) for k in list(sd)
                                                                    if not k.startswith("mlp_decoder")]),
                                       base_config(), out)
    (tmp_path / "junk.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(torch_import.TorchImportError, match="junk.pth: not a PyTorch checkpoint"):
        torch_import.import_checkpoint(tmp_path / "junk.pth", base_config(), out)
    assert not out.exists()  # nothing written on failure


@pytest.mark.parametrize("existing", ["another model's unfinished run", "an imported run", "a file"])
def test_an_out_that_holds_anything_is_refused_and_left_as_it_was(tmp_path, existing):
    out = tmp_path / "run"
    if existing == "a file":
        out.write_text("notes")
    else:
        out.mkdir()
        (out / "config.yaml").write_text("model:\n  fusion: mlp\n")
        if existing == "an imported run":
            (out / "params.safetensors").write_bytes(b"weights")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    ckpt = tmp_path / "film.pth"
    torch.save(build("film_image").state_dict(), ckpt)
    before[ckpt] = ckpt.read_bytes()
    with pytest.raises(torch_import.TorchImportError, match=r"--out .*run: (already holds|is a file)") as e:
        torch_import.import_checkpoint(ckpt, base_config(), out)
    assert "\n" not in str(e.value)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["run", "film.pth"])  # no staging left


def test_missing_torch_is_one_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "torch", None)
    with pytest.raises(torch_import.TorchImportError, match="needs PyTorch"):
        torch_import.load_state_dict(tmp_path / "x.pth")


def test_authors_parameter_count_equals_the_summary_of_configs_authors():
    """The torch re-creation at the authors' dims, minus what their forward never reads
    (vision_compress, coord_compress, the sa_layer template), is configs/authors.yaml's total."""
    cfg = config_lib.load_config(Path(__file__).resolve().parents[1] / "configs" / "authors.yaml")
    with torch.device("meta"):  # shapes only
        model = authors.AuthorsFiLM(1024, 512, 1024, 4, 8, 4, 8, 8)
    _, total = summary.summarize(cfg)
    assert total == authors.used_parameter_count(model) == 84_226_833
    assert sum(p.numel() for p in model.parameters()) - total == 1_049_600 + 214_016 + 12_596_224


def test_import_torch_command(tmp_path, capsys):
    from urbannav_jax import cli

    torch.save(build("mlp").state_dict(), tmp_path / "last.pth")
    (tmp_path / "cfg.yaml").write_text(f"model:\n  num_heads: {HEADS}\n")
    with pytest.raises(SystemExit) as e:
        cli.main(["import-torch", str(tmp_path / "last.pth"), "--config", str(tmp_path / "cfg.yaml"),
                  "--out", str(tmp_path / "run")])
    assert e.value.code == 0
    assert "imported the authors' mlp model" in capsys.readouterr().out
    assert (tmp_path / "run" / "params.safetensors").is_file()
    with pytest.raises(SystemExit) as e:  # the run directory already holds params
        cli.main(["import-torch", str(tmp_path / "last.pth"), "--config", str(tmp_path / "cfg.yaml"),
                  "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and err.endswith("choose a new --out") and "\n" not in err
