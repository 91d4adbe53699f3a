"""Processes, the device mesh and host <-> device transfer: data parallel, optionally with FSDP.

The mesh is 2-D, ``("data", "fsdp")``: the batch is split over every device (``P(("data",
"fsdp"))``), params and Adam moments over the ``fsdp`` axis only (``train.fsdp``; 1 = every
device holds all of them, plain data parallel). jit inserts the gradient reduction, the param
all-gathers and BatchNorm's cross-device statistics itself. One code path serves one CPU, eight
fake CPU devices and several hosts: each process feeds its own rows of the global batch and
``make_array_from_process_local_data`` stitches the global array.

Several processes (a TPU pod, a SLURM job) find each other through ``initialize(cfg.dist)``,
which the train command calls before anything else touches JAX.
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from urbannav_jax.config import DistConfig
from urbannav_jax.errors import UserError

AXES = ("data", "fsdp")
# Arrays smaller than this stay replicated under FSDP: sharding them saves nothing worth an all-gather.
MIN_FSDP_SIZE = 2**14
ENV = {"coordinator_address": "JAX_COORDINATOR_ADDRESS", "num_processes": "JAX_NUM_PROCESSES",
       "process_id": "JAX_PROCESS_ID"}


class BatchSizeError(UserError, ValueError):
    """A global batch that the devices of the mesh cannot share evenly."""


class MeshError(UserError, ValueError):
    """A ``train.fsdp`` that does not divide the devices."""


class DistributedInitError(UserError, RuntimeError):
    """``dist.*`` settings that cannot start (or join) a multi-process job."""


# ----------------------------------------------------------------------------- processes


def _explicit_values(cfg: DistConfig) -> dict[str, Any]:
    """The coordinator address, process count and id from ``dist.*``, else their environment variables."""
    values: dict[str, Any] = {}
    for name, var in ENV.items():
        value = getattr(cfg, name)
        unset = value in ("", 0) if name != "process_id" else value == -1
        if unset and os.environ.get(var, "").strip():
            text = os.environ[var].strip()
            if name != "coordinator_address" and not text.isdigit():
                raise DistributedInitError(f"{var}={text!r}: expected a non-negative integer")
            value, unset = (text if name == "coordinator_address" else int(text)), False
        if not unset:
            values[name] = value
    return values


def _cluster_detected() -> bool:
    """What ``jax.distributed.initialize()`` would auto-detect (TPU pod, SLURM, Open MPI, ...).

    JAX offers the detection only inside ``initialize``, which raises on a plain machine; this asks
    its cluster registry the same question without starting anything.
    """
    from jax._src import clusters  # noqa: PLC0415 - the registry behind initialize()'s auto-detection

    return any(env.is_env_present() for env in clusters.ClusterEnv._cluster_types if not env.opt_in_only_method)


def initialize(cfg: DistConfig) -> bool:
    """Join the multi-process job ``cfg`` describes; True when this process is one of several.

    ``off``: never. ``explicit``: ``coordinator_address``, ``num_processes`` and ``process_id``
    (or ``JAX_*`` variables) must all be set. ``auto``: initialize when a cluster environment is
    detected or any of those values is given; on a plain machine do nothing. Calling it again,
    once initialized, is a no-op.
    """
    if jax.distributed.is_initialized():
        return jax.process_count() > 1
    if cfg.initialize == "off":
        return False
    values = _explicit_values(cfg)
    if cfg.initialize == "explicit" and len(values) < len(ENV):
        missing = [f"dist.{k} (or {v})" for k, v in ENV.items() if k not in values]
        raise DistributedInitError(f"dist.initialize=explicit needs {', '.join(missing)}")
    if cfg.initialize == "auto" and not values and not _cluster_detected():
        return False
    try:
        jax.distributed.initialize(**values)
    except RuntimeError as e:
        if "must be called before" not in str(e):
            raise
        # JAX already started in this process (a library call, a notebook): it stays single-process.
        if cfg.initialize == "explicit" or values:
            raise DistributedInitError(f"dist: cannot join the job at {values.get('coordinator_address', '?')}: "
                                       "JAX was already in use in this process before training started") from None
        warnings.warn("a cluster environment was detected but JAX was already in use in this process; "
                      "training on this process's devices only", stacklevel=2)
        return False
    return jax.process_count() > 1


def is_primary() -> bool:
    """Process 0 writes the run's files (logs, config, params, results, tables); the others only compute."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """Wait for every process (a no-op for one): e.g. process 0 builds data the others then read."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def any_process(flag: bool) -> bool:
    """True on every process when ``flag`` is true on any (one all-gather of a bool; the flag
    itself for one process). Every process must call it at the same point."""
    if jax.process_count() == 1:
        return flag
    return bool(np.any(multihost_utils.process_allgather(np.asarray(flag))))


