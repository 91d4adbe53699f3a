"""Reading a config: YAML files, then dotted ``key=value`` overrides, each value type-checked as
it is read (lossless conversions only), then the whole config validated; and writing it back."""

from __future__ import annotations

import dataclasses
import difflib
import re
import types
import typing
from pathlib import Path
from typing import Any, Literal

import yaml

from urbannav_jax.config.fields import ConfigError
from urbannav_jax.config.schema import Config, _fields, _hints, _type_name, flat_items
from urbannav_jax.config.validation import validate


def coerce(value: Any, tp: Any, where: str) -> Any:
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
        return tuple(coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value))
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


def _moved_keys(cls: type, updates: dict[str, Any], source: str, prefix: str) -> dict[str, Any]:
    """``updates`` with the keys a section has moved (its ``LEGACY_KEYS``: old name -> dotted new
    path within the section) put where they are now, so older configs and run directories load."""
    legacy = getattr(cls, "LEGACY_KEYS", {})
    if not any(k in legacy for k in updates):
        return updates
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in updates.items() if k not in legacy}
    for name, value in updates.items():
        if name not in legacy:
            continue
        *parents, leaf = legacy[name].split(".")
        node = out
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                break
        if not isinstance(node, dict) or leaf in node:
            raise ConfigError(f"{source}: {prefix}{name} is the old name of {prefix}{legacy[name]}; set one of them")
        node[leaf] = value
    return out


def _apply(cfg: Any, updates: dict[str, Any], source: str, prefix: str = "",
           sources: dict[str, str] | None = None) -> Any:
    """Return ``cfg`` with a nested mapping of updates applied, validating every key."""
    if not isinstance(updates, dict):
        raise ConfigError(f"{source}: section {prefix.rstrip('.') or '<top>'} must be a mapping")
    updates = _moved_keys(type(cfg), updates, source, prefix)
    fields, hints, changes = _fields(type(cfg)), _hints(type(cfg)), {}
    for name, value in updates.items():
        key = f"{prefix}{name}"
        if name not in fields:
            raise ConfigError(f"{source}: unknown key {key!r}{_suggest(name, fields)}")
        current = getattr(cfg, name)
        if dataclasses.is_dataclass(current):
            changes[name] = _apply(current, value, source, key + ".", sources)
        else:
            changes[name] = coerce(value, hints[name], f"{source}: {key}")
            if sources is not None:
                sources[key] = source
    try:
        return dataclasses.replace(cfg, **changes)
    except ConfigError as e:  # a section that checks its own ranges when built (``SimConfig``)
        raise ConfigError(f"{source}: {e}") from None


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


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False)


def help_text(cfg: Config) -> str:
    """Every key with its current default and type, for ``train.py --help``."""
    rows = [(k, repr(list(v)) if isinstance(v, tuple) else repr(v), _type_name(t)) for k, v, t in flat_items(cfg)]
    w0, w1 = max(len(r[0]) for r in rows), max(len(r[1]) for r in rows)
    return "\n".join(f"  {k:<{w0}}  {v:<{w1}}  {t}" for k, v, t in rows)
