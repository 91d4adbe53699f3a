"""The ranges of a whole config, checked once it is assembled (some involve two keys), before
any work starts, so a bad value fails in a second, not after a build or an hour of training. Each
field's own range is its rule (``knob``); the checks across fields are here."""

from __future__ import annotations

import dataclasses
import math
import typing
from typing import Any

from urbannav_jax.config.data import DataConfig
from urbannav_jax.config.fields import ConfigError
from urbannav_jax.config.model import ModelConfig, baseline_width
from urbannav_jax.config.schema import Config, flat_items, value_rules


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
    for key, (check, expected) in value_rules().items():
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
    _check_splits(cfg.data, fail)
    _check_model(cfg.model, sources, fail)
    if cfg.sampler.search_lower > cfg.sampler.search_upper:
        fail("sampler.search_lower", f"sampler.search_lower={cfg.sampler.search_lower} > "
             f"sampler.search_upper={cfg.sampler.search_upper}: expected lower <= upper")
    _check_run(cfg, fail)
    return cfg


Fail = typing.Callable[[str, str], typing.NoReturn]


def _check_splits(d: DataConfig, fail: Fail) -> None:
    splits = d.eval_splits
    if any(not s.strip() for s in splits):
        fail("data.eval_splits", f"data.eval_splits={list(splits)!r}: expected non-empty split names")
    if len(set(splits)) != len(splits):
        fail("data.eval_splits", f"data.eval_splits={list(splits)!r}: a split is named twice")
    if d.train_split in splits:
        fail("data.eval_splits", f"data.eval_splits={list(splits)!r} holds the train split "
             f"data.train_split={d.train_split!r}: a model would be scored on its training data")


def _check_model(m: ModelConfig, sources: dict[str, str], fail: Fail) -> None:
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
        b = m.baseline
        if baseline_width(m) % b.heads:
            fail("model.baseline.dim" if "model.baseline.dim" in sources else "model.baseline.heads",
                 f"model.policy={m.policy!r}: token width {baseline_width(m)} is not divisible by "
                 f"model.baseline.heads={b.heads}")
        if baseline_width(m) < 16:
            fail("model.baseline.dim", f"model.baseline.dim={b.dim}: expected >= 16 (the heads are E/4 "
                 "and E/16 wide)")
        if not b.unet_dims or any(w < 8 or w % 8 for w in b.unet_dims):
            fail("model.baseline.unet_dims", f"model.baseline.unet_dims={list(b.unet_dims)!r}: expected widths "
                 "that are multiples of 8 (GroupNorm of 8 groups)")
    # The authors' CNN groups 16 channels per GroupNorm: every width of it must be a multiple.
    for key, widths in (("model.image_channels", (m.image_channels,)), ("model.image_widths", m.image_widths)):
        if not widths or any(w < 16 or w % 16 for w in widths):
            fail(key, f"{key}={widths[0] if key.endswith('channels') else list(widths)!r}: expected "
                      "multiples of 16 (the film_image CNN's GroupNorm has 16 channels a group)")
    if m.image_blocks < 1 or m.image_size < 8:
        fail("model.image_blocks" if m.image_blocks < 1 else "model.image_size",
             f"model.image_blocks={m.image_blocks}, model.image_size={m.image_size}: expected >= 1 block "
             "and an image of at least 8 pixels")


def _check_run(cfg: Config, fail: Fail) -> None:
    """The optimizer, the processes, the recorded samples and the named controls."""
    t, m, e = cfg.train, cfg.model, cfg.eval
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
