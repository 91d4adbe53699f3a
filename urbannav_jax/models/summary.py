"""``urbannav summary [--config FILE] [key=value ...]``: the policy's parameters by module.

The model is sized with ``jax.eval_shape`` over ``policy.init`` on a shape-only batch, so no
weight is allocated (the official model prints in about a second). The feature widths come,
in this order, from the training store's manifest (``data.root/data.dataset/train_split``),
from ``synth.d_v`` / ``synth.d_t`` when the dataset is the embedded benchmark and not built yet,
or else the official widths (DINOv2-L/14 1024, CLIP ViT-B/32 512); the output says which.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, NamedTuple

from urbannav_jax import config as config_lib
from urbannav_jax.errors import ArgumentParser

OFFICIAL_D_V, OFFICIAL_D_T = 1024, 512
SYNTH_DATASET = "urbannav_synth"


class FeatureWidths(NamedTuple):
    d_v: int
    d_t: int
    source: str  # where the widths came from, for the reader


class ModuleRow(NamedTuple):
    path: str  # "/"-joined module path, e.g. "encoder/layer_0/self_attn"
    depth: int
    params: int


def feature_widths(cfg: config_lib.Config) -> FeatureWidths:
    manifest = Path(cfg.data.root) / cfg.data.dataset / cfg.data.train_split / "manifest.json"
    if manifest.is_file():
        try:
            m = json.loads(manifest.read_text(encoding="utf-8"))
            return FeatureWidths(int(m["d_v"]), int(m["d_t"]), f"the feature store manifest {manifest}")
        except (ValueError, KeyError, TypeError) as e:
            raise config_lib.ConfigError(f"{manifest}: expected a feature store manifest with integer "
                                         f"'d_v' and 'd_t' ({type(e).__name__}: {e})") from None
    if cfg.data.dataset == SYNTH_DATASET:
        return FeatureWidths(cfg.synth.d_v, cfg.synth.d_t, f"synth.d_v / synth.d_t (no store at {manifest.parent} yet)")
    return FeatureWidths(OFFICIAL_D_V, OFFICIAL_D_T,
                         f"the official widths, DINOv2-L/14 and CLIP ViT-B/32 (no manifest at {manifest})")


def abstract_batch(cfg: config_lib.Config, widths: FeatureWidths, batch: int = 2):
    """A Batch of ``jax.ShapeDtypeStruct``: what ``policy.init`` reads, nothing allocated."""
    import jax
    import numpy as np

    from urbannav_jax.data.batch import Batch
    from urbannav_jax.models import policy

    c, p = cfg.sampler.context, cfg.sampler.pred
    s = lambda *shape, dtype=np.float32: jax.ShapeDtypeStruct(shape, dtype)  # noqa: E731
    size = cfg.model.image_size  # the model resizes any S to this, so the params do not depend on S
    image = s(batch, size, size, 3, dtype=np.uint8) if policy.reads_pixels(cfg.model) else None
    return Batch(obs=s(batch, c, widths.d_v, dtype=np.float16), future=s(batch, p, widths.d_v, dtype=np.float16),
                 text=s(batch, widths.d_t, dtype=np.float16), past=s(batch, c, 2), waypoints=s(batch, p, 2),
                 arrived=s(batch), goal=s(batch, 2), step_scale=s(batch), weight=s(batch),
                 index=s(batch, dtype=np.int64), image=image)


def variable_shapes(cfg: config_lib.Config, widths: FeatureWidths) -> dict[str, Any]:
    """``{"params", "batch_stats"}`` as shape structs."""
    import jax

    from urbannav_jax.models import policy

    batch = abstract_batch(cfg, widths)
    return jax.eval_shape(lambda k: policy.init(k, batch, cfg.model), jax.random.key(0))


def _size(tree: Any) -> int:
    if isinstance(tree, dict):
        return sum(_size(v) for v in tree.values())
    return math.prod(tree.shape)


def module_rows(tree: dict[str, Any], max_depth: int, prefix: str = "", depth: int = 0) -> list[ModuleRow]:
    """Every module (a dict node) down to ``max_depth``, each with its parameter count, in tree order."""
    rows = []
    for name, sub in tree.items():
        if not isinstance(sub, dict):
            continue  # a parameter array: counted in its module's row
        path = f"{prefix}{name}"
        rows.append(ModuleRow(path, depth, _size(sub)))
        if depth + 1 < max_depth:
            rows.extend(module_rows(sub, max_depth, path + "/", depth + 1))
    return rows


def format_summary(cfg: config_lib.Config, widths: FeatureWidths, variables: dict[str, Any], max_depth: int) -> str:
    params, stats = variables["params"], variables.get("batch_stats", {})
    m = cfg.model
    if m.policy == "urbannav":
        head = f"model.fusion={m.fusion}  attn_dim {m.attn_dim}  layers {m.num_layers}  heads {m.num_heads}  "
    else:  # the paper's baselines (models/baselines.py): their own size keys
        b = m.baseline
        head = (f"model.policy={m.policy}  width {config_lib.baseline_width(m)}  layers {b.layers}  "
                f"heads {b.heads}  ")
        head += {"nomad_clip": f"unet_dims {list(b.unet_dims)}  ",
                 "lelan": f"FiLM {b.lelan_blocks} x {b.lelan_channels}  "}.get(m.policy, "")
    lines = [head + f"context {cfg.sampler.context}  pred {cfg.sampler.pred}",
             f"feature widths D_v {widths.d_v}, D_t {widths.d_t}: from {widths.source}", ""]
    rows = module_rows(params, max_depth)
    width = max([len("  " * r.depth + r.path) for r in rows] + [len("total (trainable)"), len("BatchNorm statistics")])
    lines.append(f"{'module':<{width}}  {'parameters':>13}")
    for r in rows:
        name = "  " * r.depth + r.path
        lines.append(f"{name:<{width}}  {r.params:>13,d}")
    lines.append(f"{'total (trainable)':<{width}}  {_size(params):>13,d}")
    if stats:
        label = "BatchNorm statistics" if m.policy != "nomad_clip" else "horizon buffer"  # NoMaD keeps P there
        lines.append(f"{label:<{width}}  {_size(stats):>13,d}  (not trained)")
    return "\n".join(lines)


def summarize(cfg: config_lib.Config, max_depth: int = 2) -> tuple[str, int]:
    """(the printed table, the total trainable parameter count)."""
    widths = feature_widths(cfg)
    variables = variable_shapes(cfg, widths)
    return format_summary(cfg, widths, variables, max_depth), _size(variables["params"])


def main(argv: list[str] | None = None) -> None:

    p = ArgumentParser(prog="urbannav summary",
                       description="The policy's parameter count by module, without allocating weights.")
    p.add_argument("--config", type=Path, default=None, help="YAML config (default: configs/small.yaml)")
    p.add_argument("--depth", type=int, default=2, help="module nesting levels to list (default 2)")
    p.add_argument("overrides", nargs="*", metavar="key=value", help="dotted overrides, e.g. model.fusion=mlp")
    args = p.parse_args(argv)
    path = args.config
    if path is None:
        default = Path(__file__).resolve().parents[2] / "configs" / "small.yaml"
        path = default if default.is_file() else None
    cfg = config_lib.load_config(path, args.overrides)
    text, _ = summarize(cfg, max(1, args.depth))
    print(text)
