"""The one config system: typed dataclasses, YAML files, dotted ``key=value`` overrides.

Dataclass defaults are the authors' values (see docs/REFERENCE.md) wherever the authors
have one; a YAML file under ``configs/`` overrides a subset and documents how to launch it.
Every key is validated: an unknown key or a value of the wrong type is an error that names
the key, the source (file or command line) and what was expected.

This module imports nothing heavy (no jax): ``train.py --help`` must answer at once.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from urbannav_jax.errors import UserError


class ConfigError(UserError, ValueError):
    """A config file or override that does not fit the schema."""


# The controls the main job can train beside the policy, and the baselines it can score.
Control = Literal["text_blind"]
BestMetric = Literal["", "AOE", "MAOE", "ADE", "MADE", "WF", "arrival_acc"]  # train.best_metric
Baseline = Literal["constant_velocity"]
CONTROLS: tuple[str, ...] = typing.get_args(Control)
BASELINES: tuple[str, ...] = typing.get_args(Baseline)


# Field metadata of a key that a resumed run may change: it changes how a run is watched, paced,
# placed or scored, not what it trains. ``resumable_keys()`` lists them.
_RESUMABLE = {"resumable": True}


@dataclass(frozen=True)
class DataConfig:
    root: str = "data"  # directory that holds the feature stores
    dataset: str = "urbannav_synth"  # store name under root; "urbannav_synth" is built on demand
    train_split: str = "train"
    eval_splits: tuple[str, ...] = field(default=("test_seen", "test_unseen"), metadata=_RESUMABLE)
    val_fraction: float = 0.1  # authors: 90% of the shuffled train list trains, 10% validates
    val_seed: int = 0
    eval_seed: int = field(default=0, metadata=_RESUMABLE)  # seed of the fixed evaluation set beside each store
    max_train_trajectories: int = 0  # 0 = all; the data-scaling check trains on a prefix
    num_workers: int = field(default=0, metadata=_RESUMABLE)  # Grain multiprocessing workers (0 = main process)
    # Pixels of the current frame, read only by the film_image policy (urbannav_jax.data.frames):
    # "store" = the store's frames array; "layout" = <frames_dir>/<traj_id>/<frame:04d>.jpg;
    # "synth" = rendered from the embedded benchmark's scene; "auto" = store if it has frames,
    # else synth for the embedded benchmark, else an error asking for data.frames_dir.
    frames: Literal["auto", "store", "layout", "synth"] = "auto"
    frames_dir: str = ""  # root of the official frame folders (frames=layout, or auto without store frames)
    frame_size: int = 224  # S of the (S, S, 3) uint8 current-frame image
    # Check each store's files against its manifest before training: first_use hashes once and
    # records it in <store>/.verified.json (rehashing a file whose size or mtime changed);
    # always rehashes on every run; never trusts the files.
    verify: Literal["first_use", "always", "never"] = field(default="first_use", metadata=_RESUMABLE)


@dataclass(frozen=True)
class SynthConfig:
    """The embedded procedural benchmark (urbannav_jax.synth); built in <= 60 s on 2 CPU cores
    (benchmarks/bench_synth.py). Same config -> byte-identical stores."""

    seed: int = 0
    train_cities: int = 10
    walks_per_city: int = 48  # training walks per training city (10 x 48 = 480 trajectories)
    test_seen_walks_per_city: int = 8  # new walks in the training cities (80 trajectories)
    test_unseen_cities: int = 4  # new cities, drawn from their own seed stream
    test_unseen_walks_per_city: int = 16  # 64 trajectories
    duration_s: int = 120  # a clip, as in the real data: 600 poses at 5 Hz, 120 frames at 1 Hz
    d_v: int = 768  # visual feature width (DINOv2-B/14 size): above the 725-d scene vector, so
    # the fixed projection loses nothing (at 384 the text-blind control caught up on test_unseen)
    d_t: int = 512  # text feature width (CLIP ViT-B/32 size)
    city_blocks: int = 6  # blocks per side of a city's square street grid (40-80 m street pitch)
    landmark_spacing: float = 16.0  # mean metres between landmark centres along a block face
    pedestrians_per_block: float = 3.0
    goal_radius: float = 6.0  # metres: a landmark passed this close becomes a goal (label key)
    max_instructions_per_goal: int = 3  # each goal gets 1..max distinct instructions
    noisy_instruction_share: float = 0.15  # wrong attribute and/or filler words
    feature_noise: float = 0.1  # std of the Gaussian noise on each visual feature (features ~unit RMS)
    text_noise: float = 0.05  # std of the per-string noise on each text feature (~unit RMS)
    vo_drift: float = 0.0  # std (metres) after 1 s of the random-walk pose drift; grows with sqrt(t)
    vo_noise: float = 0.02  # metres of white pose noise


@dataclass(frozen=True)
class SamplerConfig:
    """The authors' sampler (docs/REFERENCE.md, "Sampler")."""

    context: int = 8
    pred: int = 8
    pose_stride: int = 5  # 5 Hz poses -> 1 Hz
    search_lower: int = 10
    search_upper: int = 60
    arrived_threshold: float = 5.0  # metres
    arrived_prob: float = 0.3
    input_noise: float = 0.1  # sigma on the normalised past poses
    min_step_scale: float = 0.01
    eval_input_noise: bool = True  # the authors' test loader adds the noise too (seeded here)


