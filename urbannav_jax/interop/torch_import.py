"""``urbannav import-torch CKPT --config FILE --out RUN_DIR``: an authors' PyTorch checkpoint
-> a run directory (``config.yaml`` + ``params.safetensors``) that evaluation and
``urbannav tables`` read like any trained run.

Their trainer saves ``model.module.state_dict()`` (train.py); a dict wrapped as
``{"model": ...}`` / ``{"state_dict": ...}`` and DDP's ``module.`` prefixes are accepted too.
The variant comes from the keys: their ``film`` (UrbanNavFiLM, which reads pixels) becomes
``film_image``, ``mlp`` and ``cross_attention`` keep their names.

The checkpoint fixes the model's shape-bearing keys (attn_dim, layers, widths, decoder, the
CNN's widths) and the switches that make this model compute theirs: no orientation head,
BatchNorm fusion, their token layout (the pose token for cross_attention; none for film) and
their cross-attention loop (``cross_attention_chained=False``). ``model.num_heads``,
``model.image_size`` and everything outside ``model`` come from ``--config``. Every overridden
key is printed. Weights: Linear (out, in) -> kernel (in, out); Conv2d (O, I, kh, kw) -> (kh, kw,
I, O); BatchNorm running mean/var -> ``batch_stats``. Keys their forward never reads
(vision_compress / coord_compress in film, the sa_layer template, buffers, batch counters)
are skipped; any other unknown, missing or mis-shaped key is an error that names it.

torch is optional: it is imported only here, only to read the file.
"""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from urbannav_jax import atomic
from urbannav_jax import config as config_lib
from urbannav_jax.errors import ArgumentParser, UserError

WRAPPER_KEYS = ("model", "state_dict", "model_state_dict")
UNUSED_ALWAYS = (re.compile(r"^sa_layer\."), re.compile(r"\.num_batches_tracked$"),
                 re.compile(r"^positional_encoding\.pos_enc$"), re.compile(r"^coord_embedding\.freq_bands$"))
UNUSED_IN_FILM = (re.compile(r"^vision_compress\."), re.compile(r"^coord_compress\."))


class TorchImportError(UserError, ValueError):
    """The checkpoint cannot become this project's model (named key, expected vs found)."""


# ----------------------------------------------------------------------------- reading


def load_state_dict(path: Path) -> dict[str, np.ndarray]:
    """The checkpoint's tensors as float32 NumPy arrays, keys without DDP prefixes."""
    try:
        import torch
    except ImportError:
        raise TorchImportError("import-torch needs PyTorch to read the checkpoint: pip install torch") from None
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(2, "No such file or directory", str(path))
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as e:  # pickle / zip errors name neither the file nor what was expected
        raise TorchImportError(f"{path}: not a PyTorch checkpoint torch.load can read ({type(e).__name__}: "
                               f"{e})") from None
    for key in WRAPPER_KEYS:
        if isinstance(obj, dict) and key in obj and isinstance(obj[key], dict):
            obj = obj[key]
            break
    if not isinstance(obj, dict) or not obj:
        raise TorchImportError(f"{path}: expected a state_dict (a dict of tensors), got {type(obj).__name__}")
    out = {}
    for key, value in obj.items():
        if not isinstance(value, torch.Tensor):
            raise TorchImportError(f"{path}: key {key!r} is a {type(value).__name__}, expected a tensor")
        name = key[len("module."):] if key.startswith("module.") else key
        out[name] = value.detach().to(torch.float32).numpy() if value.is_floating_point() else value.numpy()
    return out


def detect_fusion(sd: dict[str, np.ndarray]) -> str:
    """Which of the authors' three models wrote ``sd``."""
    if any(k.startswith("obsgoal_encoder.") for k in sd):
        return "film_image"
    if any(k.startswith("ca_encoder.") for k in sd):
        return "cross_attention"
    if "linear1.weight" in sd and "vision_compress.weight" in sd:
        return "mlp"
    raise TorchImportError("the checkpoint is none of the authors' models: expected keys starting with "
                           "'obsgoal_encoder.' (film), 'ca_encoder.' (cross_attention) or 'linear1.' (mlp)")


