"""Data parallelism over all devices with `jax.sharding.Mesh` (single- or multi-host).

Parameters and optimizer state are replicated; batches are split along their leading axis
over the mesh's `data` axis.  Under `jax.jit` this subsumes pmap, and with
`jax.distributed.initialize()` the same code spans hosts.
"""

from __future__ import annotations

import os

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

DATA = "data"


def maybe_initialize_distributed() -> None:
    """Joins a multi-host run when launched as one: one process per host, each with
    JAX_COORDINATOR_ADDRESS (host:port of process 0), JAX_NUM_PROCESSES and JAX_PROCESS_ID set
    (or a cluster JAX detects itself: SLURM, Open MPI, Kubernetes).  Must run before anything
    touches a device, so it is the first thing a training job does."""
    if not os.environ.get("JAX_COORDINATOR_ADDRESS") or jax.distributed.is_initialized():
        return
    count, index = os.environ.get("JAX_NUM_PROCESSES"), os.environ.get("JAX_PROCESS_ID")
    jax.distributed.initialize(num_processes=None if count is None else int(count),
                               process_id=None if index is None else int(index))


def make_mesh(devices=None) -> Mesh:
    devices = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devices.reshape(-1), (DATA,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def data_sharded(mesh: Mesh, axis: int = 0) -> NamedSharding:
    """Arrays split over the mesh along their `axis` (the batch axis)."""
    return NamedSharding(mesh, P(*([None] * axis), DATA))


def shard_batch(batch: dict, mesh: Mesh, axis: int = 0) -> dict:
    """Places a host-local batch on the mesh, split along `axis` (whose size must be divisible
    by the local device count): 0 for a batch [B, ...], 1 for models stacked [M, B, ...]."""
    n = mesh.devices.size
    sharding = data_sharded(mesh, axis)
    out = {}
    for k, v in batch.items():
        v = np.asarray(v)
        if v.shape[axis] % n:
            raise ValueError(f"batch field {k!r} has batch size {v.shape[axis]}, not divisible by {n} devices")
        if jax.process_count() == 1:
            out[k] = jax.device_put(v, sharding)
        else:
            out[k] = jax.make_array_from_process_local_data(sharding, v)
    return out


def replicate(tree, mesh: Mesh):
    return jax.device_put(tree, replicated(mesh))
