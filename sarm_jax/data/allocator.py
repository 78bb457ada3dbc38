"""glibc malloc settings for decoding many large records in a row.

Reading one array_record record of an RLDS episode (tens of MB) allocates about six buffers of
the record's size inside array_record/riegeli and pybind11.  glibc serves each allocation that
large with a fresh mmap and unmaps it on free, so every read page-faults all of them in again
(most of a large record's read time on a 2-core CPU), and the faults of parallel decode threads
contend in the kernel.  `retained_heap()` makes glibc serve large
allocations from its heap and keep freed memory there for the block, so the buffers of one
read are reused by the next (decode rates in experiments/benchmarks/RESULTS.md).  In threads
it helps less than it could: a read in a worker thread still page-faults about 1.3x the
record's size, so on many-core hosts `decode_pool` decodes in single-threaded worker processes.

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
