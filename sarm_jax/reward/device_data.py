"""A run's per-frame arrays held on the accelerator, so windows are gathered inside the step.

Each store of a run (`reward.data.RewardData.stores`: frame stores with uint8 pixels, frozen
embedding caches, environment state) serves rows through `gather(rows, cameras)`.  When all of
them fit `data.device_memory_fraction` of the accelerator's free memory, `DeviceTables.build`
copies every store's rows there once (in chunks, so the host never holds a whole store), and
`WindowInputs` gathers a batch's windows from them in the jitted step: the host then only draws
the windows (`data.sampling.WindowSampler`, the same draws either way) and sends their indices,
a few kilobytes a step.  Stores that do not fit keep being gathered on the host and copied
per batch; so do runs of several processes (each host would need its own copy of every store).

On the CPU backend the "accelerator" is host memory, and the budget is a fraction of the
memory the OS reports available.
"""

from __future__ import annotations

import functools
import os
from typing import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

# Rows copied per transfer while a store is uploaded: bounds the host memory of the copy.
_CHUNK_BYTES = 256 << 20


def free_bytes(device=None) -> int:
    """Free memory of `device` (default: the first local device): its allocator's limit minus
    what is in use, or on the CPU backend the memory the OS reports available."""
    device = device or jax.local_devices()[0]
    stats = device.memory_stats() if hasattr(device, "memory_stats") else None
    if stats and "bytes_limit" in stats:
        return int(stats["bytes_limit"]) - int(stats.get("bytes_in_use", 0))
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def _row_layout(store, cameras: Sequence[str]) -> tuple[dict[str, tuple[tuple[int, ...], np.dtype]], int]:
    """Per-row shape and dtype of each array `store.gather` serves, and a row's bytes in all."""
    one = store.gather(np.zeros((1,), np.int64), cameras)
    layout = {k: (np.asarray(v).shape[1:], np.asarray(v).dtype) for k, v in one.items()}
    return layout, sum(int(np.prod(s)) * np.dtype(d).itemsize for s, d in layout.values())


def store_nbytes(store, cameras: Sequence[str]) -> int:
    return _row_layout(store, cameras)[1] * int(store.num_rows)


@functools.partial(jax.jit, donate_argnums=0)
def _write(buffer, part, start):
    return jax.lax.dynamic_update_slice_in_dim(buffer, part, start, axis=0)


def upload(store, cameras: Sequence[str], sharding=None) -> dict[str, jax.Array]:
    """Every row of `store` on the device(s) of `sharding` (default: the first device), one
    array per key of `store.gather`, filled chunk by chunk."""
    n = int(store.num_rows)
    layout, per_row = _row_layout(store, cameras)
    chunk = max(1, _CHUNK_BYTES // max(1, per_row))
    put = (lambda x: jax.device_put(x, sharding)) if sharding is not None else jax.device_put
    out = {k: put(np.zeros((n,) + s, d)) for k, (s, d) in layout.items()}
    for start in range(0, n, chunk):
        part = store.gather(np.arange(start, min(n, start + chunk), dtype=np.int64), cameras)
        for k, v in part.items():
            out[k] = _write(out[k], put(np.asarray(v, layout[k][1])), np.int32(start))
    return out


class DeviceTables:
    """Per-store arrays on the accelerator: `arrays[store name][key]`, rows as in the store."""

    def __init__(self, cameras: Sequence[str], fraction: float, sharding=None):
        self.cameras = tuple(cameras)
        self.fraction = float(fraction)
        self.sharding = sharding
        self.arrays: dict[str, dict[str, jax.Array]] = {}

    @property
    def nbytes(self) -> int:
        return sum(int(v.nbytes) for t in self.arrays.values() for v in t.values())

    def add(self, stores: Mapping[str, object]) -> bool:
        """Uploads the stores not held yet if together they fit the budget; all or none."""
        new = {n: s for n, s in stores.items() if n not in self.arrays}
        need = sum(store_nbytes(s, self.cameras) for s in new.values())
        if need > self.fraction * free_bytes():
            return False
        for name, store in new.items():
            self.arrays[name] = upload(store, self.cameras, self.sharding)
        return True

    def drop(self, name: str) -> None:
        self.arrays.pop(name, None)

    def holds(self, names) -> bool:
        return all(n in self.arrays for n in names)


def gather_rows(tables: Mapping[str, Mapping[str, jax.Array]], names: Sequence[str], store_of, rows):
    """Rows of several stores: `rows` [...] index the store `names[store_of]` of the same position.

    One gather per store over all positions (indices clamped into it), then a select: cheaper
    on an accelerator than a data-dependent split of the batch."""
    out = {}
    for s, name in enumerate(names):
        table = tables[name]
        sel = store_of == s
        for key, array in table.items():
            got = jnp.take(array, jnp.clip(rows, 0, array.shape[0] - 1), axis=0)
            if key not in out:
                out[key] = got
            else:
                out[key] = jnp.where(sel.reshape(sel.shape + (1,) * (got.ndim - sel.ndim)), got, out[key])
    return out
