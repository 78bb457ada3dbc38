"""How a cache build decodes episodes: in worker processes on many-core hosts, else in threads.

Decode threads of one process stop scaling well below a GPU host's core count: most of a read's
time is page faults on freshly allocated record-sized buffers, and the faults of all threads of
one process contend in the kernel.  A worker process is single-threaded, keeps its heap
(`retain_heap_for_process`) and reads with `seek` + `read()` (`rlds.decode_record`), so
processes keep scaling where threads stop; on a 2-core CPU two threads decode as fast as two
processes and start at once.  `decode_plan` makes that choice from the core count (figures:
experiments/benchmarks/RESULTS.md, `sarm_label_throughput.py --decode-threads/--decode-processes`).

Frames come back through a file per episode on a RAM-backed file system (/dev/shm when it has
room, else the temporary directory): the worker writes them, the parent maps the file read-only
and unlinks it at once, so the memory goes back when the last view of the episode's frames is
dropped, and nothing is left behind by an interrupted build (the directory is removed on
close).  Workers are forked from a fork server (`_worker_context`), not from the parent (which
runs JAX), and each worker's first reads grow its heap, so processes pay off on large datasets
only.
"""

from __future__ import annotations

import concurrent.futures
import mmap
import multiprocessing
import os
import shutil
import tempfile

import numpy as np

from sarm_jax.data.allocator import retain_heap_for_process
from sarm_jax.data.rlds import DatasetError, decode_record

# Decoding runs in processes from this many CPUs and episodes on: below, threads decode as fast
# and a pool's start (forking workers, growing their heaps) is not repaid.
MIN_CPUS = 8
MIN_EPISODES = 4


_SHM = "/dev/shm"


