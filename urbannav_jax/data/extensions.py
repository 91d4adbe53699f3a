"""The training stream's extension points, which research projects fill; the core names none of
them (docs/ARCHITECTURE.md, "Extension points").

- ``StartRule``: re-draws a sample's start after the sampler's own draws, with draws of its own
  from the sample's generator (the grounding project's decision windows).
- ``MixedSource``: whole samples from elsewhere that take ``share`` of the stream's rows (the
  grounding project's recorded closed-loop states).

A project registers a factory with ``register_stream_extension``: given the config and the
training store, it returns its extension, or None when the config does not ask for it.
``stream_extensions`` asks every registered factory. Projects are found through the
``urbannav_jax.projects`` entry-point group (pyproject.toml), imported on the first call, so a
config that asks for a project's feature never runs without it: each key a project owns says so
(``knob(..., owner=...)``), and a key set away from its default whose owner is not installed is
refused in one line.
"""

from __future__ import annotations

import abc
import importlib
import importlib.metadata
from collections.abc import Callable

import numpy as np

from urbannav_jax.config import Config, owned_keys
from urbannav_jax.data.sampling import SampleSpec
from urbannav_jax.data.store import FeatureStore

MIXED_INDEX = -2  # Batch.index of a row from a MixedSource (-1 is padding)
ENTRY_POINTS = "urbannav_jax.projects"


class StartRule(abc.ABC):
    """Changes the start of a drawn sample."""

    @abc.abstractmethod
    def __call__(self, spec: SampleSpec, rng: np.random.Generator) -> SampleSpec:
        """``spec``, or it with another start; draws only from ``rng``, the sample's own generator
        (after the sampler's draws and before its input noise), so that the stream stays a
        function of (seed, element)."""


class MixedSource(abc.ABC):
    """Whole samples (the fields of ``batch.SAMPLE_FIELDS``) that take ``share`` of the stream's
    rows, visited in their own endless permuted order, with the sampler's input noise on their
    past; their rows carry ``Batch.index = MIXED_INDEX``."""

    share: float
    where: str  # what to name in an error (the config key and file)

    @abc.abstractmethod
    def __len__(self) -> int:
        ...

    @abc.abstractmethod
    def rows(self, order: np.ndarray) -> dict[str, np.ndarray]:
        """The samples at ``order``: {field: (len(order), ...)} in the store's dtypes."""


StreamExtension = StartRule | MixedSource
Factory = Callable[[Config, FeatureStore], StreamExtension | None]

_FACTORIES: dict[str, Factory] = {}
_loaded = False


def register_stream_extension(name: str, factory: Factory) -> None:
    """Called by a project when it is imported; ``name`` names the extension (``project.what``)."""
    _FACTORIES[name] = factory


def load_projects() -> tuple[str, ...]:
    """Imports every installed project once (the ``urbannav_jax.projects`` entry points); their names."""
    global _loaded
    if not _loaded:
        for ep in importlib.metadata.entry_points(group=ENTRY_POINTS):
            importlib.import_module(ep.value)
        _loaded = True
    return tuple(ep.name for ep in importlib.metadata.entry_points(group=ENTRY_POINTS))


def stream_extensions(cfg: Config, store: FeatureStore) -> list[StreamExtension]:
    """Every installed project's extension of the training stream under ``cfg`` (each factory
    checks its own inputs, before any training)."""
    check_owners(cfg)
    return [e for e in (f(cfg, store) for f in _FACTORIES.values()) if e is not None]


def check_owners(cfg: Config) -> None:
    """A key a project owns, set away from its default while that project is not installed, is an
    error: the run would silently leave out what it asks for."""
    installed = set(load_projects())
    for key, value, default, owner in owned_keys(cfg):
        if owner not in installed and value != default:
            raise ValueError(f"{key}={value!r}: this key belongs to the {owner!r} project, which is not installed; "
                             f"expected `pip install -e .` from the repository (it registers the "
                             f"{ENTRY_POINTS!r} entry points), or {key}={default!r}")
