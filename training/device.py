"""Where a process computes: its device, its `Placement` among the ranks, and autocast.

Training and the stages that run a model (cache, eval, bench) pick their device here, so
`auto` means one thing everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from base.errors import UserError
from base.ranks import distributed


@dataclass(frozen=True)
class Placement:
    """Where this process trains: its rank, the world size, its device."""

    rank: int
    world_size: int
    device: Any


def pick_device(choice: str, local_rank: int = 0, where: str = "device"):
    """`auto`: this rank's GPU when CUDA is available, else the CPU."""
    import torch

    if choice == "auto":
        choice = "cuda" if torch.cuda.is_available() else "cpu"
    if choice == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"{where}: 'cuda' asked for, but no CUDA device is available")
        return torch.device("cuda", local_rank)
    if choice != "cpu":
        raise UserError(f"{where}: {choice!r} is not one of ['auto', 'cpu', 'cuda']")
    return torch.device("cpu")


def placement(local_rank: int = 0) -> Placement:
    """This process's rank, the world size and its device (this rank's GPU, else the CPU)."""
    dist = distributed()
    rank, world = (dist.get_rank(), dist.get_world_size()) if dist else (0, 1)
    return Placement(rank, world, pick_device("auto", local_rank))


def autocast(device, dtype: str):
    """bf16 autocast on the device for `bfloat16`, nothing for `float32`."""
    import contextlib

    import torch

    if dtype == "float32":
        return contextlib.nullcontext()
    if dtype == "bfloat16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    raise UserError(f"dtype {dtype!r} is not one of ['float32', 'bfloat16']")
