"""The paper's adapted baselines as policy choices (docs/REFERENCE.md, "Baselines"):
``model.policy=vint_clip | nomad_clip | lelan``, on the same precomputed features as UrbanNav.

Each registers its ``init`` / ``forward`` with ``models/registry.py``, through which
``models/policy.py`` hands it these configs; the outputs are the ``Outputs`` every model returns
(``models/outputs.py``): waypoints (B, P, 2) in step units and an arrival logit (B,) from every
baseline, unit headings from ViNT only (its ``learn_angle`` pair; ``model.orientation_head``
switches it), no hallucinated features (none of them has that head, so ``loss.w_hall`` does
nothing), and, for NoMaD in train mode, the predicted and true diffusion noise.

Sizes, in the ``model.baseline`` section: ``dim`` (0 = the published width of each: ViNT 512, NoMaD
256, LeLaN 256), ``layers`` / ``heads`` / ``ff_factor`` (published 4 / 4 / 4 for all three),
NoMaD's ``unet_dims`` (64, 128, 256), ``unet_step_embed`` (256), ``unet_kernel`` (3),
``diffusion_steps`` (10), ``goal_mask_prob`` (0.5), LeLaN's ``lelan_channels`` (128) and
``lelan_blocks`` (8). ``SMALL_OVERRIDES`` is the scaled-down size used beside configs/small.yaml.
Shared keys keep their meaning: ``model.dropout`` (every encoder layer), ``model.dtype``
(Linear and Transformer compute; the U-Net computes in float32).
"""

from __future__ import annotations

from typing import Any

import flax.errors
import jax
import jax.numpy as jnp

from urbannav_jax.config import PUBLISHED_BASELINE_WIDTH, ModelConfig, baseline_width
from urbannav_jax.models import lelan, nomad, registry, vint
from urbannav_jax.models.outputs import Outputs

BASELINES = ("vint_clip", "nomad_clip", "lelan")
PUBLISHED_WIDTH = PUBLISHED_BASELINE_WIDTH
# Beside configs/small.yaml (attn_dim 128, 2 layers, 4 heads): the same width and depth for the
# three encoders, NoMaD's U-Net at half its widths, LeLaN's FiLM at half its channels and blocks.
SMALL_OVERRIDES = ("model.baseline.dim=128", "model.baseline.layers=2", "model.baseline.heads=4",
                   "model.baseline.unet_dims=32,64,128", "model.baseline.unet_step_embed=64",
                   "model.baseline.lelan_channels=64", "model.baseline.lelan_blocks=4")


def is_baseline(cfg: ModelConfig) -> bool:
    return cfg.policy != "urbannav"


def width(cfg: ModelConfig) -> int:
    return baseline_width(cfg)


def _dtype(cfg: ModelConfig) -> Any:
    return jnp.bfloat16 if cfg.dtype == "bfloat16" else jnp.float32


def make_module(cfg: ModelConfig, pred: int):
    b = cfg.baseline
    common = dict(width=width(cfg), num_layers=b.layers, num_heads=b.heads, ff_factor=b.ff_factor, pred=pred,
                  dropout=cfg.dropout, dtype=_dtype(cfg))
    if cfg.policy == "vint_clip":
        return vint.ViNTPolicy(learn_angle=cfg.orientation_head, **common)
    if cfg.policy == "nomad_clip":
        return nomad.NoMaDPolicy(unet_dims=tuple(b.unet_dims), step_embed_dim=b.unet_step_embed,
                                 kernel_size=b.unet_kernel, diffusion_steps=b.diffusion_steps,
                                 goal_mask_prob=b.goal_mask_prob, **common)
    if cfg.policy == "lelan":
        return lelan.LeLaNPolicy(channels=b.lelan_channels, num_blocks=b.lelan_blocks, **common)
    raise ValueError(f"model.policy: expected urbannav or one of {', '.join(BASELINES)}, got {cfg.policy!r}")


def init(rng: jax.Array, obs: jax.Array, text: jax.Array, pred: int, cfg: ModelConfig) -> dict[str, Any]:
    module = make_module(cfg, pred)
    if cfg.policy == "nomad_clip":
        variables = module.init(rng, obs, text, method=nomad.NoMaDPolicy.init_all)
    else:
        variables = module.init(rng, obs, text, train=False)
    return {"params": variables["params"], "batch_stats": variables.get("batch_stats", {})}


def horizon(variables: dict[str, Any], cfg: ModelConfig) -> int:
    """P, read from the variables (the NoMaD U-Net has no parameter that depends on it)."""
    if cfg.policy == "nomad_clip":
        return variables["batch_stats"]["action_horizon"].shape[0]
    if cfg.policy == "vint_clip":
        return variables["params"]["action_predictor"]["kernel"].shape[-1] // (4 if cfg.orientation_head else 2)
    return lelan.horizon(variables["params"])


def forward(variables: dict[str, Any], obs: jax.Array, text: jax.Array, cfg: ModelConfig, *, train: bool,
            rng: jax.Array | None, waypoints: jax.Array | None = None):
    """The baseline on bare arrays -> ``Outputs``. NoMaD in train mode needs the GT
    ``waypoints`` (its targets) and ``rng``; in eval mode it samples from ``model.baseline.sample_seed``."""
    batch_stats = variables.get("batch_stats", {})
    module = make_module(cfg, horizon(variables, cfg))
    rngs = {}
    if train and cfg.dropout > 0:
        if rng is None:
            raise ValueError(f"model.dropout={cfg.dropout} needs an rng when train=True")
        rngs["dropout"] = jax.random.fold_in(rng, 0)
    if train and cfg.policy == "nomad_clip":
        if rng is None or waypoints is None:
            raise ValueError("model.policy='nomad_clip' in train mode needs an rng and the GT Batch.waypoints "
                             "(its diffusion targets)")
        rngs["diffusion"] = jax.random.fold_in(rng, 1)
    bound = {"params": variables["params"], "batch_stats": batch_stats}
    try:
        if cfg.policy != "nomad_clip":
            out = module.apply(bound, obs, text, train=train, rngs=rngs)
        elif train:
            out = module.apply(bound, obs, text, waypoints, rngs=rngs)
        else:
            out = nomad.sample(module, bound, obs, text, jax.random.key(cfg.baseline.sample_seed))
    except (flax.errors.ScopeParamShapeError, flax.errors.ScopeParamNotFoundError) as e:
        raise ValueError(f"these variables do not fit the batch or model config (obs {tuple(obs.shape)}, "
                         f"text {tuple(text.shape)}, policy={cfg.policy!r}): {e}") from None
    if cfg.policy == "nomad_clip":
        return Outputs(out.waypoints, None, out.arrival_logit, None, batch_stats,
                       noise_pred=out.noise_pred, noise_target=out.noise_target)
    if cfg.policy == "vint_clip":
        way, headings, arrival = out
        return Outputs(way, headings, arrival, None, batch_stats)
    way, arrival = out
    return Outputs(way, None, arrival, None, batch_stats)


for _name in BASELINES:
    registry.register(_name, init, forward)
