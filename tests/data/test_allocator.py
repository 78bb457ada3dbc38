"""retained_heap: large buffers freed inside the block are reused without page faults."""

import resource

import pytest

from sarm_jax.data import allocator


def _faults_of_a_fresh_large_buffer() -> int:
    # bytes through plain malloc, as array_record's buffers (numpy asks the kernel for huge
    # pages, which fault 512 times less): allocated, touched and freed, as a record read does.
    b"\x01" * (40 << 20)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    b"\x01" * (40 << 20)
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before


@pytest.mark.skipif(allocator._glibc() is None, reason="glibc malloc settings only")
def test_retained_heap_reuses_freed_large_buffers_and_restores_the_defaults():
    outside = _faults_of_a_fresh_large_buffer()
    with allocator.retained_heap():
        inside = _faults_of_a_fresh_large_buffer()
    after = _faults_of_a_fresh_large_buffer()
    pages = (40 << 20) // resource.getpagesize()
    assert outside > pages // 2, outside  # glibc's default: a fresh mmap per large buffer
    assert inside < pages // 20, inside
    assert after > pages // 2, after  # the defaults are back
