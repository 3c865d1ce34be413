"""Seeds derived from the spec's seed: one 63-bit seed per named stream.

    derive_seed(seed, "data-order", epoch)    # the same on every run and machine

A stream is named by `parts` (strings and ints); two streams with different parts get
unrelated seeds, so a new stream never shifts the draws of an old one.
"""

from __future__ import annotations

import hashlib
from typing import Any


def derive_seed(seed: int, *parts: Any) -> int:
    """A 63-bit seed for one named stream, stable across runs and machines."""
    digest = hashlib.sha256(repr((int(seed),) + parts).encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)