def _count(sd: dict[str, np.ndarray], pattern: str) -> int:
    rx = re.compile(pattern)
    return len({m.group(1) for k in sd if (m := rx.match(k))})


def _need(sd: dict[str, np.ndarray], key: str) -> np.ndarray:
    if key not in sd:
        raise TorchImportError(f"checkpoint key {key!r} is missing")
    return sd[key]


# ----------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class Dims:
    d_v: int
    d_t: int
    context: int
    pred: int


def model_from_checkpoint(sd: dict[str, np.ndarray], fusion: str,
                          base: config_lib.ModelConfig) -> tuple[config_lib.ModelConfig, Dims]:
    """The model config whose shapes and switches the checkpoint fixes, and the data dims."""
    text_w = _need(sd, "text_compress.0.weight")
    attn_dim, d_t = text_w.shape
    num_layers = _count(sd, r"^sa_encoder\.layers\.(\d+)\.")
    ff_factor = _need(sd, "sa_encoder.layers.0.linear1.weight").shape[0] // attn_dim
    n_dec = _count(sd, r"^mlp_decoder\.(\d+)\.weight$")
    decoder_dims = tuple(int(_need(sd, f"mlp_decoder.{2 * i}.weight").shape[0]) for i in range(n_dec))
    pred = _need(sd, "wp_predictor.weight").shape[0] // 2
    dec_in = _need(sd, "mlp_decoder.0.weight").shape[1]
    updates: dict[str, Any] = dict(fusion=fusion, attn_dim=int(attn_dim), num_layers=num_layers,
                                   ff_factor=int(ff_factor), decoder_dims=decoder_dims, orientation_head=False,
                                   fusion_norm="batch")
    if fusion == "film_image":
        d_v = _need(sd, "obsgoal_compress.weight").shape[0]
        context = dec_in // d_v - 1  # tokens: the CNN's, C-1 earlier obs, text
        blocks = _count(sd, r"^obsgoal_encoder\.residual_blocks\.(\d+)\.")
        channels = _need(sd, "obsgoal_encoder.initial_feaure_extrator.layers.0.0.weight").shape[0]
        n_wide = _count(sd, r"^obsgoal_encoder\.intermediate_feature_extractor\.layers\.(\d+)\.0\.weight$")
        widths = tuple(int(_need(sd, f"obsgoal_encoder.intermediate_feature_extractor.layers.{i}.0.weight")
                           .shape[0]) for i in range(n_wide))
        updates.update(image_channels=int(channels), image_blocks=blocks, image_widths=widths, pose_token=False,
                       film=True)
    else:
        d_v = _need(sd, "vision_compress.weight" if fusion == "mlp" else "vision_compress.0.weight").shape[1]
        context = _need(sd, "coord_compress.weight").shape[1] // (2 + 4 * base.num_freqs)
        if fusion == "cross_attention":
            updates.update(pose_token=True, cross_attention_chained=False)
    return dataclasses.replace(base, **updates), Dims(int(d_v), int(d_t), int(context), int(pred))


# ----------------------------------------------------------------------------- weights


def _linear(w: np.ndarray) -> np.ndarray:
    return w.T


def _conv(w: np.ndarray) -> np.ndarray:
    return w.transpose(2, 3, 1, 0)


def _same(w: np.ndarray) -> np.ndarray:
    return w