def decode_plan(dataset, episodes: int, cpus: int | None = None) -> tuple[str, int]:
    """("processes", workers) or ("threads", workers) for decoding `episodes` episodes of
    `dataset` on a host of `cpus` cores (default: this one's).  Processes on hosts of `MIN_CPUS`
    cores or more, for RLDS datasets (those with `decode_task`), when /dev/shm has room for the
    frames in flight (a container's default 64 MB does not; frame files on disk would cost more
    than the threads lose): a process per two cores (2-8; more decode no faster and compete with
    the main thread's copies).  Threads otherwise: one per core but one (2-16)."""
    cpus = cpus or os.cpu_count() or 1
    processes = max(2, min(8, cpus // 2))
    if (cpus >= MIN_CPUS and episodes >= MIN_EPISODES and hasattr(dataset, "decode_task")
            and _shm_has_room(_scratch_bytes(dataset, processes))):
        return "processes", processes
    return "threads", min(16, max(2, cpus - 1))


def _scratch_bytes(dataset, workers: int) -> int:
    """Scratch space a pool of `workers` may hold at once: the decoding episodes and those
    waiting in encoder batches, each as large as the longest."""
    longest = max((int(dataset.metadata(i)["num_frames"]) for i in range(len(dataset))), default=0)
    return (2 * workers + 4) * longest * sum(3 * h * w for h, w in dataset.schema.image_shapes.values())


def _shm_has_room(need_bytes: int) -> bool:
    # A full tmpfs would kill a worker with SIGBUS mid-write.
    return os.path.isdir(_SHM) and os.access(_SHM, os.W_OK) and shutil.disk_usage(_SHM).free >= need_bytes


def _scratch_dir(need_bytes: int) -> str:
    """A fresh directory on /dev/shm when it has `need_bytes` free, else in the temporary
    directory."""
    return tempfile.mkdtemp(prefix="sarm_decode_", dir=_SHM if _shm_has_room(need_bytes) else None)


_MAP_POPULATE = getattr(mmap, "MAP_POPULATE", 0)  # Linux
_worker_readers: dict = {}  # a worker process's open array_record readers (it has one thread)


def _start_worker() -> None:
    retain_heap_for_process()
    _worker_readers.clear()


def _decode_to_file(path, position, schema_json, meta, where, directory):
    """Worker: decode one record, write its frames to a file in `directory`; returns the episode
    without frames, the file and each camera's (offset, shape, dtype) in it."""
    episode = decode_record(_worker_readers, path, position, schema_json, meta, where)
    layout, offset = {}, 0
    fd, name = tempfile.mkstemp(dir=directory, suffix=".frames")
    with os.fdopen(fd, "wb") as f:
        for cam, frames in episode.images.items():
            f.write(memoryview(frames).cast("B"))
            layout[cam] = (offset, frames.shape, frames.dtype.str)
            offset += frames.nbytes
    episode.images = {}
    return episode, name, layout


def _attach(result):
    """Parent: the episode with its frames as read-only views of the mapped (and already
    unlinked) file."""
    episode, name, layout = result
    try:
        size = os.path.getsize(name)
        if size:
            with open(name, "rb") as f:
                # Page tables filled by one call here instead of by a fault per few pages during
                # the main thread's first read (the staging copy or the host-to-device copy).
                buf = mmap.mmap(f.fileno(), size, flags=mmap.MAP_SHARED | _MAP_POPULATE, prot=mmap.PROT_READ)
            episode.images = {c: np.frombuffer(buf, np.dtype(dt), int(np.prod(shape)), off).reshape(shape)
                              for c, (off, shape, dt) in layout.items()}
        else:
            episode.images = {c: np.zeros(shape, np.dtype(dt)) for c, (off, shape, dt) in layout.items()}
    finally:
        os.unlink(name)
    return episode


def _worker_context():
    """Forkserver where the platform has it, else spawn; never fork (the parent runs JAX's
    threads).  The fork server starts once per parent process and imports this module (numpy,
    the record readers) once; each worker is then a fork of it.  Every worker still re-imports
    the parent's main script (CPython hands it the main path), so a main script that imports
    JAX at its top costs each worker a second: keep a main script's heavy imports inside its
    functions."""
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        # Effective until the server starts (the first pool of this process).
        ctx.set_forkserver_preload([__name__])
        return ctx
    return multiprocessing.get_context("spawn")


class _Mapped:
    """A future of a decoded episode whose frames are the worker's mapped frame file, mapped by
    `attacher` (a one-thread executor) as soon as the worker is done, in submission order, while
    the caller works on earlier episodes."""

    def __init__(self, future: concurrent.futures.Future, attacher: concurrent.futures.Executor):
        self._attached = attacher.submit(lambda: _attach(future.result()))

    def result(self, timeout=None):
        try:
            return self._attached.result(timeout)
        except concurrent.futures.process.BrokenProcessPool as e:
            raise DatasetError(f"a decode worker process died ({e}); if the main script starts the build at"
                               " import time, guard it with `if __name__ == '__main__':` (worker"
                               " processes import it)") from None


class ProcessDecoder:
    """`submit(i)` -> a future of episode i of `dataset` (an RLDS `EpisodeDataset`), decoded in
    one of `workers` worker processes, frames contiguous (read-only).  Use as a context manager."""

    def __init__(self, dataset, workers: int):
        self._dataset = dataset
        self._dir = _scratch_dir(_scratch_bytes(dataset, workers))
        self._pool = concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=_worker_context(), initializer=_start_worker)
        self._attacher = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="decode-attach")

    @property
    def directory(self) -> str:
        return self._dir

    def submit(self, i: int) -> _Mapped:
        return _Mapped(self._pool.submit(_decode_to_file, *self._dataset.decode_task(i), self._dir), self._attacher)

    def close(self) -> None:
        # Cancelled decodes end the attacher's waits on them; a mapping made for an episode
        # nobody took goes with its last reference.
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._attacher.shutdown(wait=True, cancel_futures=True)
        shutil.rmtree(self._dir, ignore_errors=True)

    def __enter__(self) -> "ProcessDecoder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
