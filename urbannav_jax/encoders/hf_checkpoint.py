"""Hugging Face checkpoint directories read without torch: ``config.json`` and safetensors.

A checkpoint directory is what ``save_pretrained`` writes: ``config.json`` plus either one
``model.safetensors`` or the shards listed in ``model.safetensors.index.json``. Tensors are read
one at a time, on demand, so loading the text tower of a full CLIP checkpoint never reads the
vision weights. Nothing here touches the network.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from safetensors import safe_open

from urbannav_jax.errors import UserError

CONFIG_FILE = "config.json"
SINGLE_FILE = "model.safetensors"
INDEX_FILE = "model.safetensors.index.json"


class CheckpointError(UserError, ValueError):
    """A checkpoint directory that lacks a file, a config field or a weight, or holds another model."""


def checkpoint_dir(path: str | Path) -> Path:
    directory = Path(path).expanduser()
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: not a directory (expected a save_pretrained checkpoint directory)")
    return directory


def read_config(directory: Path) -> dict[str, Any]:
    """The parsed ``config.json`` of a checkpoint directory."""
    file = directory / CONFIG_FILE
    if not file.is_file():
        raise CheckpointError(f"{file}: missing (every Hugging Face checkpoint directory has a config.json)")
    try:
        config = json.loads(file.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{file}: not valid JSON: {e}") from None
    if not isinstance(config, dict):
        raise CheckpointError(f"{file}: expected a JSON object, got {type(config).__name__}")
    return config


def check_model_type(config: dict[str, Any], accepted: Sequence[str], directory: Path) -> str:
    model_type = config.get("model_type")
    if model_type not in accepted:
        raise CheckpointError(
            f"{directory / CONFIG_FILE}: model_type is {model_type!r}, expected one of {list(accepted)}"
        )
    return model_type


def config_error(directory: Path, field: str, expected: str, got: Any) -> CheckpointError:
    return CheckpointError(f"{directory / CONFIG_FILE}: field {field!r} must be {expected}, got {got!r}")


def _open_safetensors(file: Path):
    """``safe_open`` whose failure names the file (safetensors says only "header too large")."""
    try:
        return safe_open(file, framework="np")
    except Exception as e:
        raise CheckpointError(f"{file}: not a readable safetensors file ({e}): expected the "
                              "model.safetensors that save_pretrained writes; download it again") from None


class SafetensorsWeights:
    """Lazy name -> tensor access over the safetensors files of one checkpoint directory.

    Resolution order: the shard index if there is one, else ``model.safetensors``, else every
    ``*.safetensors`` file in the directory (a tensor name found in two files is an error).
    """

    def __init__(self, directory: Path):
        self.directory = directory
        self._file_of = self._index(directory)

    @staticmethod
    def _index(directory: Path) -> dict[str, Path]:
        index = directory / INDEX_FILE
        if index.is_file():
            try:
                weight_map = json.loads(index.read_text())["weight_map"]
            except (json.JSONDecodeError, KeyError, TypeError) as e:
                raise CheckpointError(f"{index}: expected JSON with a 'weight_map' object ({e})") from None
            if not isinstance(weight_map, dict) or not all(isinstance(v, str) for v in weight_map.values()):
                raise CheckpointError(f"{index}: 'weight_map' must map tensor names to shard file names")
            file_of = {name: directory / shard for name, shard in weight_map.items()}
            for shard in sorted(set(file_of.values())):
                if not shard.is_file():
                    raise CheckpointError(f"{index}: lists shard {shard.name}, which is missing from {directory}")
            return file_of
        single = directory / SINGLE_FILE
        files = [single] if single.is_file() else sorted(directory.glob("*.safetensors"))
        if not files:
            others = sorted(p.name for p in directory.glob("*.bin")) + sorted(p.name for p in directory.glob("*.pt*"))
            hint = f" (found {others}: re-save with save_pretrained(safe_serialization=True))" if others else ""
            raise CheckpointError(f"{directory}: no {SINGLE_FILE}, {INDEX_FILE} or other *.safetensors file{hint}")
        file_of: dict[str, Path] = {}
        for file in files:
            with _open_safetensors(file) as f:
                for name in f.keys():
                    if name in file_of:
                        raise CheckpointError(
                            f"{directory}: tensor {name!r} is in both {file_of[name].name} and {file.name}")
                    file_of[name] = file
        return file_of

    @property
    def files(self) -> list[str]:
        return sorted({p.name for p in self._file_of.values()})

    def keys(self) -> list[str]:
        return sorted(self._file_of)

    def __contains__(self, name: str) -> bool:
        return name in self._file_of

    def first_present(self, names: Iterable[str]) -> str | None:
        return next((n for n in names if n in self._file_of), None)

    def get(self, name: str, shape: tuple[int, ...] | None = None) -> np.ndarray:
        """The tensor ``name`` as float32, its shape checked against ``shape`` when given."""
        file = self._file_of.get(name)
        if file is None:
            raise CheckpointError(f"{self.directory}: weight {name!r} not found in {', '.join(self.files)}")
        with _open_safetensors(file) as f:
            try:
                array = f.get_tensor(name)
            except Exception as e:  # a file cut short after its header
                raise CheckpointError(f"{file}: weight {name!r} cannot be read ({e}): the file is "
                                      "truncated or damaged; download it again") from None
        if shape is not None and tuple(array.shape) != tuple(shape):
            raise CheckpointError(
                f"{file}: weight {name!r} has shape {tuple(array.shape)}, expected {tuple(shape)} from {CONFIG_FILE}"
            )
        # Weights may be stored as float16 or bfloat16; the encoder casts to its compute dtype later.
        return np.asarray(array, dtype=np.float32)

    def get_any(self, names: Sequence[str], shape: tuple[int, ...] | None = None) -> np.ndarray:
        """The first of ``names`` present (checkpoint layouts of different transformers versions)."""
        found = self.first_present(names)
        if found is None:
            raise CheckpointError(
                f"{self.directory}: weight {names[0]!r} not found in {', '.join(self.files)}"
                + (f" (also tried {list(names[1:])})" if len(names) > 1 else "")
            )
        return self.get(found, shape)