def _rules(fusion: str) -> list[tuple[str, Callable[..., tuple[str, tuple[str, ...], Callable]]]]:
    """(regex over torch keys, match -> (collection, our path, transform))."""

    def lin(*path):
        return lambda m: ("params", (*path, "kernel" if m.group("p") == "weight" else "bias"),
                          _linear if m.group("p") == "weight" else _same)

    def norm(*path):
        def f(m):
            p = m.group("p")
            if p in ("running_mean", "running_var"):
                return "batch_stats", (*path, "mean" if p == "running_mean" else "var"), _same
            return "params", (*path, "scale" if p == "weight" else "bias"), _same
        return f

    def conv(*path):
        return lambda m: ("params", (*path, "kernel" if m.group("p") == "weight" else "bias"),
                          _conv if m.group("p") == "weight" else _same)

    W, N = r"(?P<p>weight|bias)", r"(?P<p>weight|bias|running_mean|running_var)"
    enc = lambda m, *rest: ("encoder", f"layer_{m.group('i')}", *rest)  # noqa: E731
    rules = [
        (rf"^text_compress\.0\.{W}$", lin("text_compress")),
        (rf"^text_compress\.1\.{N}$", norm("text_compress_norm")),
        (r"^sa_encoder\.layers\.(?P<i>\d+)\.self_attn\.in_proj_weight$",
         lambda m: ("params", enc(m, "self_attn", "in_proj_kernel"), _linear)),
        (r"^sa_encoder\.layers\.(?P<i>\d+)\.self_attn\.in_proj_bias$",
         lambda m: ("params", enc(m, "self_attn", "in_proj_bias"), _same)),
        (rf"^sa_encoder\.layers\.(?P<i>\d+)\.self_attn\.out_proj\.{W}$",
         lambda m: lin(*enc(m, "self_attn", "out_proj"))(m)),
        (rf"^sa_encoder\.layers\.(?P<i>\d+)\.(?P<l>linear1|linear2)\.{W}$",
         lambda m: lin(*enc(m, m.group("l")))(m)),
        (rf"^sa_encoder\.layers\.(?P<i>\d+)\.(?P<l>norm1|norm2)\.{W}$",
         lambda m: norm(*enc(m, m.group("l")))(m)),
        (rf"^mlp_decoder\.(?P<i>\d+)\.{W}$", lambda m: lin("decoder", f"linear_{int(m.group('i')) // 2}")(m)),
        (rf"^wp_predictor\.{W}$", lin("waypoint_head")),
        (rf"^arrived_predictor\.{W}$", lin("arrival_head")),
    ]
    if fusion in ("film_image", "mlp"):
        rules += [(rf"^(?P<l>linear1|linear2)\.{W}$", lambda m: lin("fusion", m.group("l"))(m)),
                  (rf"^bn(?P<i>1|2)\.{N}$", lambda m: norm("fusion", f"norm{m.group('i')}")(m))]
    if fusion == "film_image":
        g = "obsgoal_encoder"
        rules += [
            (rf"^obsgoal_compress\.{W}$", lin("obsgoal_compress")),
            (rf"^{g}\.film_param_generator\.{W}$", lin(g, "film_generator")),
            (rf"^{g}\.initial_feaure_extrator\.layers\.(?P<i>\d+)\.0\.{W}$",
             lambda m: conv(g, f"stem_{m.group('i')}", "conv")(m)),
            (rf"^{g}\.initial_feaure_extrator\.layers\.(?P<i>\d+)\.2\.{W}$",
             lambda m: norm(g, f"stem_{m.group('i')}", "norm")(m)),
            (rf"^{g}\.residual_blocks\.(?P<i>\d+)\.(?P<l>conv1|conv2)\.{W}$",
             lambda m: conv(g, f"block_{m.group('i')}", m.group("l"))(m)),
            (rf"^{g}\.residual_blocks\.(?P<i>\d+)\.norm2\.{W}$",
             lambda m: norm(g, f"block_{m.group('i')}", "norm2")(m)),
            (rf"^{g}\.intermediate_feature_extractor\.layers\.(?P<i>\d+)\.0\.{W}$",
             lambda m: conv(g, f"widen_{m.group('i')}", "conv")(m)),
            (rf"^{g}\.intermediate_feature_extractor\.layers\.(?P<i>\d+)\.2\.{W}$",
             lambda m: norm(g, f"widen_{m.group('i')}", "norm")(m)),
        ]
    else:
        vision = r"^vision_compress\." if fusion == "mlp" else r"^vision_compress\.0\."
        rules += [(rf"{vision}{W}$", lin("vision_compress")), (rf"^coord_compress\.{W}$", lin("coord_compress"))]
    if fusion == "cross_attention":
        ca = r"^ca_encoder\.cross_attention_layers\.(?P<i>\d+)\.attn\."
        rules += [
            (ca + r"in_proj_weight$", lambda m: ("params", (f"cross_attention_{m.group('i')}", "in_proj_kernel"),
                                                  _linear)),
            (ca + r"in_proj_bias$", lambda m: ("params", (f"cross_attention_{m.group('i')}", "in_proj_bias"), _same)),
            (ca + rf"out_proj\.{W}$", lambda m: lin(f"cross_attention_{m.group('i')}", "out_proj")(m)),
        ]
    return [(re.compile(rx), fn) for rx, fn in rules]


