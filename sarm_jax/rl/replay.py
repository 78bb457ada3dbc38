"""A fixed-capacity ring buffer of chunk transitions on the device, and its mix with offline data.

`ReplayBuffer` holds the fields of a RA-QL batch (`learner.BATCH_FIELDS`, as
`transitions.ChunkTransitions.sample` returns them): "obs" and "next_obs" [C, n_obs, D],
"action" [C, H, A], "reward", "discount" and "not_done" [C], for a capacity of C rows.

- `insert(buffer, batch, mask)` writes the rows of ``batch`` [N, ...] whose ``mask`` [N] is set,
  in their order, at consecutive slots from the write pointer (modulo C), so masked-out rows
  cost no slot; when more than C rows are masked in, only the last C of them are kept (each
  slot is written once, so the result does not depend on the order of a scatter).
- The buffer fills slots 0, 1, ... before it wraps, so the filled part is always the first
  ``size`` slots and `sample(buffer, key, batch_size)` draws uniformly (with replacement) from
  them.
- `split_batch(batch_size, online_fraction)` gives the static row counts of a mixed batch, and
  `sample_mixed(buffer, key, offline_batch, n_online)` puts ``n_online`` buffer rows in front
  of an offline batch (e.g. `ChunkTransitions.sample` of the remaining rows).

Every function is jittable (``batch_size`` and ``n_online`` static); ``capacity`` is a static
field, so buffers of one capacity and field shapes share compilations.
"""

from __future__ import annotations

from functools import partial
from typing import Mapping

import flax.struct as struct
import jax
import jax.numpy as jnp
import numpy as np

from sarm_jax.rl.learner import BATCH_FIELDS


class ReplayBuffer(struct.PyTreeNode):
    data: dict  # field -> [capacity, ...]
    ptr: jax.Array  # int32: the slot the next row goes to
    size: jax.Array  # int32: filled slots (the first `size`), at most capacity
    inserted: jax.Array  # int32: rows inserted since creation (overwritten ones included)
    capacity: int = struct.field(pytree_node=False)

    @classmethod
    def create(cls, capacity: int, example: Mapping) -> "ReplayBuffer":
        """An empty buffer of ``capacity`` rows shaped like one row of ``example`` (a batch of
        arrays or `jax.ShapeDtypeStruct`s with a leading batch axis, holding at least
        `BATCH_FIELDS`; other fields are not stored)."""
        capacity = int(capacity)
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        missing = [k for k in BATCH_FIELDS if k not in example]
        if missing:
            raise ValueError(f"replay example lacks {missing} (got {sorted(example)})")
        data = {}
        for k in BATCH_FIELDS:
            shape, dtype = tuple(np.shape(example[k]))[1:], example[k].dtype
            data[k] = jnp.zeros((capacity, *shape), jnp.float32 if np.issubdtype(dtype, np.floating) else dtype)
        # Three distinct scalars, so that a jitted insert can donate the buffer.
        ptr, size, inserted = (jnp.zeros((), jnp.int32) for _ in range(3))
        return cls(data=data, ptr=ptr, size=size, inserted=inserted, capacity=capacity)


def insert(buffer: ReplayBuffer, batch: Mapping, mask=None) -> ReplayBuffer:
    """``buffer`` with the rows of ``batch`` [N, ...] where ``mask`` [N] (default all) is set
    written at the next slots (module docstring); only masked-in rows move the pointer."""
    n = int(np.shape(batch["reward"])[0])
    mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    if mask.shape != (n,):
        raise ValueError(f"insert: mask has shape {mask.shape}, expected ({n},)")
    c = buffer.capacity
    rank = jnp.cumsum(mask.astype(jnp.int32)) - 1  # position of each masked-in row among them
    count = rank[-1] + 1 if n else jnp.zeros((), jnp.int32)
    keep = mask & (rank >= count - c)  # more than C rows: the last C win, one per slot
    slot = jnp.where(keep, (buffer.ptr + rank) % c, c)  # c: out of range, dropped
    data = {}
    for k, old in buffer.data.items():
        row = jnp.asarray(batch[k]).astype(old.dtype)
        if row.shape[1:] != old.shape[1:]:
            raise ValueError(f"insert: field {k!r} has rows of shape {row.shape[1:]}, the buffer {old.shape[1:]}")
        data[k] = old.at[slot].set(row, mode="drop")
    return buffer.replace(data=data, ptr=(buffer.ptr + count) % c, size=jnp.minimum(buffer.size + count, c),
                          inserted=buffer.inserted + count)


@partial(jax.jit, static_argnames="batch_size")
def sample(buffer: ReplayBuffer, key, batch_size: int) -> dict:
    """``batch_size`` rows drawn uniformly with replacement from the filled slots (slot 0 of
    an empty buffer, all zeros: callers check `size` first)."""
    idx = jax.random.randint(key, (int(batch_size),), 0, jnp.maximum(buffer.size, 1))
    return {k: v[idx] for k, v in buffer.data.items()}


def split_batch(batch_size: int, online_fraction: float) -> tuple[int, int]:
    """(online rows, offline rows) of a batch of ``batch_size``: ``round(online_fraction *
    batch_size)`` from the buffer, the rest offline."""
    f = float(online_fraction)
    if not 0.0 <= f <= 1.0:
        raise ValueError(f"online_fraction must lie in [0, 1], got {online_fraction!r}")
    n_online = int(round(f * int(batch_size)))
    return n_online, int(batch_size) - n_online


@partial(jax.jit, static_argnames="n_online")
def sample_mixed(buffer: ReplayBuffer, key, offline_batch: Mapping | None, n_online: int) -> dict:
    """A batch of ``n_online`` buffer rows (`sample`) followed by the rows of ``offline_batch``
    (its `BATCH_FIELDS`; None or no rows: the buffer rows alone)."""
    online = sample(buffer, key, n_online) if n_online else None
    if offline_batch is None:
        return online
    offline = {k: jnp.asarray(offline_batch[k], buffer.data[k].dtype) for k in BATCH_FIELDS}
    if online is None:
        return offline
    return {k: jnp.concatenate([online[k], offline[k]], axis=0) for k in BATCH_FIELDS}
