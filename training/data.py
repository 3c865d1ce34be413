"""Where the batches come from: the `DataSource` protocol and the epoch-ordered sources.

A program's `build_data(DataSpec)` returns a DataSource.  `EpochSource` serves indexed
samples in epochs, each rank its slice of every global batch, at a position that depends
only on the global sample count (so a run can resume on another world size);
`ShuffledSource` is one whose epoch order is drawn from (seed, epoch).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

from base.errors import UserError
from base.seeds import derive_seed
from training.config import DataSpec


class DataSource(Protocol):
    """Batches in a deterministic order with an exactly restorable position.

    `global_batch` is the number of samples all ranks together take per micro-batch.
    A source that also defines `seek(samples_seen)` can be resumed on another world
    size (its position is a function of the global sample count).
    """

    global_batch: int

    def next_batch(self) -> Any: ...

    def state_dict(self) -> dict[str, int]: ...

    def load_state_dict(self, state: dict[str, int]) -> None: ...


class EpochSource:
    """A DataSource over `num_samples` indexed samples, in epochs, split across ranks.

    `order(epoch)` is the epoch's permutation of the sample indices (every rank computes
    the same one); global batch b of an epoch is its slice [b*G, (b+1)*G), of which rank
    r takes the r-th 1/world part, handed to `fetch`.  The ragged tail of an epoch is
    skipped so every global batch is whole.  The position (epoch, batch) depends only on
    the global number of samples consumed, so `seek` can reposition for another world size.
    """

    def __init__(
        self,
        order: Callable[[int], Any],
        fetch: Callable[[Any], Any],
        num_samples: int,
        global_batch: int,
        spec: DataSpec,
        where: str = "data",
    ):
        if global_batch < 1 or global_batch % spec.world_size:
            raise UserError(
                f"{where}: batch size {global_batch} is not a positive multiple of world size {spec.world_size}"
            )
        if num_samples < global_batch:
            raise UserError(f"{where}: {num_samples} samples < batch size {global_batch}")
        self.order = order
        self.fetch = fetch
        self.global_batch = global_batch
        self.local_batch = global_batch // spec.world_size
        self.batches_per_epoch = num_samples // global_batch
        self.rank = spec.rank
        self.epoch = 0
        self.batch = 0
        self._order: tuple[int, Any] | None = None

    def _epoch_order(self):
        if self._order is None or self._order[0] != self.epoch:
            self._order = (self.epoch, self.order(self.epoch))
        return self._order[1]

    def next_batch(self) -> Any:
        start = self.batch * self.global_batch + self.rank * self.local_batch
        picked = self._epoch_order()[start : start + self.local_batch]
        self.batch += 1
        if self.batch == self.batches_per_epoch:
            self.epoch, self.batch = self.epoch + 1, 0
        return self.fetch(picked)

    def state_dict(self) -> dict[str, int]:
        return {"epoch": self.epoch, "batch": self.batch, "global_batch": self.global_batch}

    def load_state_dict(self, state: dict[str, int]) -> None:
        if int(state["global_batch"]) != self.global_batch:
            raise UserError(
                f"data position was saved for batch size {state['global_batch']}, this run uses {self.global_batch}"
            )
        self.epoch, self.batch = int(state["epoch"]), int(state["batch"])

    def seek(self, samples_seen: int) -> None:
        if samples_seen % self.global_batch:
            raise UserError(
                f"data position: {samples_seen} samples is not a whole number of batches of {self.global_batch}"
            )
        self.epoch, self.batch = divmod(samples_seen // self.global_batch, self.batches_per_epoch)


class ShuffledSource(EpochSource):
    """An EpochSource whose epoch order is a permutation drawn from (seed, epoch)."""

    def __init__(
        self, fetch: Callable[[Any], Any], num_samples: int, global_batch: int, spec: DataSpec, where: str = "data"
    ):
        def order(epoch: int):
            import torch

            gen = torch.Generator().manual_seed(derive_seed(spec.seed, "data-order", epoch))
            return torch.randperm(num_samples, generator=gen)

        super().__init__(order, fetch, num_samples, global_batch, spec, where)
