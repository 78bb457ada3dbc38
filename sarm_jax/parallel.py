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


def stack(trees):
    """Pytrees of the same structure stacked along a new leading axis (one entry per model of
    a pack).

    The first tree's static fields are kept: learners of configs that differ only in what the
    pack allows hold equal models, and optimizers built alike (distinct objects of the same
    function)."""
    import jax.numpy as jnp

    leaves = [jax.tree.leaves(t) for t in trees]
    return jax.tree.unflatten(jax.tree.structure(trees[0]), [jnp.stack(x) for x in zip(*leaves)])


def unstack(tree, k: int):
    """Entry `k` of a stacked pytree."""
    return jax.tree.map(lambda x: x[k], tree)


def common_resume_step(ckpts, workdirs, error=RuntimeError) -> int | None:
    """The step every model of a pack resumes from (None: they all start anew); raises `error`
    for a pack whose workdirs hold checkpoints of different steps, naming them."""
    steps = [c.latest_step() for c in ckpts]
    if len(set(steps)) > 1:
        found = ", ".join(f"{w}: {'none' if s is None else f'step {s}'}" for w, s in zip(workdirs, steps))
        raise error(f"the runs trained together must resume from the same step; their latest checkpoints"
                    f" differ ({found}); run them one by one, or with train.resume=False")
    return steps[0]
