"""Agreement across the ranks of one stage: did any rank fail, and sums of counts.

A stage whose ranks meet bad input at different places must still reach every
collective together: each rank reports whether it failed, all learn whether any did, and
all raise.  With one rank (or no process group) every call is a no-op.
"""

from __future__ import annotations

import numpy as np

from base.errors import UserError


class Ranks:
    def __init__(self, world_size: int = 1) -> None:
        self.world_size = world_size

    def any_failed(self, failed: bool) -> bool:
        if self.world_size == 1:
            return failed
        return bool(self._all_reduce(np.array([int(failed)], dtype=np.int64), "max")[0])

    def sum(self, array: np.ndarray) -> np.ndarray:
        if self.world_size == 1:
            return array
        return self._all_reduce(array, "sum")

    def raise_together(self, error: UserError | None, who: str) -> None:
        """Raise on every rank when any rank has an error: its own, else a pointer to the
        rank whose line says what went wrong."""
        if self.any_failed(error is not None):
            raise error or UserError(f"{who}: another rank failed on bad input (see its error line)")

    @staticmethod
    def _all_reduce(array: np.ndarray, op: str) -> np.ndarray:
        # torch is imported here, not at the top: planning and one-rank stages never need it.
        import torch
        import torch.distributed as dist

        t = torch.from_numpy(np.ascontiguousarray(array).copy())
        if dist.get_backend() == "nccl":
            t = t.cuda()
        dist.all_reduce(t, op=dist.ReduceOp.MAX if op == "max" else dist.ReduceOp.SUM)
        return t.cpu().numpy()