# ----------------------------------------------------------------------------- the mesh


def make_mesh(num_devices: int | None = None, fsdp: int = 1) -> jax.sharding.Mesh:
    """The ``(data, fsdp)`` mesh over ``num_devices`` (default: every device of every process)."""
    n = num_devices or jax.device_count()
    if fsdp < 1 or n % fsdp:
        raise MeshError(f"train.fsdp={fsdp}: expected a divisor of the {n} devices (the mesh is "
                        f"data x fsdp with data = {n} / train.fsdp)")
    # Auto axes: the policy contracts over the batch axis inside BatchNorm and the decoder, and
    # the partitioner should place those collectives, not a ShardingTypeError.
    return jax.make_mesh((n // fsdp, fsdp), AXES, axis_types=(AxisType.Auto,) * 2)


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: jax.sharding.Mesh) -> NamedSharding:
    """Leading (batch) axis split over every axis of the mesh: all devices share the batch."""
    return NamedSharding(mesh, P(tuple(mesh.axis_names)))


def fsdp_spec(shape: tuple[int, ...], fsdp: int) -> P:
    """Shard the largest dimension that ``fsdp`` divides (the last of equals); small arrays replicate."""
    if fsdp == 1 or int(np.prod(shape, dtype=np.int64)) < MIN_FSDP_SIZE:
        return P()
    dims = [i for i, d in enumerate(shape) if d % fsdp == 0]
    if not dims:
        return P()
    best = max(dims, key=lambda i: (shape[i], i))
    return P(*[("fsdp" if i == best else None) for i in range(len(shape))])


def state_shardings(abstract_state: Any, mesh: jax.sharding.Mesh) -> Any:
    """A sharding for every array of a (train) state: ``fsdp_spec`` of its shape on ``mesh``.

    The rule reads only the shape, so an Adam moment is sharded exactly like its parameter.
    """
    fsdp = mesh.shape["fsdp"]
    return jax.tree.map(lambda a: NamedSharding(mesh, fsdp_spec(tuple(a.shape), fsdp)), abstract_state)


def check_batch_size(global_batch: int, mesh: jax.sharding.Mesh) -> int:
    """The per-process batch; a global batch that does not split evenly is a config error."""
    devices = mesh.devices.size
    if global_batch % devices:
        raise BatchSizeError(
            f"train.batch_size={global_batch} must be a multiple of the {devices} devices of the mesh"
        )
    return global_batch // jax.process_count()


def to_global(tree: Any, sharding: NamedSharding) -> Any:
    """Host numpy pytree (this process's rows) -> global jax arrays sharded on axis 0."""
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    return jax.tree.map(lambda x: jax.make_array_from_process_local_data(sharding, np.asarray(x)), tree)


def to_host(tree: Any) -> Any:
    """Global jax arrays -> numpy with their full value on every process.

    Collective when several processes hold parts of an array (FSDP across hosts): every process
    must call it. One process, or a replicated array, is a plain copy.
    """
    if jax.process_count() == 1:
        return jax.device_get(tree)

    def fetch(x):
        if isinstance(x, jax.Array) and not (x.is_fully_addressable or x.is_fully_replicated):
            return np.asarray(multihost_utils.process_allgather(x, tiled=True))
        return np.asarray(jax.device_get(x))

    return jax.tree.map(fetch, tree)


def process_rows(x: jax.Array) -> np.ndarray:
    """Positions along axis 0 of the global array ``x`` of the rows this process fed it, in the
    order ``make_array_from_process_local_data`` took them from its local data."""
    spans = sorted({(idx[0].start or 0, x.shape[0] if idx[0].stop is None else idx[0].stop)
                    for idx in x.sharding.addressable_devices_indices_map(x.shape).values()})
    return np.concatenate([np.arange(a, b) for a, b in spans])


def gather_rows(tree: Any) -> Any:
    """Host numpy pytree (this process's rows) -> every process's rows, in process order.

    Every process must call it with arrays of the same shapes; one process gets its input back.
    """
    if jax.process_count() == 1:
        return tree
    return jax.tree.map(np.asarray, multihost_utils.process_allgather(tree, tiled=True))
