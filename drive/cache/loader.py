"""The training loader over a latent cache.

A batch is a gather from memory-mapped arrays (no decode).  Order is a function of
(seed, epoch) only: each epoch's permutation comes from a fresh `torch.Generator`
seeded from both, so it never depends on global RNG state, on worker count or on how
many ranks share the data.  Ranks split every *global* batch (`batch_size` x
`world_size` samples): rank r takes slice r.  The position is the number of samples
of the current epoch's permutation already handed out, which is what the state dict
stores; a different world size resumes from the same sample offset.

Workers: "thread" prefetches in a background thread (the gather is a memory copy that
releases the GIL); "process" uses DataLoader workers started with `spawn` (never fork:
OpenCV's thread pool and torchrl both break in forked children) that each open the
cache themselves and set `cv2.setNumThreads(0)`.
"""

from __future__ import annotations

import hashlib
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import torch

from base.errors import UserError
from drive.cache.contract import SAMPLE_KEYS
from drive.cache.store import LatentCache
from drive.cache.threads import cpu_threads

STATE_VERSION = 1


def epoch_seed(seed: int, epoch: int) -> int:
    """A 63-bit generator seed from (seed, epoch); stable across Python and torch versions."""
    digest = hashlib.sha256(f"brainwam-loader:{seed}:{epoch}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


@dataclass
class WaitMeter:
    """Time spent waiting for batches versus time between batches handed out."""

    wait_s: float = 0.0
    step_s: float = 0.0
    batches: int = 0

    def fraction(self) -> float:
        return self.wait_s / self.step_s if self.step_s > 0 else 0.0

    def as_dict(self) -> dict:
        return {
            "data_wait_fraction": self.fraction(),
            "data_wait_s": self.wait_s,
            "data_step_s": self.step_s,
            "data_batches": self.batches,
        }


class CacheLoader:
    """Deterministic, rank-sharded, resumable batches from a `LatentCache`."""

    def __init__(
        self,
        cache: LatentCache | str | Path,
        batch_size: int,
        *,
        seed: int,
        split: str | None = "train",
        rank: int = 0,
        world_size: int = 1,
        shuffle: bool = True,
        drop_last: bool = True,
        workers: int = 0,
        worker_mode: str = "thread",
        prefetch: int = 2,
        keys: tuple[str, ...] = SAMPLE_KEYS,
        clock=time.perf_counter,
    ) -> None:
        if batch_size < 1:
            raise UserError(f"loader: batch_size must be >= 1, got {batch_size}")
        if not 0 <= rank < world_size:
            raise UserError(f"loader: rank {rank} outside world size {world_size}")
        if worker_mode not in ("thread", "process"):
            raise UserError(f"loader: worker_mode {worker_mode!r} is not 'thread' or 'process'")
        self.cache = cache if isinstance(cache, LatentCache) else LatentCache.open(cache)
        self.batch_size = batch_size
        self.seed = int(seed)
        self.split = split
        self.rank = rank
        self.world_size = world_size
        self.shuffle = shuffle
        self.drop_last = drop_last
        self.workers = workers
        self.worker_mode = worker_mode
        self.prefetch = max(1, prefetch)
        self.keys = tuple(keys)
        self.rows = self.cache.rows_of(split)
        if len(self.rows) < self.global_batch and drop_last:
            raise UserError(
                f"loader: split {split!r} of {self.cache.path} has {len(self.rows)} samples, "
                f"fewer than one global batch ({self.batch_size} x {world_size} ranks)"
            )
        self.epoch = 0
        self.offset = 0  # samples of this epoch's order already handed out (all ranks)
        self.meter = WaitMeter()
        self._clock = clock
        self._last_yield: float | None = None
        self._dataloader = None

    # -- order ---------------------------------------------------------------------
    @property
    def global_batch(self) -> int:
        return self.batch_size * self.world_size

    def order(self, epoch: int) -> torch.Tensor:
        """Cache rows of `epoch` in the order every rank agrees on."""
        if not self.shuffle:
            return self.rows
        gen = torch.Generator().manual_seed(epoch_seed(self.seed, epoch))
        return self.rows[torch.randperm(len(self.rows), generator=gen)]

    def __len__(self) -> int:
        """Global batches per epoch."""
        n = len(self.rows)
        return n // self.global_batch if self.drop_last else -(-n // self.global_batch)

    def _plan(self, epoch: int, offset: int) -> list[tuple[int, torch.Tensor]]:
        """(offset after the batch, this rank's rows) for the rest of the epoch."""
        order = self.order(epoch)
        n = len(order)
        plan = []
        while offset < n and (not self.drop_last or offset + self.global_batch <= n):
            chunk = order[offset : offset + self.global_batch]
            # A short last batch (drop_last=False) is split as evenly as ranks allow.
            mine = torch.tensor_split(chunk, self.world_size)[self.rank]
            offset += len(chunk)
            plan.append((offset, mine))
        return plan

    # -- iteration -----------------------------------------------------------------
    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        """The remaining batches of the current epoch; afterwards the next epoch begins."""
        plan = self._plan(self.epoch, self.offset)
        source = self._batches(plan)
        try:
            for offset, batch in source:
                self.offset = offset
                self._mark_yield()
                yield batch
        finally:
            close = getattr(source, "close", None)
            if close:
                close()
        # Reached only when the epoch ran to its end (not when the consumer stopped early).
        self.epoch += 1
        self.offset = 0

    def forever(self) -> Iterator[dict[str, torch.Tensor]]:
        """Batches across epoch boundaries without end (for step-counted training)."""
        while True:
            yield from self

    def _mark_yield(self) -> None:
        now = self._clock()
        self.meter.batches += 1
        if self._last_yield is not None:
            self.meter.step_s += now - self._last_yield
        self._last_yield = now

    def _timed(self, fetch) -> tuple[int, dict]:
        start = self._clock()
        item = fetch()
        end = self._clock()
        if self._last_yield is not None:
            self.meter.wait_s += end - start
        return item

    def _batches(self, plan):
        if self.workers <= 0:
            for offset, rows in plan:
                # One thread: a parallel copy of a batch loses to its own wake-up cost.
                with cpu_threads(1):
                    item = self._timed(lambda o=offset, r=rows: (o, self.cache.gather(r, self.keys)))
                yield item
        elif self.worker_mode == "thread":
            yield from self._thread_batches(plan)
        else:
            yield from self._process_batches(plan)

    def _thread_batches(self, plan):
        out: queue.Queue = queue.Queue(maxsize=self.prefetch)
        stop = threading.Event()
        done = object()

        def put(item) -> bool:
            while not stop.is_set():
                try:
                    out.put(item, timeout=0.1)
                    return True
                except queue.Full:
                    continue
            return False

        def produce() -> None:
            try:
                for offset, rows in plan:
                    if not put((offset, self.cache.gather(rows, self.keys))):
                        return
            except BaseException as exc:  # handed to the consumer, raised there
                put(exc)
                return
            put(done)

        thread = threading.Thread(target=produce, name="cache-loader", daemon=True)
        thread.start()
        try:
            while True:
                item = self._timed(out.get)
                if item is done:
                    return
                if isinstance(item, BaseException):
                    raise item
                yield item
        finally:
            stop.set()
            thread.join()

    def _process_batches(self, plan):
        loader = self._ensure_dataloader()
        loader.sampler.plan = [rows for _, rows in plan]
        it = iter(loader)
        for offset, _ in plan:
            batch = self._timed(lambda: next(it))
            yield offset, batch

    def _ensure_dataloader(self):
        if self._dataloader is None:
            from torch.utils.data import DataLoader

            self._dataloader = DataLoader(
                _RowsDataset(str(self.cache.path), self.keys),
                batch_size=None,
                sampler=_PlanSampler(),
                num_workers=self.workers,
                multiprocessing_context="spawn",
                worker_init_fn=_worker_init,
                persistent_workers=True,
                prefetch_factor=self.prefetch,
            )
        return self._dataloader

    # -- metrics -------------------------------------------------------------------
    def data_wait_fraction(self) -> float:
        """Share of the time between batches spent waiting for the next one."""
        return self.meter.fraction()

    def reset_meter(self) -> dict:
        """Return the meter's figures since the last reset and start a new window."""
        figures = self.meter.as_dict()
        self.meter = WaitMeter()
        self._last_yield = None
        return figures

    # -- resume --------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {
            "version": STATE_VERSION,
            "seed": self.seed,
            "split": self.split,
            "num_rows": len(self.rows),
            "shuffle": self.shuffle,
            "drop_last": self.drop_last,
            "epoch": self.epoch,
            "offset": self.offset,
            "samples_consumed": self.samples_consumed,
            "batch_size": self.batch_size,
            "world_size": self.world_size,
        }

    @property
    def samples_consumed(self) -> int:
        """Samples handed out to all ranks since epoch 0 (epochs count their used length)."""
        per_epoch = len(self) * self.global_batch if self.drop_last else len(self.rows)
        return self.epoch * per_epoch + self.offset

    def load_state_dict(self, state: dict) -> str | None:
        """Continue from `state`; returns a one-line notice when the world size changed."""
        if state.get("version") != STATE_VERSION:
            raise UserError(f"loader state: version {state.get('version')!r}, expected {STATE_VERSION}")
        for key, mine in (
            ("seed", self.seed),
            ("split", self.split),
            ("num_rows", len(self.rows)),
            ("shuffle", self.shuffle),
            ("drop_last", self.drop_last),
        ):
            if state.get(key) != mine:
                raise UserError(
                    f"loader state: {key} is {state.get(key)!r}, this loader has {mine!r}; "
                    "the saved position does not apply to this data"
                )
        offset = int(state["offset"])
        if not 0 <= offset <= len(self.rows):
            raise UserError(f"loader state: offset {offset} outside the split's {len(self.rows)} samples")
        self.epoch = int(state["epoch"])
        self.offset = offset
        if (state["batch_size"], state["world_size"]) != (self.batch_size, self.world_size):
            return (
                f"loader: resuming epoch {self.epoch} at sample {offset} with {self.world_size} x "
                f"{self.batch_size} (saved with {state['world_size']} x {state['batch_size']})"
            )
        return None

    def close(self) -> None:
        """Stop process workers, if any."""
        if self._dataloader is not None:
            it = getattr(self._dataloader, "_iterator", None)
            if it is not None and hasattr(it, "_shutdown_workers"):
                it._shutdown_workers()
            self._dataloader = None


class _PlanSampler(torch.utils.data.Sampler):
    """Yields the row tensors the main process planned; set before each iteration."""

    def __init__(self) -> None:
        self.plan: list[torch.Tensor] = []

    def __iter__(self):
        return iter(list(self.plan))

    def __len__(self) -> int:
        return len(self.plan)


class _RowsDataset(torch.utils.data.Dataset):
    """Maps the cache lazily in whichever process reads it (never inherits a handle)."""

    def __init__(self, path: str, keys: tuple[str, ...]) -> None:
        self.path = path
        self.keys = keys
        self._cache: LatentCache | None = None
        self._pid: int | None = None

    def __getitem__(self, rows: torch.Tensor) -> dict[str, torch.Tensor]:
        import os

        if self._cache is None or self._pid != os.getpid():
            self._cache = LatentCache.open(self.path, check_rows=0)
            self._pid = os.getpid()
        return self._cache.gather(rows, self.keys)

    def __getstate__(self) -> dict:
        return {"path": self.path, "keys": self.keys, "_cache": None, "_pid": None}


def _worker_init(_worker_id: int) -> None:
    import cv2

    cv2.setNumThreads(0)
    cv2.ocl.setUseOpenCL(False)
    torch.set_num_threads(1)
