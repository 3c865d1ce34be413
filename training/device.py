"""Where a training process computes: its `Placement` among the ranks (rank, world size,
device; the device chosen by `base.device.pick_device`)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from base.device import pick_device
from base.ranks import distributed


@dataclass(frozen=True)
class Placement:
    """Where this process trains: its rank, the world size, its device."""

    rank: int
    world_size: int
    device: Any


def placement(local_rank: int = 0) -> Placement:
    """This process's rank, the world size and its device (this rank's GPU, else the CPU)."""
    dist = distributed()
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist else (0, 1)
    return Placement(rank, world, pick_device("auto", local_rank))
