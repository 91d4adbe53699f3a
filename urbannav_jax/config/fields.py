"""What every config field may carry beside its default: its range rule and whether a resumed
run may change it (``knob``), and the error every bad config value raises."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, NamedTuple

from urbannav_jax.errors import UserError


class ConfigError(UserError, ValueError):
    """A config file or override that does not fit the schema."""


class Rule(NamedTuple):
    """A field's range: ``check(value)`` holds for every value it accepts, ``expected`` says which."""

    check: typing.Callable[[Any], bool]
    expected: str


def knob(default: Any, rule: Rule | None = None, *, resumable: bool = False, owner: str = "") -> Any:
    """A config field: its default, its range rule (checked by ``validate``, with the same one-line
    error wherever the value came from), ``resumable`` for a key that changes how a run is
    watched, paced, placed or scored, not what it trains (``resumable_keys()`` lists them), and
    ``owner``, the research project that gives the key its effect (``owned_keys()``): a run that
    sets it without that project installed is refused (``data/extensions.py``)."""
    metadata = {**({"rule": rule} if rule else {}), **({"resumable": True} if resumable else {}),
                **({"owner": owner} if owner else {})}
    return dataclasses.field(default=default, metadata=metadata)


def _positive(v) -> bool:
    return v > 0


def _non_negative(v) -> bool:
    return v >= 0


POSITIVE = Rule(_positive, "> 0")
NON_NEGATIVE = Rule(_non_negative, ">= 0")
UNIT_OPEN = Rule(lambda v: 0 <= v < 1, "in [0, 1)")
UNIT_CLOSED = Rule(lambda v: 0 <= v <= 1, "in [0, 1]")


def non_negative(zero_means: str) -> Rule:
    """``>= 0``, where 0 has a meaning of its own (``"0 = all"``)."""
    return Rule(_non_negative, f">= 0 ({zero_means})")


def at_least(low: int, low_means: str) -> Rule:
    return Rule(lambda v: v >= low, f">= {low} ({low_means})")
