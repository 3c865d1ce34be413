"""The import's memory settings: large buffers kept on the heap, the cycle collector paused
while one log converts.

The MCAP writer builds each chunk in a fresh in-memory buffer that grows past glibc's
mmap threshold (128 KiB at start): every chunk is then mapped, page-faulted in and
unmapped again, which made serialising a frame of eight JPEGs cost more than hashing
it (ops/bench/bench_navsim_import.py).  Raising the threshold lets freed chunk buffers
be reused.  glibc only; elsewhere this does nothing.

Converting a log allocates hundreds of thousands of small objects (the unpickled log,
its checked frames, the messages' fields), and each few hundred allocations start a
collection that walks the young objects, and now and then everything alive, the
location's map included.  Those objects are freed by reference counting; none forms a
cycle, so the collector finds nothing while it runs and is paused for one log at a time.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import platform
from collections.abc import Iterator
from contextlib import contextmanager

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3
GLIBC_DEFAULT = 128 << 10
RAISED = 32 << 20  # glibc's own upper bound for its dynamic threshold


def set_mmap_threshold(nbytes: int) -> bool:
    """Allocations below `nbytes` come from the heap (and the heap is trimmed only past
    twice that).  Returns whether it took effect (False off glibc)."""
    if platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    return bool(libc.mallopt(M_MMAP_THRESHOLD, nbytes)) and bool(libc.mallopt(M_TRIM_THRESHOLD, 2 * nbytes))


def keep_large_buffers_on_heap() -> bool:
    return set_mmap_threshold(RAISED)


@contextmanager
def collector_paused() -> Iterator[None]:
    """No cyclic garbage collection inside the block; the collector's previous state after
    it (whatever the block raised)."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()