def _flat_shapes(tree: Any, prefix: tuple[str, ...] = ()) -> dict[tuple[str, ...], tuple[int, ...]]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat_shapes(v, (*prefix, k)))
        else:
            out[(*prefix, k)] = tuple(v.shape)
    return out


def _nest(flat: dict[tuple[str, ...], np.ndarray]) -> dict:
    root: dict = {}
    for path, value in flat.items():
        node = root
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = value
    return root


def convert(sd: dict[str, np.ndarray], cfg: config_lib.Config) -> tuple[dict, list[str]]:
    """(variables {"params", "batch_stats"} for ``cfg.model``, skipped keys). ``cfg.model`` must be
    the one ``model_from_checkpoint`` returned."""
    import jax

    from urbannav_jax.models import policy

    fusion = cfg.model.fusion
    dims = model_from_checkpoint(sd, fusion, cfg.model)[1]
    expected = jax.eval_shape(lambda k: policy.init(k, example_batch(dims, cfg.model), cfg.model), jax.random.key(0))
    want = {c: _flat_shapes(expected.get(c, {})) for c in ("params", "batch_stats")}
    rules = _rules(fusion)
    unused = UNUSED_ALWAYS + (UNUSED_IN_FILM if fusion == "film_image" else ())
    got: dict[str, dict[tuple[str, ...], np.ndarray]] = {"params": {}, "batch_stats": {}}
    skipped = []
    for key in sorted(sd):
        if any(rx.search(key) for rx in unused):
            skipped.append(key)
            continue
        for rx, fn in rules:
            if m := rx.match(key):
                collection, path, transform = fn(m)
                break
        else:
            raise TorchImportError(f"checkpoint key {key!r} is not part of the authors' {fusion} model "
                                   "as this project knows it")
        if path not in want[collection]:
            raise TorchImportError(f"checkpoint key {key!r} has no counterpart ({'/'.join(path)}) in the model "
                                   f"built from it (model.num_layers={cfg.model.num_layers})")
        value = np.ascontiguousarray(transform(sd[key]), dtype=np.float32)
        if value.shape != want[collection][path]:
            raise TorchImportError(f"checkpoint key {key!r}: shape {tuple(sd[key].shape)} does not fit "
                                   f"{'/'.join(path)} {want[collection][path]} (check model.image_size, "
                                   f"model.num_freqs and sampler.context against the authors' run)")
        got[collection][path] = value
    for collection, shapes in want.items():
        missing = sorted(set(shapes) - set(got[collection]))
        if missing:
            raise TorchImportError(f"the checkpoint has no weights for {collection} {'/'.join(missing[0])} "
                                   f"({len(missing)} missing in all)")
    return {c: _nest(got[c]) for c in got}, skipped


