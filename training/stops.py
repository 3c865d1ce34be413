"""Why a run stops early: a preemption signal, or a non-finite loss or gradient norm.

* `PreemptFlag`: SIGTERM/SIGUSR2 only set a flag; at the next step boundary all ranks
  agree (the loop's all-reduce MAX), save together and exit with the run environment's
  preempted code;
* `FiniteWatch`: a device-side record of the first non-finite loss or grad norm, read
  (no extra host sync) at the next log step, save or validation; the loop stops with one
  line naming the step, the rank and loss or gradient, exits with the non-finite code
  and saves nothing after it.

Either ends the process through `TrainingStopped`.
"""

from __future__ import annotations

import signal
from dataclasses import dataclass
from typing import Any

import numpy as np

from base.ranks import Ranks

PREEMPT_SIGNALS = (signal.SIGTERM, signal.SIGUSR2)


class TrainingStopped(SystemExit):
    """Ends the stage process early with an exit code its runner understands (`RunEnv`'s)."""

    def __init__(self, code: int, message: str):
        super().__init__(code)
        self.message = message


class PreemptFlag:
    """SIGTERM/SIGUSR2 only record themselves; the loop acts at a step boundary."""

    def __init__(self) -> None:
        self.signum = 0
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, _frame) -> None:
        self.signum = signum

    def install(self) -> None:
        for sig in PREEMPT_SIGNALS:
            self._previous[sig] = signal.signal(sig, self._handle)

    def restore(self) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        self._previous.clear()


@dataclass(frozen=True)
class NonFinite:
    """The first step whose loss or gradient norm was not finite, and the rank that saw it."""

    step: int
    rank: int
    loss_bad: bool
    grad_bad: bool
    loss: float
    grad_norm: float

    def describe(self) -> str:
        # "non-finite loss at step N" whenever the loss was: the words the stage's readers know.
        what = "loss" if self.loss_bad else "gradient"
        finite = "" if self.loss_bad else "; the loss was finite"
        return (
            f"non-finite {what} at step {self.step} on rank {self.rank} "
            f"(loss {self.loss}, grad norm {self.grad_norm}{finite})"
        )


class FiniteWatch:
    """Which step first had a non-finite loss or grad norm on this rank, kept on the device.

    Noting a step is a few device ops and no host sync; `check` reads the record where the
    host waits anyway (a log step, a save, a validation), so a non-finite step is reported
    at the next of those, before anything is logged or saved.
    """

    LOSS, GRAD = 1.0, 2.0

    def __init__(self, device) -> None:
        import torch

        # step, kind (LOSS + GRAD bits; 0: all finite so far), loss, grad norm
        self.first = torch.zeros(4, dtype=torch.float64, device=device)
        self.pending = False  # steps noted since the last check

    def note(self, step: int, loss, grad_norm) -> None:
        import torch

        loss = loss.detach().to(self.first.device, torch.float64)
        grad_norm = grad_norm.detach().to(self.first.device, torch.float64)
        kind = (~torch.isfinite(loss)).to(torch.float64) * self.LOSS + (~torch.isfinite(grad_norm)).to(
            torch.float64
        ) * self.GRAD
        new = torch.stack([torch.full_like(kind, float(step)), kind, loss, grad_norm])
        self.first = torch.where((self.first[1] == 0) & (kind > 0), new, self.first)
        self.pending = True

    def check(self, ranks: Ranks, rank: int) -> NonFinite | None:
        """All ranks together: the earliest non-finite step, on the lowest rank that saw it."""
        if not self.pending:
            return None
        self.pending = False
        rows = np.zeros((ranks.world_size, 4), dtype=np.float64)
        rows[rank] = self.first.cpu().numpy()
        rows = ranks.sum(rows.ravel()).reshape(ranks.world_size, 4)  # each rank fills its own row
        seen = [(int(row[0]), r) for r, row in enumerate(rows) if row[1] > 0]
        if not seen:
            return None
        step, r = min(seen)
        kind = int(rows[r][1])
        return NonFinite(step, r, bool(kind & 1), bool(kind & 2), float(rows[r][2]), float(rows[r][3]))