@dataclass(frozen=True)
class ModelConfig:
    """docs/REFERENCE.md, "Architecture". Feature widths come from the data, not from here."""

    fusion: Literal["film", "film_image", "mlp", "cross_attention"] = "film"
    attn_dim: int = 1024
    num_layers: int = 4
    num_heads: int = 8
    ff_factor: int = 4
    dropout: float = 0.0
    film: bool = True  # False: the current observation enters unmodulated (Table 3 ablation)
    film_blocks: int = 2  # residual FiLM blocks on the current CLS feature (models/layers.py FiLM)
    hallucination: bool = True  # False: no feature-hallucination head or loss (Table 3 ablation)
    # a head that points at the instruction's goal, trained (loss.w_goal) where the goal is in view; with
    # fusion=film it reads the FiLM-modulated current frame alone, so only the text can tell it which
    # landmark is meant (docs/REFERENCE.md, "Reading the instruction at decisions"); not the authors'
    goal_head: bool = False
    # fusion=film: the same FiLM blocks (and projection) modulate every context frame, not only the
    # current one. Close to a corner the named landmark has usually left the view, and only earlier
    # frames show on which side it was; unmodulated, those frames cannot say where the text's landmark
    # stands (docs/REFERENCE.md, "Reading the instruction at decisions"); not the authors'
    film_context: bool = False
    # > 1: the waypoint head predicts this many alternative paths and a score for each, trained
    # winner-takes-all (the path nearest the truth is regressed, the scores learn which it was),
    # and the best-scored path is the prediction. At a corner the walkers go several ways: one
    # regressed path averages them and drives straight on (docs/REFERENCE.md, "Reading the
    # instruction at decisions"); not the authors'
    waypoint_modes: int = 1
    pose_token: bool = False  # film/cross_attention: append the past-pose token (mlp always has it)
    num_freqs: int = 6  # polar/Fourier embedding of the past poses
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
    # The paper's adapted baselines (docs/REFERENCE.md, "Baselines"; models/baselines.py); the
    # keys below are read by them only, and urbannav ignores them. Defaults: the published sizes.
    policy: Literal["urbannav", "vint_clip", "nomad_clip", "lelan"] = "urbannav"
    baseline_dim: int = 0  # token width E; 0 = published (ViNT 512, NoMaD 256, LeLaN 256)
    baseline_layers: int = 4
    baseline_heads: int = 4
    baseline_ff_factor: int = 4
    unet_dims: tuple[int, ...] = (64, 128, 256)  # nomad_clip: ConditionalUnet1D down_dims
    unet_step_embed: int = 256  # nomad_clip: diffusion-step embedding width
    unet_kernel: int = 3  # nomad_clip: conv kernel (ConditionalUnet1D's default, which NoMaD keeps)
    diffusion_steps: int = 10  # nomad_clip: DDPM steps, training and sampling
    goal_mask_prob: float = 0.5  # nomad_clip: per-sample goal masking in training
    sample_seed: int = 0  # nomad_clip: the evaluation noise, so predictions are deterministic
    lelan_channels: int = 128  # lelan: FiLM block width
    lelan_blocks: int = 8  # lelan: FiLM residual blocks


# vint.yaml obs_encoding_size; nomad.yaml and lelan.yaml encoding_size
PUBLISHED_BASELINE_WIDTH = {"vint_clip": 512, "nomad_clip": 256, "lelan": 256}


def baseline_width(m: ModelConfig) -> int:
    """The token width E of a baseline policy: ``model.baseline_dim``, or its published width."""
    return m.baseline_dim or PUBLISHED_BASELINE_WIDTH[m.policy]


@dataclass(frozen=True)
class LossConfig:
    """The losses (docs/REFERENCE.md, "Losses"). Defaults: the authors' code and training config."""

    w_reg: float = 1.0
    w_ori: float = 5.0
    w_arr: float = 1.0
    w_hall: float = 0.1
    w_heading: float = 1.0  # orientation head vs GT motion headings; 0 = the authors' loss exactly
    w_diffusion: float = 1.0  # model.policy=nomad_clip: noise-prediction MSE (NoMaD: 1 - alpha, alpha 1e-4)
    w_goal: float = 1.0  # model.goal_head: 1 - cos(predicted, true goal direction), goals in view only
    w_mode: float = 1.0  # model.waypoint_modes > 1: cross-entropy of the path scores against the nearest path
    reg_form: Literal["l1", "l2"] = "l1"  # code: L1; paper text: L2
    hall_form: Literal["mse", "l1"] = "mse"  # code: MSE; paper text: L1


@dataclass(frozen=True)
class OptimConfig:
    lr: float = 1e-4
    weight_decay: float = 1e-2
    warmup_steps: int = 0
    end_lr_factor: float = 0.0  # cosine decays to lr * end_lr_factor over the run's real steps
    b1: float = 0.9
    b2: float = 0.999
    grad_clip: float = 0.0  # global-norm clip; 0 = off (the authors do not clip)
    # "cosine": warmup, then one cosine over the run's real steps. "authors_cosine": the authors'
    # CosineAnnealingLR(T_max=authors_t_max) stepped once per batch, so the learning rate falls
    # to 0 at step T_max and climbs back by 2 * T_max, periodically (no warmup).
    schedule: Literal["cosine", "authors_cosine"] = "cosine"
    authors_t_max: int = 100  # authors_cosine only: their T_max, the epoch count of their config


