"""The one config system: typed dataclasses, YAML files, dotted ``key=value`` overrides.

Dataclass defaults are the authors' values (SPEC sections 3, 5 and 7) wherever the authors
have one; a YAML file under ``configs/`` overrides a subset and documents how to launch it.
Every key is validated: an unknown key or a value of the wrong type is an error that names
the key, the source (file or command line) and what was expected.

This module imports nothing heavy (no jax): ``train.py --help`` must answer at once.
"""

from __future__ import annotations

import dataclasses
import difflib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml


class ConfigError(ValueError):
    """A config file or override that does not fit the schema."""


@dataclass(frozen=True)
class DataConfig:
    root: str = "data"  # directory that holds the feature stores
    dataset: str = "urbannav_synth"  # store name under root; "urbannav_synth" is built on demand
    train_split: str = "train"
    eval_splits: tuple[str, ...] = ("test_seen", "test_unseen")
    val_fraction: float = 0.1  # authors: 90% of the shuffled train list trains, 10% validates
    val_seed: int = 0
    eval_seed: int = 0  # seed of the fixed evaluation set stored beside each store
    max_train_trajectories: int = 0  # 0 = all; the data-scaling check trains on a prefix
    num_workers: int = 0  # Grain multiprocessing workers (0 = main process)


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
    """SPEC section 3, the authors' sampler."""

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
    """SPEC section 4. Feature widths come from the data, not from here."""

    fusion: Literal["film", "mlp", "cross_attention"] = "film"
    attn_dim: int = 1024
    num_layers: int = 4
    num_heads: int = 8
    ff_factor: int = 4
    dropout: float = 0.0
    film: bool = True  # False: the current observation enters unmodulated (Table 3 ablation)
    film_blocks: int = 2  # residual FiLM blocks on the current CLS feature (models/layers.py FiLM)
    hallucination: bool = True  # False: no feature-hallucination head or loss (Table 3 ablation)
    pose_token: bool = False  # film/cross_attention: append the past-pose token (mlp always has it)
    num_freqs: int = 6  # polar/Fourier embedding of the past poses
    fusion_norm: Literal["batch", "layer"] = "batch"  # authors: BatchNorm in the fusion MLP
    decoder_dims: tuple[int, ...] = (256, 128, 64, 32)
    orientation_head: bool = True
    dtype: Literal["float32", "bfloat16"] = "float32"  # compute dtype; params stay float32


@dataclass(frozen=True)
class LossConfig:
    """SPEC section 5. Defaults: the authors' code and training config."""

    w_reg: float = 1.0
    w_ori: float = 5.0
    w_arr: float = 1.0
    w_hall: float = 0.1
    w_heading: float = 1.0  # orientation head vs GT motion headings; 0 = the authors' loss exactly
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


@dataclass(frozen=True)
class TrainConfig:
    name: str = "urbannav"
    run_dir: str = "runs"  # the run goes to <run_dir>/<name>
    seed: int = 0
    batch_size: int = 16  # global batch
    steps: int = 0  # 0 = derive from epochs
    epochs: float = 100.0
    eval_every: int = 0  # validation every N steps; 0 = only at the end
    log_every: int = 50
    checkpoint_every: int = 0  # 0 = no intermediate checkpoints
    stop_after: int = 0  # stop at this step with a checkpoint (a time-boxed job); rerun to resume
    text_blind: bool = False  # zero the instruction features (the text-blind control)
    controls: tuple[str, ...] = ()  # the main job also trains these controls: "text_blind"
    progress: bool = True


@dataclass(frozen=True)
class EvalConfig:
    mode: Literal["exact", "official"] = "exact"
    batch_size: int = 256
    official_batch_size: int = 16  # the authors' test loader: batch 16, drop_last
    samples_per_goal: int = 1  # evaluation tuples drawn per (trajectory, goal)
    baselines: tuple[str, ...] = ("constant_velocity",)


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


def _apply(cfg: Any, updates: dict[str, Any], source: str, prefix: str = "") -> Any:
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
            changes[name] = _apply(current, value, source, key + ".")
        else:
            changes[name] = _coerce(value, hints[name], f"{source}: {key}")
    return dataclasses.replace(cfg, **changes)


def parse_override(text: str) -> tuple[str, Any]:
    """``model.attn_dim=256`` -> ("model.attn_dim", 256). Values are read as YAML scalars."""
    if "=" not in text:
        raise ConfigError(f"override {text!r}: expected key=value, e.g. train.steps=200")
    key, raw = text.split("=", 1)
    value = yaml.safe_load(raw) if raw.strip() else ""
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


def load_config(path: str | Path | None = None, overrides: typing.Sequence[str] = ()) -> Config:
    """Defaults, then the YAML file, then ``key=value`` overrides, each validated."""
    cfg = Config()
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"config file {path} does not exist")
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ConfigError(f"{path}: not valid YAML: {e}") from None
        cfg = _apply(cfg, data, str(path))
    for text in overrides:
        key, value = parse_override(text)
        value = _coerce_override(cfg, key, value)
        cfg = _apply(cfg, _nest(key, value), f"override {text!r}")
    return cfg


def to_dict(cfg: Any) -> dict[str, Any]:
    """Plain nested dict (tuples as lists) for YAML/JSON dumps."""
    out = {}
    for name in _fields(type(cfg)):
        v = getattr(cfg, name)
        out[name] = to_dict(v) if dataclasses.is_dataclass(v) else (list(v) if isinstance(v, tuple) else v)
    return out


def from_dict(data: dict[str, Any], source: str = "dict") -> Config:
    return _apply(Config(), data, source)


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def help_text(cfg: Config) -> str:
    """Every key with its current default and type, for ``train.py --help``."""
    rows = [(k, repr(list(v)) if isinstance(v, tuple) else repr(v), _type_name(t)) for k, v, t in flat_items(cfg)]
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    return "\n".join(f"  {k:<{w0}}  {v:<{w1}}  {t}" for k, v, t in rows)
