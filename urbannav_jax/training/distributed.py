"""Device mesh and host -> device transfer: data parallel over every device of every host.

The train state is replicated and the batch is split along its leading axis over the mesh
axis "data"; jit inserts the gradient all-reduce (and BatchNorm's cross-device statistics)
itself. One code path serves one CPU, eight fake CPU devices and several hosts: each process
feeds its own shard of the global batch and ``make_array_from_process_local_data`` stitches
the global array.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import AxisType, NamedSharding
from jax.sharding import PartitionSpec as P

from urbannav_jax.errors import UserError


class BatchSizeError(UserError, ValueError):
    """A global batch that the devices of the mesh cannot share evenly."""


def make_mesh(num_devices: int | None = None) -> jax.sharding.Mesh:
    n = num_devices or jax.device_count()
    # Auto axes: the policy contracts over the batch axis inside BatchNorm and the decoder, and
    # the partitioner should place those collectives, not a ShardingTypeError.
    return jax.make_mesh((n,), ("data",), axis_types=(AxisType.Auto,))


def replicated(mesh: jax.sharding.Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def batch_sharded(mesh: jax.sharding.Mesh) -> NamedSharding:
    return NamedSharding(mesh, P("data"))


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