@dataclass(frozen=True)
class TrainConfig:
    # Where a run lives is not its identity: a moved or renamed run directory resumes.
    name: str = field(default="urbannav", metadata=_RESUMABLE)
    run_dir: str = field(default="runs", metadata=_RESUMABLE)  # the run goes to <run_dir>/<name>
    seed: int = 0  # init and dropout keys (and the data order unless data_seed is set)
    # seed of the training data order (shuffle and sampling); -1 = train.seed. A sweep's members
    # share one data stream, so each member's config records it (urbannav_jax/training/sweep.py)
    data_seed: int = -1
    batch_size: int = 16  # global batch
    steps: int = 0  # 0 = derive from epochs
    epochs: float = 100.0
    eval_every: int = field(default=0, metadata=_RESUMABLE)  # validation every N steps; 0 = only at the end
    log_every: int = field(default=50, metadata=_RESUMABLE)
    checkpoint_every: int = field(default=0, metadata=_RESUMABLE)  # 0 = no intermediate checkpoints
    # stop at this step with a checkpoint (a time-boxed job); rerun to resume
    stop_after: int = field(default=0, metadata=_RESUMABLE)
    keep_checkpoints: int = field(default=2, metadata=_RESUMABLE)  # newest step checkpoints kept in checkpoints/
    # keep <run>/best/ (params + best.json) by this validation metric (exact mode; arrival_acc: higher
    # is better, the rest lower); "" = off. Validation runs every train.eval_every and at the end
    best_metric: BestMetric = field(default="", metadata=_RESUMABLE)
    # fine-tune: start from the params.safetensors of this finished run directory (or its best/ folder),
    # optimizer and data order fresh; "" = from scratch. Ignored once this run has its own checkpoint
    init_from: str = ""
    text_blind: bool = False  # zero the instruction features (the text-blind control)
    # share of training samples whose start is drawn among the goal's decision windows (straight
    # context, a turn ahead, the goal in view of a context frame: data/sampling.py decision_starts)
    # instead of uniformly; 0 = the authors' sampler. Evaluation sets are never reweighted.
    decision_share: float = 0.0
    # a policy's own closed-loop states, labelled with the walkers' way (urbannav dagger
    # writes the .npz): this share of the training samples is drawn from them, the rest from the store
    dagger_samples: str = ""
    dagger_share: float = 0.0
    # "bf16": bfloat16 compute (model.dtype=bfloat16 follows), float32 params, optimizer state, loss
    # and metrics; "f32": float32 throughout. Setting either key sets both; contradicting them is an error.
    precision: Literal["f32", "bf16"] = "f32"
    # which ops XLA:CPU hands to YNNPACK in the train step: "default" (XLA's choice: dots and
    # reductions), or "dots" (its reductions cost a fixed overhead per call that dominates a step of
    # small tensors: the small config's step 21 -> 16.4 ms, the official dims' 262 -> 283 ms;
    # docs/performance.md). Speed only, up to float rounding; ignored off the CPU
    cpu_fusions: Literal["default", "dots"] = field(default="default", metadata=_RESUMABLE)
    controls: tuple[Control, ...] = field(default=(), metadata=_RESUMABLE)  # the main job also trains these
    progress: bool = field(default=True, metadata=_RESUMABLE)
    # Besides metrics.jsonl (always written): "tensorboard" event files in <run>/tensorboard/
    # (the tensorboard extra), "auto" = those when tensorboardX is installed, "wandb" = a W&B run in
    # <run>/wandb/, offline unless WANDB_MODE is set (the wandb extra), "jsonl" = none.
    log_to: Literal["auto", "jsonl", "tensorboard", "wandb"] = field(default="auto", metadata=_RESUMABLE)
    # devices of the mesh's "fsdp" axis: params and Adam moments are sharded over them, the batch over
    # all devices; the "data" axis gets the rest (device count / fsdp). 1 = plain data parallel. The
    # checkpoint restores onto any layout, so a resumed run may change it (urbannav_jax/distributed.py)
    fsdp: int = field(default=1, metadata=_RESUMABLE)
    # "START:STOP": a jax.profiler trace of steps START+1..STOP (0-based START, as train.stop_after
    # counts) into <run>/profile/, for xprof or TensorBoard's profile plugin (training/profiling.py);
    # "" = off
    profile: str = field(default="", metadata=_RESUMABLE)


@dataclass(frozen=True)
class EvalConfig:
    """How a trained model is scored; every key is resumable (scoring never changes the params)."""

    # which metrics fill the tables: "exact" (per sample) or "official" (the authors' per-batch mean)
    mode: Literal["exact", "official"] = field(default="exact", metadata=_RESUMABLE)
    batch_size: int = field(default=256, metadata=_RESUMABLE)
    # the authors' test loader: batch 16, drop_last
    official_batch_size: int = field(default=16, metadata=_RESUMABLE)
    # evaluation tuples drawn per (trajectory, goal)
    samples_per_goal: int = field(default=1, metadata=_RESUMABLE)
    baselines: tuple[Baseline, ...] = field(default=("constant_velocity",), metadata=_RESUMABLE)


