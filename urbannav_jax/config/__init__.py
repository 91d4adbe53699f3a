"""The one config system: typed dataclasses, YAML files, dotted ``key=value`` overrides.

One module per concern: ``data`` (stores, the embedded benchmark, the sampler), ``model``,
``training`` (losses, optimizer, loop, processes), ``evaluation``, ``curate``, ``sim`` (the
closed loop); ``fields`` is what a
field carries beside its default (its range rule, whether a resume may change it), ``schema`` the
whole ``Config`` and the walks over it, ``loading`` files and overrides, ``validation`` the
checks across fields. Everything is importable from here.

Dataclass defaults are the authors' values (see docs/REFERENCE.md) wherever the authors
have one; a YAML file under ``configs/`` overrides a subset and documents how to launch it.
Every key is validated: an unknown key or a value of the wrong type is an error that names
the key, the source (file or command line) and what was expected.

This package imports nothing heavy (no jax): ``train.py --help`` must answer at once.
"""

from urbannav_jax.config.curate import CurateConfig
from urbannav_jax.config.data import DataConfig, SamplerConfig, SynthConfig
from urbannav_jax.config.evaluation import BASELINES, Baseline, EvalConfig
from urbannav_jax.config.fields import ConfigError, Rule, knob
from urbannav_jax.config.loading import (
    coerce,
    dump_yaml,
    from_dict,
    help_text,
    load_config,
    parse_override,
    to_dict,
    yaml_value,
)
from urbannav_jax.config.model import PUBLISHED_BASELINE_WIDTH, ModelConfig, baseline_width
from urbannav_jax.config.schema import Config, flat_items, owned_keys, resumable_keys, value_rules
from urbannav_jax.config.sim import PEDESTRIAN_RULES, SimConfig
from urbannav_jax.config.training import (
    CONTROLS,
    BestMetric,
    Control,
    DistConfig,
    LossConfig,
    OptimConfig,
    TrainConfig,
    profile_window,
)
from urbannav_jax.config.validation import PRECISION_DTYPES, validate

__all__ = [
    "BASELINES", "Baseline", "BestMetric", "CONTROLS", "Config", "ConfigError", "Control", "CurateConfig",
    "DataConfig", "DistConfig", "EvalConfig", "LossConfig", "ModelConfig", "OptimConfig", "PRECISION_DTYPES",
    "PEDESTRIAN_RULES", "PUBLISHED_BASELINE_WIDTH", "Rule", "SamplerConfig", "SimConfig", "SynthConfig",
    "TrainConfig", "baseline_width", "coerce",
    "dump_yaml", "flat_items", "from_dict", "help_text", "knob", "load_config", "parse_override", "profile_window",
    "owned_keys", "resumable_keys", "to_dict", "validate", "value_rules", "yaml_value",
]
