"""A frozen encoder at run time: parameters on the device, one jitted forward, fixed batch shapes.

Inputs are cut into batches of exactly ``batch_size`` rows (the last one zero-padded), so jit
compiles once per input shape, not once per ragged tail.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from urbannav_jax.encoders.hf_checkpoint import CheckpointError

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
T = TypeVar("T")


def parse_dtype(dtype: str) -> Any:
    if dtype not in DTYPES:
        raise ValueError(f"encoder dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    return DTYPES[dtype]


def check_params(module: nn.Module, params: dict, *example_inputs: Any) -> None:
    """The mapped checkpoint must fill exactly the parameter tree the module declares."""
    expected = jax.eval_shape(module.init, jax.random.key(0), *example_inputs)["params"]
    flat_expected = {"/".join(k): v.shape for k, v in traverse_util.flatten_dict(expected).items()}
    flat_got = {"/".join(k): np.shape(v) for k, v in traverse_util.flatten_dict(params).items()}
    if flat_expected != flat_got:
        missing = sorted(set(flat_expected) - set(flat_got))
        extra = sorted(set(flat_got) - set(flat_expected))
        wrong = sorted(k for k in set(flat_expected) & set(flat_got) if flat_expected[k] != flat_got[k])
        raise CheckpointError(
            f"{type(module).__name__}: mapped parameters do not fit the module "
            f"(missing {missing[:5]}, unexpected {extra[:5]}, wrong shape {wrong[:5]})"
        )


class FrozenParams:
    """Fixed parameters cast to the compute dtype, and the functions jitted over them.

    The parameters go to the device on the first call, so building an encoder only to read its
    ``name`` and ``dim`` costs no device memory. In float32 the matmuls run at full precision:
    on GPUs the default would use TF32 and miss the 1e-4 parity with the PyTorch reference.
    """

    def __init__(self, params: dict, dtype: Any, sharding: jax.sharding.Sharding | None = None):
        self.dtype = dtype
        self._host = jax.tree.map(lambda a: np.asarray(a).astype(dtype), params)
        self._device: dict | None = None
        self._sharding = sharding  # e.g. replicated over a data-parallel mesh; None: the default device
        self._precision = "highest" if dtype == jnp.float32 else None

    @property
    def params(self) -> dict:
        if self._device is None:
            self._device, self._host = jax.device_put(self._host, self._sharding), None
        return self._device

    def jit(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        """``fn(params, *inputs)`` jitted; the returned callable takes ``*inputs`` only."""
        jitted = jax.jit(fn)

        def call(*inputs: Any) -> Any:
            if self._precision is None:
                return jitted(self.params, *inputs)
            with jax.default_matmul_precision(self._precision):
                return jitted(self.params, *inputs)

        return call


def run_batched(
    fn: Callable[[np.ndarray], Any],
    inputs: np.ndarray,
    batch_size: int,
    prepare: Callable[[np.ndarray], np.ndarray] | None = None,
) -> tuple[np.ndarray | None, ...]:
    """``fn`` over ``inputs`` in padded batches of ``batch_size`` rows; outputs as float32 NumPy.

    ``fn`` returns a tuple of arrays (``None`` entries pass through as ``None``). ``prepare``
    maps a host chunk before padding (e.g. resizing and cropping frames).
    """
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    if len(inputs) == 0:
        raise ValueError("no inputs to encode")

    def padded_batches() -> Iterator[tuple[np.ndarray, int]]:
        for start in range(0, len(inputs), batch_size):
            chunk = inputs[start : start + batch_size]
            if prepare is not None:
                chunk = prepare(chunk)
            n = len(chunk)
            if n < batch_size:
                chunk = np.concatenate([chunk, np.zeros((batch_size - n, *chunk.shape[1:]), chunk.dtype)])
            yield chunk, n

    done = [_to_host(out, n) for out, n in dispatch_ahead(fn, padded_batches())]
    return tuple(None if parts[0] is None else np.concatenate(parts) for parts in zip(*done))


def dispatch_ahead(fn: Callable[[Any], Any], batches: Iterable[tuple[Any, T]]) -> Iterator[tuple[Any, T]]:
    """``(fn(x), tag)`` for each ``(x, tag)`` of ``batches``, each yielded once the next batch is dispatched.

    ``fn`` dispatches asynchronously, so the device runs batch i while the host prepares batch
    i + 1 (drawing it from ``batches``) and the caller fetches batch i - 1: at most two batches
    of outputs live on the device.
    """
    pending: tuple[Any, T] | None = None
    for x, tag in batches:
        out = fn(x)
        if pending is not None:
            yield pending
        pending = (out, tag)
    if pending is not None:
        yield pending


def _to_host(out: tuple[Any, ...], n: int) -> tuple[np.ndarray | None, ...]:
    return tuple(None if o is None else np.asarray(o[:n], np.float32) for o in out)
