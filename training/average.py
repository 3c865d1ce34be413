"""An exponential moving average (EMA) of the trainable weights: what validation scores,
the best-validation snapshots hold and the export writes, while the optimizer keeps
stepping the raw weights.

After step t the average moves towards the weights by 1 − d_t, with
d_t = min(decay, (1 + t) / (10 + t)): the usual warm-up of the decay, so the first
steps' average is not held at the initial weights for thousands of steps.  The average
is part of every checkpoint (`CheckpointManager.save(average=...)`), so a resumed run
averages exactly as an uninterrupted one.  Frozen parameters never change, so their
average is themselves and they are not kept.
"""

from __future__ import annotations

import contextlib
from typing import Any


def decay_at(decay: float, step: int) -> float:
    """The decay of the update after `step` optimizer steps (step >= 1)."""
    return min(decay, (1.0 + step) / (10.0 + step))


class WeightAverage:
    def __init__(self, model, params: list, decay: float):
        import torch

        if not 0.0 < decay < 1.0:
            raise ValueError(f"weight average: decay must be in (0, 1), got {decay}")
        names = {id(p): name for name, p in model.named_parameters()}
        self.names = [names[id(p)] for p in params]
        self.params = params
        self.decay = decay
        with torch.no_grad():
            self.shadow = [p.detach().clone() for p in params]
        self.applied = False  # the weights are the average from now on (the end of training)

    def state(self) -> dict[str, Any]:
        """The average by parameter name: what a checkpoint saves and a resume fills in place."""
        return dict(zip(self.names, self.shadow))

    def update(self, step: int) -> None:
        """After optimizer step `step` (1-based)."""
        import torch

        with torch.no_grad():
            torch._foreach_lerp_(self.shadow, [p.detach() for p in self.params], 1.0 - decay_at(self.decay, step))

    def _swap(self) -> None:
        import torch

        with torch.no_grad():
            for p, s in zip(self.params, self.shadow):
                raw = p.detach().clone()
                p.copy_(s)
                s.copy_(raw)

    @contextlib.contextmanager
    def swapped_in(self):
        """The model holds the average inside the block, its raw weights again after it."""
        if self.applied:
            yield
            return
        self._swap()
        try:
            yield
        finally:
            self._swap()

    def apply(self) -> None:
        """Training is over: the model keeps the average for good."""
        import torch

        if not self.applied:
            with torch.no_grad():
                for p, s in zip(self.params, self.shadow):
                    p.copy_(s)
            self.applied = True
