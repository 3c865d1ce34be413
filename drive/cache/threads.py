"""Temporarily fixing torch's intra-op thread count.

Used where a fixed count matters: VAE encoding (CPU sums are split by thread count, so
the latent bytes depend on it) and inline batch gathers (a parallel copy of a few MB
costs more in thread wake-ups than it saves, badly so on a loaded machine).
"""

from __future__ import annotations

from contextlib import contextmanager

import torch


@contextmanager
def cpu_threads(n: int | None):
    """Run the body with `n` intra-op threads (unchanged for None), then restore.

    The count is process-wide: only use this on the thread that does the compute.
    """
    if n is None:
        yield
        return
    before = torch.get_num_threads()
    if before != n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)
