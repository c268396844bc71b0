"""Helpers to run a computation over the devices of several processes (`jax.distributed`).

JAX's multi-controller model: every process runs the same script, calls
`jax.distributed.initialize(...)` before anything touches a device, and then sees all
processes' devices in `jax.devices()` (its own in `jax.local_devices()`). A jitted or
`shard_map`ped function over a mesh of those devices runs in every process at once,
each process computing on its own devices; every process must make the same calls in
the same order. Inputs and outputs are global `jax.Array`s of which each process holds
only the shards on its own devices. These helpers convert between that and the plain
host arrays a user has, assuming each process holds the same host data (the same
script, the same key, the same files): build a mesh, put host data onto it sharded
along one axis, and gather a result back onto every host.

On one process they work unchanged (then "all processes' devices" are the local ones).
"""

from collections.abc import Sequence

import jax
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P
from jaxtyping import ArrayLike


def global_mesh(axis_name: str = "samples", devices: Sequence | None = None) -> Mesh:
    """A 1-d mesh over the devices of every process.

    **Arguments:**

    - `axis_name`: the mesh axis name, used in `PartitionSpec`s.
    - `devices`: the devices, default `jax.devices()` (all processes' devices, in
      process order: each process's local devices are contiguous in the mesh).

    **Returns:** `jax.sharding.Mesh` of shape `(len(devices),)`.
    """
    devices = jax.devices() if devices is None else list(devices)
    if not devices:
        raise ValueError("devices must name at least one device")
    return Mesh(np.array(devices), (axis_name,))


def _spec(ndim, axis, axis_name):
    parts = [None] * ndim
    if axis is not None:
        parts[axis] = axis_name
    return P(*parts)


def shard_host_array(x: ArrayLike, mesh: Mesh, axis: int | None = 0) -> jax.Array:
    """A host array held whole by every process, as a global array sharded along `axis`.

    **Arguments:**

    - `x`: a host (numpy) array of any shape `(..., M, ...)`, the same in every
      process; `M = x.shape[axis]` must be a multiple of `mesh.size` (pad it first,
      e.g. with copies of a valid row, and mask the padding in the result).
    - `mesh`: a 1-d mesh, e.g. `global_mesh()`.
    - `axis`: the axis to split over the mesh's devices (followers, samples), or None
      to replicate `x` on every device (the nominal leader, the output times).

    **Returns:** a global `jax.Array` of `x`'s shape and dtype; device `k` of the mesh
    holds the slice `k * M / mesh.size : (k + 1) * M / mesh.size` along `axis`. Each
    process only copies its own devices' slices, so nothing is communicated.
    """
    x = np.asarray(x)
    if len(mesh.axis_names) != 1:
        raise ValueError(f"mesh must be 1-d, got axes {mesh.axis_names}")
    if axis is not None:
        if not -x.ndim <= axis < x.ndim:
            raise ValueError(f"axis {axis} is out of range for an array of shape {x.shape}")
        axis %= x.ndim
        if x.shape[axis] % mesh.size:
            raise ValueError(
                f"x.shape[{axis}] = {x.shape[axis]} must be a multiple of the number of "
                f"devices in the mesh, {mesh.size} (pad it first)"
            )
    sharding = NamedSharding(mesh, _spec(x.ndim, axis, mesh.axis_names[0]))
    return jax.make_array_from_callback(x.shape, sharding, lambda index: x[index])


def gather(x: jax.Array | ArrayLike) -> np.ndarray:
    """The whole value of a (possibly multi-process) global array, on every process.

    **Arguments:**

    - `x`: a `jax.Array` of any shape and sharding, e.g. the output of a function
      jitted or `shard_map`ped over `global_mesh()`; or any array already on the host.

    **Returns:** a numpy array of `x`'s global shape. A fully replicated or
    fully addressable array is read locally; otherwise the shards of all processes
    are exchanged (`jax.experimental.multihost_utils.process_allgather`), which every
    process must call together.
    """
    if not isinstance(x, jax.Array):
        return np.asarray(x)
    if x.is_fully_addressable or x.is_fully_replicated:
        return np.asarray(x)
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))
