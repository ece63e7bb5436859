"""Spreading batch axes over every device with JAX's own machinery (``jax.sharding``).

One 1-D ``Mesh`` named ``data`` spans the devices (all local ones, or every host's after
``jax.distributed.initialize``). Arrays whose leading batch axis is split with ``NamedSharding(mesh,
P("data"))`` make every jitted function that consumes them run data-parallel (XLA inserts the
reductions, e.g. the gradient all-reduce of a replicated model); results are the same as on one
device up to float reduction order. ``shard`` leaves an array on one device when the mesh has one
device or the axis does not divide, so the same code runs everywhere.

Multi-host: ``initialize_from_env()`` calls ``jax.distributed.initialize()`` when a launcher set
``JAX_COORDINATOR_ADDRESS`` (with ``JAX_NUM_PROCESSES`` and ``JAX_PROCESS_ID``), or on a cluster JAX
detects itself (SLURM, Open MPI) when ``PREFAIL_DISTRIBUTED=1``.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

AXIS = "data"
_initialized = False


def initialize_from_env() -> bool:
    """Joins a multi-host run when the environment describes one; returns whether it did."""
    global _initialized
    if _initialized:
        return True
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        jax.distributed.initialize(coordinator_address=os.environ["JAX_COORDINATOR_ADDRESS"],
                                   num_processes=int(os.environ["JAX_NUM_PROCESSES"]),
                                   process_id=int(os.environ["JAX_PROCESS_ID"]))
    elif os.environ.get("PREFAIL_DISTRIBUTED") == "1":
        jax.distributed.initialize()
    else:
        return False
    _initialized = True
    return True


def data_mesh(devices=None) -> Mesh:
    """The 1-D ``data`` mesh over ``devices`` (default: every device of every process)."""
    devices = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devices.reshape(-1), (AXIS,))


def local_mesh() -> Mesh:
    """The ``data`` mesh of this process's own devices: per-host work (simulation, features), where
    every host handles its own shards of a dataset."""
    return data_mesh(jax.local_devices())


def shard(tree, mesh: Mesh | None = None, axis: int = 0):
    """Puts every array of ``tree`` on the mesh, split along ``axis`` (replicated where that axis does
    not divide by the mesh size, or on a one-device mesh). Every process passes the same whole
    arrays; each device receives its slice (``jax.make_array_from_callback``), so this works across
    hosts too."""
    mesh = mesh or local_mesh()

    def put(x):
        if mesh.size > 1 and x.ndim > axis and x.shape[axis] % mesh.size == 0:
            sharding = NamedSharding(mesh, P(*([None] * axis + [AXIS])))
            host = np.asarray(x)
            # The dtype JAX would give the array (float64 -> float32 unless x64 is on): the callback
            # hands over raw slices, which must already be in it.
            host = host.astype(jax.dtypes.canonicalize_dtype(host.dtype), copy=False)
            return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])
        return jax.device_put(x, NamedSharding(mesh, P()))

    return jax.tree.map(put, tree)


def replicate(tree, mesh: Mesh | None = None):
    """Every array of ``tree`` replicated on all devices of the mesh."""
    mesh = mesh or local_mesh()
    return jax.device_put(tree, NamedSharding(mesh, P()))


def round_up(n: int, mesh: Mesh | None = None) -> int:
    """``n`` rounded up to a multiple of the mesh size (batch sizes that split evenly)."""
    size = (mesh or local_mesh()).size
    return -(-int(n) // size) * size


def per_device(fn, mesh: Mesh | None = None):
    """``fn`` applied by every device to its own slice of the leading axis of all inputs and outputs
    (``jax.shard_map``); ``fn`` itself on a one-device mesh. For batch work whose per-example cost
    does not depend on the others (rollouts, ICP, rendering): no communication at all. The default
    mesh is this process's devices."""
    mesh = mesh or local_mesh()
    if mesh.size == 1:
        return fn
    return jax.shard_map(fn, mesh=mesh, in_specs=P(AXIS), out_specs=P(AXIS), check_vma=False)


def concurrently(fn, items) -> list:
    """``[fn(x) for x in items]``, one thread per item (at most one per CPU core), in order.

    For per-shape-bucket device work: each bucket's first call compiles its own program, and XLA
    compiles outside the GIL, so the buckets' compilations overlap (the device runs their programs one
    after another as it would anyway). The first exception raised is re-raised."""
    items = list(items)
    if len(items) <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(min(len(items), os.cpu_count() or 1)) as pool:
        return list(pool.map(fn, items))
