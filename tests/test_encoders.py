"""Flax encoders vs transformers' PyTorch models on tiny random checkpoints.

Every checkpoint is written by ``save_pretrained`` into a temporary directory, so the loaders
read exactly the on-disk layout transformers produces. Tests that need torch skip without it;
the error and preprocessing tests run without it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save_file

os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")

from urbannav_jax.encoders import CheckpointError, ImagePreprocess, load_text_encoder, load_vision_encoder
from urbannav_jax.encoders.dinov2 import adaptive_pool_matrix, bicubic_matrix

F32_TOL = 1e-4
PATCH, TRAINED = 14, 56  # a 4x4 trained patch grid, as DINOv2's 37x37 at 518 px
SIZES = [(56, 56), (42, 84), (70, 98)]  # trained; non-square 3x6 (as 350x630 is 25x45 vs 37x37); larger


def _torch():
    return pytest.importorskip("torch")


def _randomize(model, seed: int) -> None:
    """Replace HF's small init by O(1) random values, so a wrong mapping cannot hide."""
    torch = _torch()
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=gen)
            if "norm" in name and name.endswith("weight"):
                p.copy_(1.0 + 0.2 * noise)
            elif "position_embedding" in name:
                p.copy_(noise)  # large, so resampling errors show in the output
            else:
                p.copy_(0.2 * noise)
    model.eval()


def _max_diff(a, b) -> float:
    return float(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)).max())


# ----------------------------------------------------------------------------- checkpoints


def _tiny_tokenizer():
    """A CLIP BPE tokenizer over the byte-level alphabet, its </w> forms and a few merges."""
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers import CLIPTokenizer

    base = sorted(ByteLevel.alphabet())
    merges = ["t h", "th e</w>", "i n", "e r</w>", "a n", "an d</w>", "o n</w>", "r e", "t o</w>", "l e",
              "f t</w>", "le ft</w>", "d o", "o r</w>", "do or</w>"]
    tokens = base + [b + "</w>" for b in base] + ["".join(m.split()) for m in merges]
    tokens += ["<|startoftext|>", "<|endoftext|>"]
    return CLIPTokenizer(vocab={t: i for i, t in enumerate(tokens)}, merges=[tuple(m.split()) for m in merges])


def _clip_text_config(tokenizer, **overrides):
    from transformers import CLIPTextConfig

    kw = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, intermediate_size=64,
              vocab_size=len(tokenizer), projection_dim=24, max_position_embeddings=77,
              bos_token_id=tokenizer.bos_token_id, eos_token_id=tokenizer.eos_token_id,
              pad_token_id=tokenizer.pad_token_id)
    return CLIPTextConfig(**{**kw, **overrides})


@pytest.fixture(scope="module")
def clip_text_ckpt(tmp_path_factory):
    """CLIPTextModelWithProjection (gelu) + its tokenizer in one directory."""
    _torch()
    from transformers import CLIPTextModelWithProjection

    tok = _tiny_tokenizer()
    model = CLIPTextModelWithProjection(_clip_text_config(tok, hidden_act="gelu"))
    _randomize(model, 0)
    path = tmp_path_factory.mktemp("clip_text")
    model.save_pretrained(path)
    tok.save_pretrained(path)
    return path, model, tok


@pytest.fixture(scope="module")
def clip_full_ckpt(tmp_path_factory):
    """A full CLIPModel (quick_gelu), saved in small shards with an index."""
    _torch()
    from transformers import CLIPConfig, CLIPModel

    tok = _tiny_tokenizer()
    vision = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=4, intermediate_size=64,
                  image_size=32, patch_size=16)
    config = CLIPConfig(text_config=_clip_text_config(tok).to_dict(), vision_config=vision, projection_dim=24)
    model = CLIPModel(config)
    _randomize(model, 1)
    path = tmp_path_factory.mktemp("clip_full")
    model.save_pretrained(path, max_shard_size="40KB")
    tok.save_pretrained(path)
    return path, model, tok