def example_batch(dims: Dims, model: config_lib.ModelConfig):
    """A shape-only Batch with the checkpoint's dims (pixels only for film_image)."""
    import jax

    from urbannav_jax.data.batch import Batch

    s = lambda *shape, dtype=np.float32: jax.ShapeDtypeStruct(shape, dtype)  # noqa: E731
    b = 2
    image = s(b, model.image_size, model.image_size, 3, dtype=np.uint8) if model.fusion == "film_image" else None
    return Batch(obs=s(b, dims.context, dims.d_v), future=s(b, dims.pred, dims.d_v), text=s(b, dims.d_t),
                 past=s(b, dims.context, 2), waypoints=s(b, dims.pred, 2), arrived=s(b), goal=s(b, 2),
                 step_scale=s(b), weight=s(b), index=s(b, dtype=np.int64), image=image)


# ----------------------------------------------------------------------------- entry point


def check_out(out: Path) -> None:
    """``--out`` is a new run directory: absent, or an empty directory. Anything else (a run of
    another model, training or not, or a file) is someone's data; nothing in it may change."""
    if out.exists() and not out.is_dir():
        raise TorchImportError(f"--out {out}: is a file; expected a new run directory")
    if out.is_dir() and any(out.iterdir()):
        held = ", ".join(sorted(p.name for p in out.iterdir())[:4])
        raise TorchImportError(f"--out {out}: already holds {held}; import-torch makes a new run directory, "
                               "choose a new --out")


def import_checkpoint(ckpt: Path, cfg: config_lib.Config, out: Path) -> tuple[config_lib.Config, list[str]]:
    """Write ``out/config.yaml`` and ``out/params.safetensors``; -> (the config written, overridden keys).

    Both are written into a staging directory beside ``out`` that is renamed into place last, so
    a failure at any point leaves no half-made run directory."""
    from urbannav_jax import run_files

    out = Path(out)
    check_out(out)  # before reading the checkpoint: a rejected command costs nothing
    sd = load_state_dict(ckpt)
    fusion = detect_fusion(sd)
    model, dims = model_from_checkpoint(sd, fusion, cfg.model)
    if (dims.context, dims.pred) != (cfg.sampler.context, cfg.sampler.pred):
        raise TorchImportError(f"sampler.context / sampler.pred: the checkpoint was trained with context "
                               f"{dims.context} and pred {dims.pred}, the config has {cfg.sampler.context} "
                               f"and {cfg.sampler.pred}")
    changed = [f"model.{f.name}={getattr(model, f.name)!r}" for f in dataclasses.fields(model)
               if getattr(model, f.name) != getattr(cfg.model, f.name)]
    cfg = dataclasses.replace(cfg, model=model)
    variables, _ = convert(sd, cfg)
    check_out(out)  # again: another process may have made it meanwhile
    with atomic.replacing_dir(out) as staging:
        run = run_files.RunDir(staging)
        run.write_config(cfg)
        run.save_params(variables)
    return cfg, changed


def main(argv: list[str] | None = None) -> None:

    p = ArgumentParser(prog="urbannav import-torch",
                       description="Turn a checkpoint of the authors' PyTorch training (film, mlp or "
                                   "cross_attention) into a run directory for evaluation and tables.")
    p.add_argument("checkpoint", type=Path, help="a .pth state_dict saved by the authors' train.py")
    p.add_argument("--config", type=Path, required=True, help="YAML config for everything the weights do not fix")
    p.add_argument("--out", type=Path, required=True, help="run directory to create")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted config overrides")
    args = p.parse_args(argv)
    cfg = config_lib.load_config(args.config, args.overrides)
    cfg, changed = import_checkpoint(args.checkpoint, cfg, args.out)
    print(f"imported the authors' {cfg.model.fusion} model into {args.out}")
    for line in changed:
        print(f"  set from the checkpoint: {line}")