@dataclass(frozen=True)
class CurateConfig:
    """Building a dataset from walking videos (docs/REFERENCE.md, "Data construction";
    urbannav_jax/curate). Every key is resumable metadata: curation settings never change what a
    run trains on a store that already exists. Names are prefixed by the stage that reads them."""

    # trajectories (curate/trajectories.py): visual-odometry poses -> traj_data.txt per clip
    traj_clip_seconds: float = field(default=120.0, metadata=_RESUMABLE)  # official/video.py --clip-seconds
    traj_rate_hz: float = field(default=5.0, metadata=_RESUMABLE)  # pose rows a second (the release: 5 Hz)
    # input poses further apart than this (or next to a lost one) give NaN rows, as in the release
    gap_max_s: float = field(default=1.0, metadata=_RESUMABLE)
    # filter (curate/filter.py): the robot-compatible rules, in the paper's order
    pitch_max_deg: float = field(default=15.0, metadata=_RESUMABLE)  # reject: pitch spread above this
    # pitch spread = quantile(1 - q) - quantile(q) of the per-pose pitch; 0 = max - min
    pitch_quantile: float = field(default=0.0, metadata=_RESUMABLE)
    view_motion_max_deg: float = field(default=60.0, metadata=_RESUMABLE)  # reject: view vs motion above this
    view_motion_window_s: float = field(default=4.0, metadata=_RESUMABLE)  # sliding window length
    # a window that moves less than this share of the clip's median window displacement is skipped
    # (standing still has no direction of motion; VO scale is arbitrary, so the bound is relative)
    view_motion_min_move: float = field(default=0.25, metadata=_RESUMABLE)
    crowd_people: int = field(default=5, metadata=_RESUMABLE)  # a frame with more people than this is crowded
    crowd_frames: int = field(default=3, metadata=_RESUMABLE)  # reject: more crowded frames than this
    # person detector: "hog" (OpenCV's HOG people detector, or its NumPy port on OpenCV 5; offline),
    # "onnx" (a YOLO-style model file, e.g. YOLOv10 as the paper), "json" (detections from detector_path)
    detector: Literal["hog", "onnx", "json"] = field(default="hog", metadata=_RESUMABLE)
    detector_path: str = field(default="", metadata=_RESUMABLE)  # onnx model or detections JSON
    detector_score_min: float = field(default=0.5, metadata=_RESUMABLE)  # a box counts at this score
    detector_input_size: int = field(default=640, metadata=_RESUMABLE)  # onnx: square letterboxed input
    detector_nms_iou: float = field(default=0.45, metadata=_RESUMABLE)  # onnx yolov8 layout: NMS overlap
    detector_person_class: int = field(default=0, metadata=_RESUMABLE)  # onnx: class id of "person" (COCO 0)
    # annotation (curate/vlm.py, curate/annotate.py): landmarks and instructions from a vision-language
    # model behind an OpenAI-compatible chat-completions endpoint (e.g. Qwen2.5-VL served by vLLM)
    vlm_url: str = field(default="", metadata=_RESUMABLE)  # base URL (http://host:8000); build-dataset --vlm
    vlm_model: str = field(default="Qwen/Qwen2.5-VL-72B-Instruct", metadata=_RESUMABLE)  # the served model name
    vlm_api_key_env: str = field(default="", metadata=_RESUMABLE)  # env variable holding a bearer token ("" = none)
    vlm_prompts_dir: str = field(default="", metadata=_RESUMABLE)  # landmarks.txt / instruction.txt ("" = packaged)
    vlm_concurrency: int = field(default=8, metadata=_RESUMABLE)  # requests in flight at once
    vlm_timeout_s: float = field(default=120.0, metadata=_RESUMABLE)  # one request
    vlm_retries: int = field(default=4, metadata=_RESUMABLE)  # extra tries after a failed or malformed reply
    vlm_backoff_s: float = field(default=1.0, metadata=_RESUMABLE)  # first retry wait; doubles, plus jitter
    vlm_backoff_max_s: float = field(default=30.0, metadata=_RESUMABLE)  # cap on one wait
    vlm_max_tokens: int = field(default=512, metadata=_RESUMABLE)
    vlm_temperature: float = field(default=0.0, metadata=_RESUMABLE)
    # which frames are asked: every vlm_frame_stride-th from vlm_first_frame (the sampler uses a goal only
    # after context + search_lower = 18 frames); the release has about 65 instructions a 120 s clip
    vlm_first_frame: int = field(default=19, metadata=_RESUMABLE)
    vlm_frame_stride: int = field(default=2, metadata=_RESUMABLE)
    vlm_max_landmarks: int = field(default=3, metadata=_RESUMABLE)  # kept per frame, most confident first
    vlm_min_confidence: float = field(default=0.5, metadata=_RESUMABLE)  # proposals below this are dropped
    # distance estimate (curate/annotate.py): the box centre's bearing needs the camera's horizontal field
    # of view; its depth comes from the box height and an assumed landmark height
    vlm_hfov_deg: float = field(default=70.0, metadata=_RESUMABLE)
    vlm_landmark_height_m: float = field(default=2.0, metadata=_RESUMABLE)  # assumed height behind a box's depth
    # the walker passes a landmark where the path comes nearest its estimated position, within this
    vlm_pass_max_m: float = field(default=10.0, metadata=_RESUMABLE)
    # metres per pose unit: the median 1 Hz step is taken as this walking speed (0: poses are metres already)
    vlm_walking_speed_mps: float = field(default=1.4, metadata=_RESUMABLE)


@dataclass(frozen=True)
class DistConfig:
    """How the processes of a multi-host job find each other (jax.distributed.initialize). Every key
    is resumable: where a job runs is not what it trains. Unset values come from the standard
    environment variables JAX_COORDINATOR_ADDRESS, JAX_NUM_PROCESSES, JAX_PROCESS_ID."""

    # auto: initialize when a cluster is detected (TPU pod, SLURM, Open MPI) or a value below (or its
    # environment variable) is set, else run as one process; off: never; explicit: the values below
    initialize: Literal["auto", "off", "explicit"] = field(default="auto", metadata=_RESUMABLE)
    coordinator_address: str = field(default="", metadata=_RESUMABLE)  # host:port of process 0
    num_processes: int = field(default=0, metadata=_RESUMABLE)  # 0 = from the environment
    process_id: int = field(default=-1, metadata=_RESUMABLE)  # -1 = from the environment


@dataclass(frozen=True)
class Config:
    data: DataConfig = field(default_factory=DataConfig)
    synth: SynthConfig = field(default_factory=SynthConfig)
    sampler: SamplerConfig = field(default_factory=SamplerConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    curate: CurateConfig = field(default_factory=CurateConfig)
    dist: DistConfig = field(default_factory=DistConfig)


# ----------------------------------------------------------------------------- schema walking


def _fields(cls) -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(cls)}