def _dinov2_model(registers: bool):
    from transformers import Dinov2Config, Dinov2Model, Dinov2WithRegistersConfig, Dinov2WithRegistersModel

    kw = dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, patch_size=PATCH, image_size=TRAINED)
    if registers:  # the giant model's SwiGLU FFN, with register tokens
        return Dinov2WithRegistersModel(Dinov2WithRegistersConfig(use_swiglu_ffn=True, num_register_tokens=4, **kw))
    return Dinov2Model(Dinov2Config(**kw))


@pytest.fixture(scope="module", params=["dinov2", "dinov2_with_registers_swiglu"])
def dinov2_ckpt(request, tmp_path_factory):
    _torch()
    model = _dinov2_model(registers=request.param != "dinov2")
    _randomize(model, 2)
    path = tmp_path_factory.mktemp(request.param)
    model.save_pretrained(path)
    return path, model


# ----------------------------------------------------------------------------- resampling


@pytest.mark.parametrize("antialias", [False, True])
def test_bicubic_matrix_matches_torch_interpolate(antialias):
    torch = _torch()
    rng = np.random.default_rng(0)
    for n in (4, 37):
        grid = rng.normal(size=(1, 5, n, n)).astype(np.float32)
        for out in ((3, 6), (25, 45), (n + 3, n - 1), (1, 1)):
            ref = torch.nn.functional.interpolate(torch.from_numpy(grid), size=out, mode="bicubic",
                                                  align_corners=False, antialias=antialias)[0].numpy()
            ours = np.einsum("hi,wj,cij->chw", bicubic_matrix(n, out[0], antialias),
                             bicubic_matrix(n, out[1], antialias), grid[0])
            assert _max_diff(ours, ref) < 1e-5, (n, out)


def test_bicubic_matrix_is_identity_at_trained_size_and_preserves_constants():
    for antialias in (False, True):
        np.testing.assert_allclose(bicubic_matrix(9, 9, antialias), np.eye(9), atol=1e-6)
        for n_out in (3, 14):
            np.testing.assert_allclose(bicubic_matrix(9, n_out, antialias).sum(1), 1.0, atol=1e-5)


def test_adaptive_pool_matrix_matches_torch():
    torch = _torch()
    x = np.random.default_rng(1).normal(size=(1, 3, 25, 45)).astype(np.float32)
    ref = torch.nn.functional.adaptive_avg_pool2d(torch.from_numpy(x), (2, 4))[0].numpy()
    ours = np.einsum("ih,jw,chw->cij", adaptive_pool_matrix(25, 2), adaptive_pool_matrix(45, 4), x[0])
    assert _max_diff(ours, ref) < 1e-5


# ----------------------------------------------------------------------------- DINOv2


