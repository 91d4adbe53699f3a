"""The model families ``model.policy`` can name besides ``urbannav``: the extension point through
which the paper's baselines (``models/baselines.py``) and any research model plug into the
policy's functional boundary, so ``models/policy.py`` names none of them.

A family registers ``init(rng, obs, text, pred, cfg) -> variables`` and
``forward(variables, obs, text, cfg, *, train, rng, waypoints=None) -> Outputs``; ``policy.init``,
``policy.apply`` and ``policy.forward`` hand every other ``model.policy`` to it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple


class Family(NamedTuple):
    init: Callable[..., dict[str, Any]]
    forward: Callable[..., Any]


_FAMILIES: dict[str, Family] = {}


def register(name: str, init: Callable[..., dict[str, Any]], forward: Callable[..., Any]) -> None:
    if name == "urbannav" or name in _FAMILIES:
        raise ValueError(f"model.policy={name!r} is already registered")
    _FAMILIES[name] = Family(init, forward)


def names() -> tuple[str, ...]:
    return tuple(_FAMILIES)


def family(name: str) -> Family:
    try:
        return _FAMILIES[name]
    except KeyError:
        known = ", ".join(("urbannav", *_FAMILIES))
        raise ValueError(f"model.policy: expected one of {known}, got {name!r}") from None
