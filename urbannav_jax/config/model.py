"""The policy (``model``): the UrbanNav variants and the paper's baselines."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Literal

from urbannav_jax.config.fields import (
    NON_NEGATIVE,
    POSITIVE,
    UNIT_CLOSED,
    UNIT_OPEN,
    Rule,
    knob,
    non_negative,
)

EVEN_WIDTH = Rule(lambda v: v >= 4 and v % 2 == 0, "an even width >= 4")
ODD_KERNEL = Rule(lambda v: v > 0 and v % 2 == 1, "an odd kernel size > 0")
GROUPS_OF_16 = Rule(lambda v: v >= 16 and v % 16 == 0, "a multiple of 16 (GroupNorm of 16 channels)")


@dataclass(frozen=True)
class BaselineConfig:
    """The sizes of the paper's adapted baselines (``model.policy=vint_clip | nomad_clip | lelan``;
    docs/REFERENCE.md, "Baselines"), read by them only. Defaults: the published sizes."""

    # token width E; 0 = the published one (ViNT 512, NoMaD 256, LeLaN 256)
    dim: int = knob(0, non_negative("0 = the baseline's published width"))
    layers: int = knob(4, POSITIVE)
    heads: int = knob(4, POSITIVE)
    ff_factor: int = knob(4, POSITIVE)
    unet_dims: tuple[int, ...] = (64, 128, 256)  # nomad_clip: ConditionalUnet1D down_dims
    unet_step_embed: int = knob(256, EVEN_WIDTH)  # nomad_clip: diffusion-step embedding width
    # nomad_clip: conv kernel (ConditionalUnet1D's default, which NoMaD keeps)
    unet_kernel: int = knob(3, ODD_KERNEL)
    diffusion_steps: int = knob(10, POSITIVE)  # nomad_clip: DDPM steps, training and sampling
    goal_mask_prob: float = knob(0.5, UNIT_CLOSED)  # nomad_clip: per-sample goal masking in training
    sample_seed: int = 0  # nomad_clip: the evaluation noise, so predictions are deterministic
    lelan_channels: int = knob(128, GROUPS_OF_16)  # lelan: FiLM block width
    lelan_blocks: int = knob(8, POSITIVE)  # lelan: FiLM residual blocks


@dataclass(frozen=True)
class ModelConfig:
    """docs/REFERENCE.md, "Architecture". Feature widths come from the data, not from here."""

    fusion: Literal["film", "film_image", "mlp", "cross_attention"] = "film"
    attn_dim: int = knob(1024, POSITIVE)
    num_layers: int = knob(4, POSITIVE)
    num_heads: int = knob(8, POSITIVE)
    ff_factor: int = knob(4, POSITIVE)
    dropout: float = knob(0.0, UNIT_OPEN)
    film: bool = True  # False: the current observation enters unmodulated (Table 3 ablation)
    film_blocks: int = knob(2, NON_NEGATIVE)  # residual FiLM blocks on the current CLS feature (models/layers.py FiLM)
    hallucination: bool = True  # False: no feature-hallucination head or loss (Table 3 ablation)
    # a head that points at the instruction's goal, trained (loss.w_goal) where the goal is in view; with
    # fusion=film it reads the FiLM-modulated current frame alone, so only the text can tell it which
    # landmark is meant (docs/research/grounding.md); not the authors'
    goal_head: bool = False
    # fusion=film: the same FiLM blocks (and projection) modulate every context frame, not only the
    # current one. Close to a corner the named landmark has usually left the view, and only earlier
    # frames show on which side it was; unmodulated, those frames cannot say where the text's landmark
    # stands (docs/research/grounding.md); not the authors'
    film_context: bool = False
    # > 1: the waypoint head predicts this many alternative paths and a score for each, trained
    # winner-takes-all (the path nearest the truth is regressed, the scores learn which it was),
    # and the best-scored path is the prediction. At a corner the walkers go several ways: one
    # regressed path averages them and drives straight on (docs/research/grounding.md);
    # not the authors'
    waypoint_modes: int = knob(1, POSITIVE)
    pose_token: bool = False  # film/cross_attention: append the past-pose token (mlp always has it)
    num_freqs: int = knob(6, POSITIVE)  # polar/Fourier embedding of the past poses
    fusion_norm: Literal["batch", "layer"] = "batch"  # authors: BatchNorm in the fusion MLP
    decoder_dims: tuple[int, ...] = (256, 128, 64, 32)
    orientation_head: bool = True
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype; params stay float32
    # fusion=film_image: the authors' FiLM CNN over the current frame's pixels (models/film_image.py)
    image_size: int = 224  # pixels are resized to image_size x image_size (authors: 224)
    image_channels: int = 128  # width of the stem and the FiLM residual blocks (authors: 128)
    image_blocks: int = 8  # FiLM residual blocks (authors: 8)
    image_widths: tuple[int, ...] = (256, 512, 1024, 1024)  # stride-2 convs after the blocks (authors)
    # cross_attention: False feeds every layer the original text and obs, as the authors' loop
    # does (only the last layer reaches the output); True chains the layers
    cross_attention_chained: bool = True
    # The paper's adapted baselines (docs/REFERENCE.md, "Baselines"; models/baselines.py): which
    # model runs ("urbannav" is this policy), and in ``baseline`` the sizes only they read
    policy: Literal["urbannav", "vint_clip", "nomad_clip", "lelan"] = "urbannav"
    baseline: BaselineConfig = field(default_factory=BaselineConfig)

    # Where these keys stood before they had a section (``model.baseline_dim`` and so on): configs
    # and run directories written then load as before (config/loading.py moves them).
    LEGACY_KEYS: ClassVar[dict[str, str]] = {
        "baseline_dim": "baseline.dim", "baseline_layers": "baseline.layers", "baseline_heads": "baseline.heads",
        "baseline_ff_factor": "baseline.ff_factor", "unet_dims": "baseline.unet_dims",
        "unet_step_embed": "baseline.unet_step_embed", "unet_kernel": "baseline.unet_kernel",
        "diffusion_steps": "baseline.diffusion_steps", "goal_mask_prob": "baseline.goal_mask_prob",
        "sample_seed": "baseline.sample_seed", "lelan_channels": "baseline.lelan_channels",
        "lelan_blocks": "baseline.lelan_blocks",
    }


# vint.yaml obs_encoding_size; nomad.yaml and lelan.yaml encoding_size
PUBLISHED_BASELINE_WIDTH = {"vint_clip": 512, "nomad_clip": 256, "lelan": 256}


def baseline_width(m: ModelConfig) -> int:
    """The token width E of a baseline policy: ``model.baseline.dim``, or its published width."""
    return m.baseline.dim or PUBLISHED_BASELINE_WIDTH[m.policy]