def _hf_vision(model, pixels_NxHxWx3: np.ndarray, pool_grid):
    """(pooler output, patch tokens average-pooled to pool_grid) from the torch model."""
    torch = _torch()
    with torch.inference_mode():
        out = model(pixel_values=torch.from_numpy(pixels_NxHxWx3.transpose(0, 3, 1, 2)))
    n, h, w, _ = pixels_NxHxWx3.shape
    skip = 1 + getattr(model.config, "num_register_tokens", 0)
    tokens = out.last_hidden_state[:, skip:].reshape(n, h // PATCH, w // PATCH, -1).permute(0, 3, 1, 2)
    grid = torch.nn.functional.adaptive_avg_pool2d(tokens, pool_grid).permute(0, 2, 3, 1)
    return out.pooler_output.numpy(), grid.numpy()


def test_dinov2_matches_hf_at_trained_and_other_sizes(dinov2_ckpt):
    path, model = dinov2_ckpt
    enc = load_vision_encoder(path, pool_grid=(2, 3), batch_size=2)
    assert enc.dim == 32 * 7 and enc.width == 32
    rng = np.random.default_rng(3)
    for size in SIZES:
        pixels = rng.normal(size=(3, *size, 3)).astype(np.float32)  # 3 rows: one padded batch of 2
        ref_cls, ref_grid = _hf_vision(model, pixels, (2, 3))
        ours = enc.encode_pixels(pixels)
        print(f"{path.name} {size[0]}x{size[1]}: cls {_max_diff(ours.cls, ref_cls):.2e}, "
              f"grid {_max_diff(ours.grid, ref_grid):.2e}")
        assert ours.cls.shape == (3, 32) and ours.grid.shape == (3, 2, 3, 32)
        assert _max_diff(ours.cls, ref_cls) <= F32_TOL, size
        assert _max_diff(ours.grid, ref_grid) <= F32_TOL, size


def test_dinov2_encode_frames_preprocesses_like_the_reference(dinov2_ckpt):
    path, model = dinov2_ckpt
    pre = ImagePreprocess(resize=None, crop=(42, 84))
    enc = load_vision_encoder(path, preprocess=pre, batch_size=4)
    frames = np.random.default_rng(4).integers(0, 256, size=(5, 51, 96, 3), dtype=np.uint8)
    crop = frames[:, 4:46, 6:90].astype(np.float32) / 255.0  # centre: round((51-42)/2)=4, (96-84)/2=6
    pixels = (crop - np.array([0.485, 0.456, 0.406], np.float32)) / np.array([0.229, 0.224, 0.225], np.float32)
    ref_cls, _ = _hf_vision(model, pixels, (1, 1))
    out = enc.encode(frames)
    print(f"{path.name} frames 51x96 -> 42x84: {_max_diff(out, ref_cls):.2e}")
    assert out.shape == (5, enc.dim) == (5, 32)
    assert _max_diff(out, ref_cls) <= F32_TOL
    assert enc.encode(frames[:0]).shape == (0, 32)
    assert enc.name.endswith("-cls@c42x84")


def test_dinov2_bfloat16_runs_close_to_float32(dinov2_ckpt):
    path, model = dinov2_ckpt
    pixels = np.random.default_rng(5).normal(size=(2, 42, 84, 3)).astype(np.float32)
    ref_cls, _ = _hf_vision(model, pixels, (1, 1))
    out = load_vision_encoder(path, dtype="bfloat16").encode_pixels(pixels).cls
    assert out.dtype == np.float32 and np.isfinite(out).all()
    assert _max_diff(out, ref_cls) <= 0.05 * np.abs(ref_cls).max()


# ----------------------------------------------------------------------------- CLIP text


@pytest.mark.parametrize("eos_token_id", ["tokenizer", 2])  # 2: configs from before transformers PR #24773
def test_clip_text_matches_hf_on_token_ids(tmp_path, eos_token_id):
    torch = _torch()
    from transformers import CLIPTextModelWithProjection

    tok = _tiny_tokenizer()
    eos = tok.eos_token_id if eos_token_id == "tokenizer" else 2
    model = CLIPTextModelWithProjection(_clip_text_config(tok, eos_token_id=eos, max_position_embeddings=16))
    _randomize(model, 6)
    model.save_pretrained(tmp_path)
    tok.save_pretrained(tmp_path)
    enc = load_text_encoder(tmp_path, batch_size=4)
    assert enc.max_length == 16 and enc.dim == 24

    rng = np.random.default_rng(7)
    ids = rng.integers(3, len(tok) - 2, size=(6, 16))
    for row, end in enumerate((1, 5, 9, 15, 15, 3)):  # end-of-text positions; padding repeats it
        ids[row, end:] = tok.eos_token_id
    ids[:, 0] = tok.bos_token_id
    with torch.inference_mode():
        ref = model(input_ids=torch.from_numpy(ids)).text_embeds.numpy()
    out = enc.encode_ids(ids)
    print(f"clip text ids, eos_token_id={eos}: {_max_diff(out, ref):.2e}")
    assert _max_diff(out, ref) <= F32_TOL


TEXTS = ["Turn left at the red door", "", "walk to the end of the street and then turn left " * 12,
         "Hello,  World!", "stop in front of the door"]


def _hf_text_features(tok, texts, forward):
    torch = _torch()
    batch = tok(texts, padding="max_length", max_length=77, truncation=True, return_tensors="pt")
    with torch.inference_mode():
        return forward(batch).numpy()


def test_clip_text_encodes_strings_like_hf(clip_text_ckpt):
    path, model, tok = clip_text_ckpt
    enc = load_text_encoder(path, batch_size=2)  # 5 strings: two full batches and a padded one
    ref = _hf_text_features(tok, TEXTS, lambda b: model(**b).text_embeds)
    out = enc.encode(TEXTS)
    print(f"clip text strings (CLIPTextModelWithProjection): {_max_diff(out, ref):.2e}")
    assert out.shape == (5, 24) and out.dtype == np.float32
    assert _max_diff(out, ref) <= F32_TOL
    assert enc.tokenize(TEXTS[2:3]).shape == (1, 77)  # truncated
    assert enc.encode([]).shape == (0, 24)
    assert enc.name == f"{path.name}/clip-text"
    with pytest.raises(TypeError, match="sequence of strings"):
        enc.encode("a single string")


def test_clip_text_from_sharded_full_clip_checkpoint(clip_full_ckpt):
    path, model, tok = clip_full_ckpt
    assert (path / "model.safetensors.index.json").is_file()
    enc = load_text_encoder(path)
    ref = _hf_text_features(tok, TEXTS, lambda b: model.get_text_features(**b).pooler_output)
    out = enc.encode(TEXTS)
    print(f"clip text strings (CLIPModel, sharded): {_max_diff(out, ref):.2e}")
    assert _max_diff(out, ref) <= F32_TOL


def test_clip_text_bfloat16_runs_close_to_float32(clip_text_ckpt):
    path, model, tok = clip_text_ckpt
    ref = _hf_text_features(tok, TEXTS, lambda b: model(**b).text_embeds)
    out = load_text_encoder(path, dtype="bfloat16").encode(TEXTS)
    assert out.dtype == np.float32 and np.isfinite(out).all()
    assert _max_diff(out, ref) <= 0.05 * np.abs(ref).max()


def test_clip_text_without_tokenizer_files_is_an_error(clip_text_ckpt, tmp_path):
    path, _, _ = clip_text_ckpt
    for name in ("config.json", "model.safetensors"):
        shutil.copy(path / name, tmp_path / name)
    with pytest.raises(CheckpointError, match="tokenizer"):
        load_text_encoder(tmp_path)


# ----------------------------------------------------------------------------- errors (no torch)

DINO_CONFIG = {"model_type": "dinov2", "hidden_size": 8, "num_hidden_layers": 1, "num_attention_heads": 2,
               "patch_size": 2, "image_size": 4}


def _write_checkpoint(path: Path, config: dict | None, tensors: dict[str, np.ndarray] | None) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    if config is not None:
        (path / "config.json").write_text(json.dumps(config))
    if tensors is not None:
        save_file(tensors, str(path / "model.safetensors"))
    return path


def test_bad_checkpoint_directories_give_errors_naming_file_and_field(tmp_path):
    conv = np.zeros((8, 3, 2, 2), np.float32)
    cases = [
        (tmp_path / "absent", r"not a directory"),
        (_write_checkpoint(tmp_path / "no_config", None, {"x": conv}), r"config\.json: missing"),
        (_write_checkpoint(tmp_path / "wrong_type", {**DINO_CONFIG, "model_type": "vit"}, {"x": conv}),
         r"config\.json: model_type is 'vit', expected one of \['dinov2', 'dinov2_with_registers'\]"),
        (_write_checkpoint(tmp_path / "no_weights", DINO_CONFIG, None), r"no model\.safetensors"),
        (_write_checkpoint(tmp_path / "missing_key", DINO_CONFIG, {"embeddings.cls_token": np.zeros((1, 1, 8))}),
         r"weight 'embeddings\.patch_embeddings\.projection\.weight' not found in model\.safetensors"),
        (_write_checkpoint(tmp_path / "wrong_shape", DINO_CONFIG,
                           {"embeddings.patch_embeddings.projection.weight": np.zeros((8, 3, 3, 3), np.float32)}),
         r"model\.safetensors: weight 'embeddings\.patch_embeddings\.projection\.weight' has shape \(8, 3, 3, 3\), "
         r"expected \(8, 3, 2, 2\)"),
        (_write_checkpoint(tmp_path / "bad_act", {**DINO_CONFIG, "hidden_act": "mish"}, {"x": conv}),
         r"config\.json: field 'hidden_act' must be one of"),
    ]
    (tmp_path / "no_weights" / "pytorch_model.bin").write_bytes(b"")
    for path, message in cases:
        with pytest.raises(CheckpointError, match=message):
            load_vision_encoder(path)
    (tmp_path / "bad_json").mkdir()
    (tmp_path / "bad_json" / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match=r"config\.json: not valid JSON"):
        load_text_encoder(tmp_path / "bad_json")


def test_shard_index_naming_a_missing_shard_is_an_error(tmp_path):
    path = _write_checkpoint(tmp_path, DINO_CONFIG, None)
    index = {"metadata": {}, "weight_map": {"embeddings.cls_token": "model-00001-of-00002.safetensors"}}
    (path / "model.safetensors.index.json").write_text(json.dumps(index))
    with pytest.raises(CheckpointError, match=r"lists shard model-00001-of-00002\.safetensors, which is missing"):
        load_vision_encoder(path)


def test_clip_text_model_without_projection_is_an_error(tmp_path):
    config = {"model_type": "clip_text_model", "hidden_size": 8, "num_hidden_layers": 1, "num_attention_heads": 2,
              "intermediate_size": 16, "vocab_size": 10, "projection_dim": 4}
    path = _write_checkpoint(tmp_path, config, {"final_layer_norm.weight": np.ones(8, np.float32)})
    with pytest.raises(CheckpointError, match=r"'text_projection\.weight' not found.*CLIPTextModel checkpoint"):
        load_text_encoder(path)


def test_unknown_dtype_is_an_error(tmp_path):
    path = _write_checkpoint(tmp_path, DINO_CONFIG, {"x": np.zeros(1, np.float32)})
    with pytest.raises(ValueError, match="dtype must be one of"):
        load_vision_encoder(path, dtype="float16")


# ----------------------------------------------------------------------------- preprocessing


def test_preprocess_resizes_then_centre_crops_and_normalises():
    pre = ImagePreprocess()  # authors: Resize([360, 640]) then center_crop([350, 630])
    frames = np.random.default_rng(8).integers(0, 256, size=(2, 720, 1280, 3), dtype=np.uint8)
    out = pre.geometry(frames)
    assert out.shape == (2, 350, 630, 3) and out.dtype == np.uint8
    native = np.random.default_rng(9).integers(0, 256, size=(1, 360, 640, 3), dtype=np.uint8)
    np.testing.assert_array_equal(pre.geometry(native), native[:, 5:355, 5:635])  # no resize at 360x640
    assert pre.tag == "r360x640-c350x630"
    x = np.asarray(pre.normalize(np.array([[0, 255, 128]], np.uint8)))
    np.testing.assert_allclose(x, [[(0 - 0.485) / 0.229, (1 - 0.456) / 0.224, (128 / 255 - 0.406) / 0.225]],
                               rtol=1e-6)


def test_preprocess_rejects_bad_frames_and_sizes():
    with pytest.raises(ValueError, match="smaller than the crop"):
        ImagePreprocess(resize=None).geometry(np.zeros((1, 224, 224, 3), np.uint8))
    with pytest.raises(ValueError, match=r"uint8 RGB of shape \(N, H, W, 3\)"):
        ImagePreprocess().geometry(np.zeros((1, 360, 640, 3), np.float32))
    with pytest.raises(ValueError, match="larger than resize"):
        ImagePreprocess(resize=(100, 100), crop=(120, 100))
