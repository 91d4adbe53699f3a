"""The whole config (``Config``, one section per concern) and the walks over its fields: every
leaf, the resumable keys, the range rules beside the fields."""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

from urbannav_jax.config.curate import CurateConfig
from urbannav_jax.config.data import DataConfig, SamplerConfig, SynthConfig
from urbannav_jax.config.evaluation import EvalConfig
from urbannav_jax.config.fields import Rule
from urbannav_jax.config.model import ModelConfig
from urbannav_jax.config.sim import SimConfig
from urbannav_jax.config.training import DistConfig, LossConfig, OptimConfig, TrainConfig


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
    sim: SimConfig = field(default_factory=SimConfig)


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


def value_rules(cls: type | None = None, prefix: str = "") -> dict[str, Rule]:
    """{dotted key: its range rule} for every field that carries one (``knob(default, rule)``)."""
    cls = Config if cls is None else cls
    rules: dict[str, Rule] = {}
    hints = _hints(cls)
    for name, f in _fields(cls).items():
        key = f"{prefix}{name}"
        if dataclasses.is_dataclass(hints[name]):
            rules |= value_rules(hints[name], key + ".")
        elif "rule" in f.metadata:
            rules[key] = f.metadata["rule"]
    return rules


def owned_keys(cfg: Any, prefix: str = "") -> list[tuple[str, Any, Any, str]]:
    """(dotted key, value, default, owning project) for every field a research project owns."""
    out = []
    for name, f in _fields(type(cfg)).items():
        value, key = getattr(cfg, name), f"{prefix}{name}"
        if dataclasses.is_dataclass(value):
            out.extend(owned_keys(value, key + "."))
        elif "owner" in f.metadata:
            out.append((key, value, f.default, f.metadata["owner"]))
    return out