def _hints(cls) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def flat_items(cfg: Any, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """(dotted key, value, type) for every leaf of a config, in declaration order."""
    out = []
    hints = _hints(type(cfg))
    for name in _fields(type(cfg)):
        value, key = getattr(cfg, name), f"{prefix}{name}"
        if dataclasses.is_dataclass(value):
            out.extend(flat_items(value, key + "."))
        else:
            out.append((key, value, hints[name]))
    return out


def resumable_keys(cls: type | None = None, prefix: str = "") -> frozenset[str]:
    """Dotted keys whose field carries ``metadata={"resumable": True}``: a resumed run may change them."""
    cls = Config if cls is None else cls
    keys: set[str] = set()
    hints = _hints(cls)
    for name, f in _fields(cls).items():
        key = f"{prefix}{name}"
        if dataclasses.is_dataclass(hints[name]):
            keys |= resumable_keys(hints[name], key + ".")
        elif f.metadata.get("resumable", False):
            keys.add(key)
    return frozenset(keys)


def _type_name(tp: Any) -> str:
    if typing.get_origin(tp) is Literal:
        return " | ".join(repr(a) for a in typing.get_args(tp))
    if typing.get_origin(tp) is tuple:
        return f"tuple[{_type_name(typing.get_args(tp)[0])}, ...]"
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against ``tp``; allow only lossless conversions (int -> float, list -> tuple)."""
    origin = typing.get_origin(tp)
    bad = ConfigError(f"{where}: expected {_type_name(tp)}, got {value!r} ({type(value).__name__})")
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise bad
        return value
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if isinstance(value, str):  # command line: a,b,c
            value = [yaml.safe_load(v) for v in value.split(",") if v.strip()]
        if not isinstance(value, (list, tuple)):
            raise bad
        return tuple(_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        raise bad  # no optional fields in the schema
    if tp is bool:
        if not isinstance(value, bool):
            raise bad
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
        return value
    if tp is float:
        if isinstance(value, str):  # YAML 1.1 reads "1e-4" (no dot) as a string
            try:
                return float(value)
            except ValueError:
                raise bad from None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise bad
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad
        return value
    raise TypeError(f"unsupported config type {tp} at {where}")


def _suggest(name: str, options: typing.Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(options), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _apply(cfg: Any, updates: dict[str, Any], source: str, prefix: str = "",
           sources: dict[str, str] | None = None) -> Any:
    """Return ``cfg`` with a nested mapping of updates applied, validating every key."""
    if not isinstance(updates, dict):
        raise ConfigError(f"{source}: section {prefix.rstrip('.') or '<top>'} must be a mapping")
    fields, hints, changes = _fields(type(cfg)), _hints(type(cfg)), {}
    for name, value in updates.items():
        key = f"{prefix}{name}"
        if name not in fields:
            raise ConfigError(f"{source}: unknown key {key!r}{_suggest(name, fields)}")
        current = getattr(cfg, name)
        if dataclasses.is_dataclass(current):
            changes[name] = _apply(current, value, source, key + ".", sources)
        else:
            changes[name] = _coerce(value, hints[name], f"{source}: {key}")
            if sources is not None:
                sources[key] = source
    return dataclasses.replace(cfg, **changes)


class _YamlLoader(yaml.SafeLoader):
    """YAML 1.1 reads ``100:110`` as the base-60 integer 6010; here such a value stays a string
    (``train.profile=100:110``), and every other scalar resolves as in ``yaml.safe_load``."""


_YamlLoader.yaml_implicit_resolvers = {k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
for _digit in "+-0123456789":
    _YamlLoader.yaml_implicit_resolvers.setdefault(_digit, []).insert(
        0, ("tag:yaml.org,2002:str", re.compile(r"^[-+]?[0-9]+(?::[0-9]+)+$")))


def _yaml_load(text: str) -> Any:
    return yaml.load(text, Loader=_YamlLoader)  # noqa: S506 (a SafeLoader subclass)


def yaml_value(raw: str, where: str) -> Any:
    """One command-line value read as YAML; a syntax error (``[0.5``) is a ConfigError naming ``where``."""
    try:
        return _yaml_load(raw)
    except yaml.YAMLError as e:
        problem = getattr(e, "problem", None) or " ".join(str(e).split())
        raise ConfigError(f"{where}: {raw!r} is not a YAML value ({problem}); quote a string, "
                          "close a [list]") from None


def parse_override(text: str) -> tuple[str, Any]:
    """``model.attn_dim=256`` -> ("model.attn_dim", 256). Values are read as YAML scalars."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value, e.g. train.steps=200")
    key, raw = text.split("=", 1)
    value = yaml_value(raw, f"override {text!r}") if raw.strip() else ""
    return key.strip(), value


def _nest(key: str, value: Any) -> dict[str, Any]:
    *parents, leaf = key.split(".")
    out: dict[str, Any] = {leaf: value}
    for p in reversed(parents):
        out = {p: out}
    return out


def _coerce_override(cfg: Config, key: str, value: Any) -> Any:
    """Tuple fields accept ``a,b`` on the command line; other strings stay YAML-parsed."""
    node: Any = cfg
    parts = key.split(".")
    for p in parts[:-1]:
        if not dataclasses.is_dataclass(node) or p not in _fields(type(node)):
            return value
        node = getattr(node, p)
    if dataclasses.is_dataclass(node) and parts[-1] in _fields(type(node)):
        tp = _hints(type(node))[parts[-1]]
        if typing.get_origin(tp) is tuple and not isinstance(value, (list, tuple)):
            return str(value) if value is not None else ""
    return value


def _read_yaml(path: Path) -> Any:
    if not path.exists():
        raise ConfigError(f"config file {path} does not exist")
    if not path.is_file():
        raise ConfigError(f"config file {path} is not a file (expected a YAML file)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a YAML text file (byte {e.start} is not UTF-8)") from None
    try:
        data = _yaml_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"{path}: not valid YAML{where}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections (data:, model:, train:, ...), "
                          f"got {type(data).__name__}")
    return data


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = ()) -> Config:
    """Defaults, then the YAML file, then ``key=value`` overrides, each validated."""
    cfg, sources = Config(), {}
    if path is not None:
        data = _read_yaml(Path(path))
        cfg = _apply(cfg, data, str(path), sources=sources)
    for text in overrides:
        key, value = parse_override(text)
        value = _coerce_override(cfg, key, value)
        cfg = _apply(cfg, _nest(key, value), f"override {text!r}", sources=sources)
    return validate(cfg, sources)


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists) for YAML/JSON dumps."""
    out = {}
    for name in _fields(type(cfg)):
        v = getattr(cfg, name)
        out[name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def from_dict(data: dict[str, Any], source: str = "dict") -> Config:
    sources: dict[str, str] = {}
    return validate(_apply(Config(), data, source, sources=sources), sources)


# ----------------------------------------------------------------------------- value checks
#
# Types are checked while a file or override is read; the ranges below are checked once the
# whole config is assembled (some involve two keys), before any work starts, so a bad value
# fails in a second, not after a build or an hour of training.


def _positive(v) -> bool:
    return v > 0


def _non_negative(v) -> bool:
    return v >= 0


def _unit_open(v) -> bool:  # [0, 1)
    return 0 <= v < 1


def _unit_closed(v) -> bool:  # [0, 1]
    return 0 <= v <= 1


_POSITIVE, _NON_NEGATIVE = (_positive, "> 0"), (_non_negative, ">= 0")
_UNIT_OPEN, _UNIT_CLOSED = (_unit_open, "in [0, 1)"), (_unit_closed, "in [0, 1]")

# dotted key -> (check, what is expected). A key another section adds later needs no entry to
# be type-checked; one here must exist (tests/test_bad_inputs.py checks that).
VALUE_RULES: dict[str, tuple[typing.Callable[[Any], bool], str]] = {
    "data.val_fraction": _UNIT_OPEN,
    "data.max_train_trajectories": (_non_negative, ">= 0 (0 = all)"),
    "data.num_workers": _NON_NEGATIVE,
    "data.frame_size": _POSITIVE,
    "synth.train_cities": _POSITIVE,
    "synth.walks_per_city": _POSITIVE,
    "synth.test_seen_walks_per_city": _POSITIVE,
    "synth.test_unseen_cities": _POSITIVE,
    "synth.test_unseen_walks_per_city": _POSITIVE,
    "synth.duration_s": _POSITIVE,
    "synth.d_v": _POSITIVE,
    "synth.d_t": _POSITIVE,
    "synth.city_blocks": _POSITIVE,
    "synth.landmark_spacing": _POSITIVE,
    "synth.pedestrians_per_block": _NON_NEGATIVE,
    "synth.goal_radius": _POSITIVE,
    "synth.max_instructions_per_goal": _POSITIVE,
    "synth.noisy_instruction_share": _UNIT_CLOSED,
    "synth.feature_noise": _NON_NEGATIVE,
    "synth.text_noise": _NON_NEGATIVE,
    "synth.vo_drift": _NON_NEGATIVE,
    "synth.vo_noise": _NON_NEGATIVE,
    "sampler.context": _POSITIVE,
    "sampler.pred": _POSITIVE,
    "sampler.pose_stride": _POSITIVE,
    "sampler.search_lower": _POSITIVE,
    "sampler.search_upper": _POSITIVE,
    "sampler.arrived_threshold": _NON_NEGATIVE,
    "sampler.arrived_prob": _UNIT_CLOSED,
    "sampler.input_noise": _NON_NEGATIVE,
    "sampler.min_step_scale": _POSITIVE,
    "model.attn_dim": _POSITIVE,
    "model.num_layers": _POSITIVE,
    "model.num_heads": _POSITIVE,
    "model.ff_factor": _POSITIVE,
    "model.dropout": _UNIT_OPEN,
    "model.film_blocks": _NON_NEGATIVE,
    "model.num_freqs": _POSITIVE,
    "model.baseline_dim": (_non_negative, ">= 0 (0 = the baseline's published width)"),
    "model.baseline_layers": _POSITIVE,
    "model.baseline_heads": _POSITIVE,
    "model.baseline_ff_factor": _POSITIVE,
    "model.unet_kernel": ((lambda v: v > 0 and v % 2 == 1), "an odd kernel size > 0"),
    "model.unet_step_embed": ((lambda v: v >= 4 and v % 2 == 0), "an even width >= 4"),
    "model.diffusion_steps": _POSITIVE,
    "model.goal_mask_prob": _UNIT_CLOSED,
    "model.lelan_channels": ((lambda v: v >= 16 and v % 16 == 0), "a multiple of 16 (GroupNorm of 16 channels)"),
    "model.lelan_blocks": _POSITIVE,
    "loss.w_reg": _NON_NEGATIVE,
    "loss.w_ori": _NON_NEGATIVE,
    "loss.w_arr": _NON_NEGATIVE,
    "loss.w_hall": _NON_NEGATIVE,
    "loss.w_heading": _NON_NEGATIVE,
    "loss.w_diffusion": _NON_NEGATIVE,
    "loss.w_goal": _NON_NEGATIVE,
    "loss.w_mode": _NON_NEGATIVE,
    "model.waypoint_modes": _POSITIVE,
    "optim.lr": _POSITIVE,
    "optim.weight_decay": _NON_NEGATIVE,
    "optim.warmup_steps": _NON_NEGATIVE,
    "optim.end_lr_factor": _UNIT_CLOSED,
    "optim.b1": _UNIT_OPEN,
    "optim.b2": _UNIT_OPEN,
    "optim.grad_clip": (_non_negative, ">= 0 (0 = off)"),
    "train.data_seed": ((lambda v: v >= -1), ">= -1 (-1 = train.seed)"),
    "train.decision_share": _UNIT_CLOSED,
    "train.dagger_share": _UNIT_OPEN,
    "train.batch_size": _POSITIVE,
    "train.steps": (_non_negative, ">= 0 (0 = derive from train.epochs)"),
    "train.epochs": _POSITIVE,
    "train.eval_every": (_non_negative, ">= 0 (0 = only at the end)"),
    "train.log_every": _POSITIVE,
    "train.checkpoint_every": (_non_negative, ">= 0 (0 = none)"),
    "train.stop_after": (_non_negative, ">= 0 (0 = run to the end)"),
    "train.keep_checkpoints": _POSITIVE,
    "train.fsdp": (_positive, ">= 1 (1 = params replicated on every device)"),
    "train.profile": ((lambda v: v == "" or _step_window(v) is not None),
                      "'' (off) or 'START:STOP' with 0 <= START < STOP, e.g. 100:110"),
    "dist.num_processes": (_non_negative, ">= 0 (0 = from the environment)"),
    "dist.process_id": ((lambda v: v >= -1), ">= -1 (-1 = from the environment)"),
    "eval.batch_size": _POSITIVE,
    "eval.official_batch_size": _POSITIVE,
    "eval.samples_per_goal": _POSITIVE,
    # the clips are cut at 1 frame a second: a fractional length has no whole number of frames
    "curate.traj_clip_seconds": ((lambda v: v > 0 and float(v).is_integer()), "a whole number of seconds > 0"),
    "curate.traj_rate_hz": _POSITIVE,
    "curate.gap_max_s": _POSITIVE,
    "curate.pitch_max_deg": _POSITIVE,
    "curate.pitch_quantile": ((lambda v: 0 <= v < 0.5), "in [0, 0.5)"),
    "curate.view_motion_max_deg": _POSITIVE,
    "curate.view_motion_window_s": _POSITIVE,
    "curate.view_motion_min_move": _NON_NEGATIVE,
    "curate.crowd_people": _NON_NEGATIVE,
    "curate.crowd_frames": _NON_NEGATIVE,
    "curate.detector_score_min": _UNIT_CLOSED,
    "curate.detector_input_size": _POSITIVE,
    "curate.detector_nms_iou": _UNIT_CLOSED,
    "curate.detector_person_class": _NON_NEGATIVE,
    "curate.vlm_concurrency": _POSITIVE,
    "curate.vlm_timeout_s": _POSITIVE,
    "curate.vlm_retries": _NON_NEGATIVE,
    "curate.vlm_backoff_s": _NON_NEGATIVE,
    "curate.vlm_backoff_max_s": _NON_NEGATIVE,
    "curate.vlm_max_tokens": _POSITIVE,
    "curate.vlm_temperature": _NON_NEGATIVE,
    "curate.vlm_first_frame": _NON_NEGATIVE,
    "curate.vlm_frame_stride": _POSITIVE,
    "curate.vlm_max_landmarks": _POSITIVE,
    "curate.vlm_min_confidence": _UNIT_CLOSED,
    "curate.vlm_hfov_deg": ((lambda v: 0 < v < 180), "in (0, 180)"),
    "curate.vlm_pass_max_m": _POSITIVE,
    "curate.vlm_landmark_height_m": _POSITIVE,
    "curate.vlm_walking_speed_mps": _NON_NEGATIVE,
}


def _step_window(spec: str) -> tuple[int, int] | None:
    start, sep, stop = spec.partition(":")
    if not sep or not start.strip().isdigit() or not stop.strip().isdigit():
        return None
    window = int(start), int(stop)
    return window if window[0] < window[1] else None


def profile_window(cfg: Any) -> tuple[int, int] | None:
    """``train.profile`` as (START, STOP) steps, or None when it is off."""
    return _step_window(cfg.train.profile) if cfg.train.profile else None


def _get(cfg: Any, key: str) -> Any:
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _host_port(address: str) -> bool:
    host, _, port = address.rpartition(":")
    return bool(host.strip()) and port.isdigit() and 0 < int(port) < 65536


PRECISION_DTYPES = {"f32": "float32", "bf16": "bfloat16"}  # train.precision -> model.dtype


def _resolve_precision(cfg: Config, sources: dict[str, str]) -> Config:
    """One meaning for two keys: bf16 training is bfloat16 compute. Either key set to bf16 sets
    the other; a config that sets them to different precisions is rejected."""
    precision, dtype = cfg.train.precision, cfg.model.dtype
    if PRECISION_DTYPES[precision] == dtype:
        return cfg
    if "train.precision" in sources and "model.dtype" in sources:
        raise ConfigError(f"{sources['train.precision']}: train.precision={precision!r} contradicts model.dtype="
                          f"{dtype!r} ({sources['model.dtype']}): expected model.dtype="
                          f"{PRECISION_DTYPES[precision]!r}, or set only one of the two keys")
    if "bfloat16" not in (dtype, PRECISION_DTYPES[precision]):
        return cfg
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, precision="bf16"),
                               model=dataclasses.replace(cfg.model, dtype="bfloat16"))


def validate(cfg: Config, sources: dict[str, str] | None = None) -> Config:
    """``cfg`` if every value is in range, else a ConfigError naming the key, where it was set
    (file or override) and what is expected."""
    sources = sources or {}
    cfg = _resolve_precision(cfg, sources)

    def fail(key: str, message: str) -> typing.NoReturn:
        where = sources.get(key)
        raise ConfigError(f"{where}: {message}" if where else message)

    for key, value, tp in flat_items(cfg):  # NaN and inf pass no range and mean nothing anywhere
        if tp is float and not math.isfinite(value):
            fail(key, f"{key}={value!r}: expected a finite number")
    for key, (check, expected) in VALUE_RULES.items():
        value = _get(cfg, key)
        if not check(value):
            fail(key, f"{key}={value!r}: expected {expected}")
    for key in ("data.root", "data.dataset", "data.train_split", "train.name", "train.run_dir"):
        if not str(_get(cfg, key)).strip():
            fail(key, f"{key} is empty: expected a name")
    for key in ("model.decoder_dims",):
        dims = _get(cfg, key)
        if any(d < 1 for d in dims):
            fail(key, f"{key}={list(dims)!r}: expected widths > 0")
    d, m, t, e = cfg.data, cfg.model, cfg.train, cfg.eval
    splits = d.eval_splits
    if any(not s.strip() for s in splits):
        fail("data.eval_splits", f"data.eval_splits={list(splits)!r}: expected non-empty split names")
    if len(set(splits)) != len(splits):
        fail("data.eval_splits", f"data.eval_splits={list(splits)!r}: a split is named twice")
    if d.train_split in splits:
        fail("data.eval_splits", f"data.eval_splits={list(splits)!r} holds the train split "
             f"data.train_split={d.train_split!r}: a model would be scored on its training data")
    if m.attn_dim % m.num_heads:
        fail("model.attn_dim" if "model.attn_dim" in sources else "model.num_heads",
             f"model.attn_dim={m.attn_dim} is not divisible by model.num_heads={m.num_heads}")
    if m.film_context and (m.policy != "urbannav" or m.fusion != "film" or not m.film):
        fail("model.film_context", f"model.film_context=true modulates the context frames with the FiLM blocks of "
             f"model.fusion='film' (with model.film=true), not of model.policy={m.policy!r}, "
             f"model.fusion={m.fusion!r}, model.film={m.film}; expected false")
    if m.waypoint_modes > 1 and m.policy != "urbannav":
        fail("model.waypoint_modes", f"model.waypoint_modes={m.waypoint_modes}: several paths are an option of "
             f"the UrbanNav policy, not of model.policy={m.policy!r}; expected 1")
    if m.policy != "urbannav":
        if baseline_width(m) % m.baseline_heads:
            fail("model.baseline_dim" if "model.baseline_dim" in sources else "model.baseline_heads",
                 f"model.policy={m.policy!r}: token width {baseline_width(m)} is not divisible by "
                 f"model.baseline_heads={m.baseline_heads}")
        if baseline_width(m) < 16:
            fail("model.baseline_dim", f"model.baseline_dim={m.baseline_dim}: expected >= 16 (the heads are E/4 "
                 "and E/16 wide)")
        if not m.unet_dims or any(w < 8 or w % 8 for w in m.unet_dims):
            fail("model.unet_dims", f"model.unet_dims={list(m.unet_dims)!r}: expected widths that are multiples "
                 "of 8 (GroupNorm of 8 groups)")
    if cfg.sampler.search_lower > cfg.sampler.search_upper:
        fail("sampler.search_lower", f"sampler.search_lower={cfg.sampler.search_lower} > "
             f"sampler.search_upper={cfg.sampler.search_upper}: expected lower <= upper")
    # The authors' CNN groups 16 channels per GroupNorm: every width of it must be a multiple.
    for key, widths in (("model.image_channels", (m.image_channels,)), ("model.image_widths", m.image_widths)):
        if not widths or any(w < 16 or w % 16 for w in widths):
            fail(key, f"{key}={widths[0] if key.endswith('channels') else list(widths)!r}: expected "
                      "multiples of 16 (the film_image CNN's GroupNorm has 16 channels a group)")
    if m.image_blocks < 1 or m.image_size < 8:
        fail("model.image_blocks" if m.image_blocks < 1 else "model.image_size",
             f"model.image_blocks={m.image_blocks}, model.image_size={m.image_size}: expected >= 1 block "
             "and an image of at least 8 pixels")
    if cfg.optim.authors_t_max < 1:
        fail("optim.authors_t_max", f"optim.authors_t_max={cfg.optim.authors_t_max}: expected a positive T_max")
    dist = cfg.dist
    if dist.coordinator_address and not _host_port(dist.coordinator_address):
        fail("dist.coordinator_address", f"dist.coordinator_address={dist.coordinator_address!r}: expected "
             "host:port of process 0, e.g. 10.0.0.1:1234")
    if dist.num_processes and dist.process_id >= dist.num_processes:
        fail("dist.process_id", f"dist.process_id={dist.process_id}: expected < dist.num_processes="
             f"{dist.num_processes}")
    if (t.dagger_share > 0) != bool(t.dagger_samples.strip()):
        key = "train.dagger_share" if t.dagger_share > 0 else "train.dagger_samples"
        fail(key, f"train.dagger_share={t.dagger_share} with train.dagger_samples={t.dagger_samples!r}: expected "
             "both set (a share > 0 and the .npz of urbannav dagger) or neither")
    if t.dagger_samples.strip() and m.fusion == "film_image" and m.policy == "urbannav":
        fail("train.dagger_samples", "train.dagger_samples holds features only, and model.fusion='film_image' reads "
             "the current frame's pixels; expected a feature fusion or no recorded samples")
    for key, names in (("train.controls", t.controls), ("eval.baselines", e.baselines)):
        if len(set(names)) != len(names):
            fail(key, f"{key}={list(names)!r}: a name is given twice")
    return cfg


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def help_text(cfg: Config) -> str:
    """Every key with its current default and type, for ``train.py --help``."""
    rows = [(k, repr(list(v)) if isinstance(v, tuple) else repr(v), _type_name(t)) for k, v, t in flat_items(cfg)]
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    return "\n".join(f"  {k:<{w0}}  {v:<{w1}}  {t}" for k, v, t in rows)
