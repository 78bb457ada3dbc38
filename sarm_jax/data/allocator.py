"""glibc malloc settings for decoding many large records in a row.

Reading one array_record record of an RLDS episode (tens of MB) allocates about six buffers of
the record's size inside array_record/riegeli and pybind11.  glibc serves each allocation that
large with a fresh mmap and unmaps it on free, so every read page-faults all of them in again:
on a 2-core CPU, 66,000 minor faults and ~90 of the 150 ms a 45 MB record takes, and the faults
of parallel decode threads contend in the kernel.  `retained_heap()` makes glibc serve large
allocations from its heap and keep freed memory there for the block, so the buffers of one
read are reused by the next (measured there, 300-frame 224x224 episodes: 1 decode thread
2,200 -> 3,000 frames/s, 2 threads 3,900 -> 5,200; the cache build with 2 decode threads and
an instant encoder 3,500 -> 5,100).  In threads it helps less than it could: on an H100 host
(16 cores) decoding alone under it ran at 1,917 / 4,592 / 5,718 frames/s with 1 / 4 / 15
threads, and on the 2-core CPU a read in a worker thread still page-faults about 1.3x the
record's size; `decode_pool` decodes in single-threaded worker processes instead.

The settings are process-wide while the block runs (every thread's allocations); afterwards
mmap use is restored and the kept memory returned to the system (`malloc_trim`); glibc no
longer adapts its trim threshold to the program's allocations after that.  Not reentrant: an
inner block's end restores the defaults early, which costs only speed.  A no-op where the C
library is not glibc.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import sys

_M_TRIM_THRESHOLD, _M_MMAP_MAX = -1, -4
_DEFAULT_MMAP_MAX = 65536  # glibc's default
_DEFAULT_TRIM_THRESHOLD = 128 * 1024
_KEEP = 2**31 - 1  # mallopt takes a C int


def _glibc():
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        libc.gnu_get_libc_version  # glibc only
        libc.mallopt, libc.malloc_trim  # noqa: B018
    except (OSError, AttributeError):
        return None
    return libc


def retain_heap_for_process() -> bool:
    """The settings of `retained_heap`, never restored: for worker processes that only decode.
    Returns whether they were applied (glibc only)."""
    libc = _glibc()
    if libc is None:
        return False
    libc.mallopt(_M_MMAP_MAX, 0)
    libc.mallopt(_M_TRIM_THRESHOLD, _KEEP)
    return True


@contextlib.contextmanager
def retained_heap():
    """Large allocations from the heap, freed memory kept, for the block (see the module doc)."""
    libc = _glibc()
    if libc is None:
        yield
        return
    libc.mallopt(_M_MMAP_MAX, 0)
    libc.mallopt(_M_TRIM_THRESHOLD, _KEEP)
    try:
        yield
    finally:
        libc.mallopt(_M_MMAP_MAX, _DEFAULT_MMAP_MAX)
        libc.mallopt(_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD)
        libc.malloc_trim(0)
