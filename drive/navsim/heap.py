"""Keep large buffers on the heap while converting.

The MCAP writer builds each chunk in a fresh in-memory buffer that grows past glibc's
mmap threshold (128 KiB at start): every chunk is then mapped, page-faulted in and
unmapped again, which made serialising a frame of eight JPEGs cost more than hashing
it (ops/bench/bench_navsim_import.py).  Raising the threshold lets freed chunk buffers
be reused.  glibc only; elsewhere this does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import platform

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
