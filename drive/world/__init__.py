"""The synthetic driving world: layouts, traffic, the expert ego, camera rendering, and
log generation (`drive.world.generate`)."""

from __future__ import annotations


def generate(out_dir, logs: int, seconds: float, seed: int, workers: int = 1, **camera) -> dict:
    """See drive.world.writer.generate (imported lazily to keep this package light)."""
    from drive.world.writer import generate as _generate

    return _generate(out_dir, logs, seconds, seed, workers, **camera)
