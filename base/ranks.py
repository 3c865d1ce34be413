"""Collectives across the ranks of one stage: agreement on failure, sums, maxima, means.

The one home of the project's collectives (all_reduce, broadcast, all_gather, barrier):
every other module calls these instead of torch.distributed.

A stage whose ranks meet bad input at different places must still reach every
collective together: each rank reports whether it failed, all learn whether any did, and
all raise.  With one rank (or no process group) every call is a no-op.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from base.errors import UserError


class Ranks:
    def __init__(self, world_size: int = 1) -> None:
        self.world_size = world_size

    @classmethod
    def current(cls) -> Ranks:
        """The ranks of the process group when one is up, else one rank."""
        dist = distributed()
        return cls(dist.get_world_size() if dist is not None else 1)

    def any_failed(self, failed: bool) -> bool:
        if self.world_size == 1:
            return failed
        return bool(self._all_reduce(np.array([int(failed)], dtype=np.int64), "max")[0])

    def sum(self, array: np.ndarray) -> np.ndarray:
        if self.world_size == 1:
            return array
        return self._all_reduce(array, "sum")

    def max(self, array: np.ndarray) -> np.ndarray:
        if self.world_size == 1:
            return array
        return self._all_reduce(array, "max")

    def mean(self, array: np.ndarray) -> np.ndarray:
        """The mean over ranks (the sum, then divided by the world size)."""
        if self.world_size == 1:
            return array
        return self._all_reduce(array, "sum") / self.world_size

    def agree(self, array: np.ndarray) -> np.ndarray:
        """Rank 0's values on every rank (a broadcast)."""
        if self.world_size == 1:
            return array
        import torch.distributed as dist

        t = _tensor(array)
        dist.broadcast(t, src=0)
        return t.cpu().numpy()

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's `obj` (picklable), in rank order, on every rank."""
        if self.world_size == 1:
            return [obj]
        import torch.distributed as dist

        gathered: list[Any] = [None] * self.world_size
        dist.all_gather_object(gathered, obj)
        return gathered

    def barrier(self) -> None:
        if self.world_size > 1:
            distributed().barrier()

    def raise_together(self, error: UserError | None, who: str) -> None:
        """Raise on every rank when any rank has an error: its own, else a pointer to the
        rank whose line says what went wrong."""
        if self.any_failed(error is not None):
            raise error or UserError(f"{who}: another rank failed on bad input (see its error line)")

    @staticmethod
    def _all_reduce(array: np.ndarray, op: str) -> np.ndarray:
        import torch.distributed as dist

        t = _tensor(array)
        dist.all_reduce(t, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
        return t.cpu().numpy()


def distributed():
    """torch.distributed when a process group is up, else None (single process)."""
    # torch is imported here, not at the top: planning and one-rank stages never need it.
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def _tensor(array: np.ndarray):
    """A copy of `array` as a tensor on the device the backend reduces on."""
    import torch
    import torch.distributed as dist

    t = torch.from_numpy(np.ascontiguousarray(array).copy())
    return t.cuda() if dist.get_backend() == "nccl" else t
