"""The training loader: determinism, exact resume, rank sharding, world-size change, workers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from base.errors import UserError
from drive.cache.contract import ROW_KEYS, SAMPLE_KEYS
from drive.cache.loader import CacheLoader, epoch_seed
from drive.cache.shards import LogSamples, ShardWriter
from drive.cache.store import LatentCache, merge_shards
from model import get_config

TINY = get_config("tiny").data
ROWS = 24


def write_cache(folder: Path, rows: int = ROWS) -> Path:
    """A cache whose `target[:, 0, 0]` is the row number (so batches name their rows)."""
    shapes = TINY.shapes()
    rng = np.random.default_rng(0)
    arrays = {}
    for key in ROW_KEYS:  # the text features are made at the merge
        shape, dtype = shapes[key]
        np_dtype = np.dtype(str(dtype).removeprefix("torch."))
        arrays[key] = (
            (rng.standard_normal((rows, *shape)) * 0.1).astype(np_dtype)
            if np_dtype.kind == "f"
            else rng.integers(0, 255, (rows, *shape)).astype(np_dtype)
        )
    arrays["target"][:, 0, 0] = np.arange(rows)
    arrays["ego_status"][:, 4:] = 0
    arrays["ego_status"][:, 5] = 1
    splits = ["val" if i % 4 == 3 else "train" for i in range(rows)]
    writer = ShardWriter(folder / "shards", 0, TINY, "fp", ["log"])
    writer.add(LogSamples("log", arrays, [f"tok{i}" for i in range(rows)], splits, list(range(rows))))
    writer.commit()
    import json

    meta = json.loads((folder / "shards" / "shard-00000" / "shard.json").read_text())
    merge_shards(folder / "shards", [meta], folder / "cache", TINY, {})
    return folder / "cache"


@pytest.fixture(scope="module")
def cache(tmp_path_factory) -> LatentCache:
    return LatentCache.open(write_cache(tmp_path_factory.mktemp("loader")))


def rows_of(batch) -> list[int]:
    return [int(v) for v in batch["target"][:, 0, 0]]


def take(it, n: int) -> list[list[int]]:
    return [rows_of(next(it)) for _ in range(n)]


def test_order_is_a_function_of_seed_and_epoch_only(cache):
    a = CacheLoader(cache, 3, seed=7, split=None)
    b = CacheLoader(cache, 3, seed=7, split=None)
    torch.manual_seed(123)  # global RNG state must not matter
    first = [rows_of(x) for x in a]
    torch.manual_seed(999)
    assert first == [rows_of(x) for x in b]
    assert sorted(sum(first, [])) == list(range(ROWS))  # one epoch: every row once
    assert a.epoch == 1 and a.offset == 0
    second = [rows_of(x) for x in a]
    assert second != first and sorted(sum(second, [])) == list(range(ROWS))
    other = [rows_of(x) for x in CacheLoader(cache, 3, seed=8, split=None)]
    assert other != first
    gen = torch.Generator().manual_seed(epoch_seed(7, 0))
    assert sum(first, []) == torch.randperm(ROWS, generator=gen).tolist()


def test_split_selection_uses_the_index(cache):
    val = CacheLoader(cache, 2, seed=0, split="val", shuffle=False)
    assert sum((rows_of(b) for b in val), []) == [3, 7, 11, 15, 19, 23]
    train = CacheLoader(cache, 2, seed=0, split="train")
    assert all(r % 4 != 3 for b in train for r in rows_of(b))
    with pytest.raises(UserError, match="unknown split 'dev'"):
        CacheLoader(cache, 2, seed=0, split="dev")
    with pytest.raises(UserError, match="fewer than one global batch"):
        CacheLoader(cache, 4, seed=0, split="val", world_size=2)


def test_exact_resume_across_an_epoch_boundary(cache):
    straight = CacheLoader(cache, 5, seed=3, split=None).forever()
    expected = take(straight, 10)  # 4 batches per epoch (drop_last), so 2.5 epochs
    first = CacheLoader(cache, 5, seed=3, split=None)
    it = first.forever()
    got = take(it, 6)
    state = first.state_dict()
    assert (state["epoch"], state["offset"], state["samples_consumed"]) == (1, 10, 30)
    resumed = CacheLoader(cache, 5, seed=3, split=None)
    assert resumed.load_state_dict(state) is None
    got += take(resumed.forever(), 4)
    assert got == expected


def test_ranks_take_disjoint_slices_of_each_global_batch(cache):
    single = CacheLoader(cache, 6, seed=5, split=None)
    r0 = CacheLoader(cache, 3, seed=5, split=None, rank=0, world_size=2)
    r1 = CacheLoader(cache, 3, seed=5, split=None, rank=1, world_size=2)
    for whole, a, b in zip(single, r0, r1):
        assert rows_of(whole) == rows_of(a) + rows_of(b)
        assert not set(rows_of(a)) & set(rows_of(b))
    assert len(r0) == len(single) == ROWS // 6


def test_two_ranks_resume_as_one_from_the_same_sample(cache):
    r0 = CacheLoader(cache, 2, seed=11, split=None, rank=0, world_size=2)
    r1 = CacheLoader(cache, 2, seed=11, split=None, rank=1, world_size=2)
    i0, i1 = r0.forever(), r1.forever()
    take(i0, 3)
    take(i1, 3)
    state = r0.state_dict()
    assert state["samples_consumed"] == 12 == r1.state_dict()["samples_consumed"]
    after = [a + b for a, b in zip(take(i0, 5), take(i1, 5))]  # what 2 ranks would see next
    one = CacheLoader(cache, 4, seed=11, split=None, rank=0, world_size=1)
    notice = one.load_state_dict(state)
    assert notice is not None and "resuming epoch 0 at sample 12 with 1 x 4 (saved with 2 x 2)" in notice
    assert take(one.forever(), 5) == after


def test_a_state_for_other_data_is_refused(cache):
    state = CacheLoader(cache, 2, seed=1, split=None).state_dict()
    with pytest.raises(UserError, match="loader state: seed is 1, this loader has 2"):
        CacheLoader(cache, 2, seed=2, split=None).load_state_dict(state)
    with pytest.raises(UserError, match="loader state: split is None, this loader has 'train'"):
        CacheLoader(cache, 2, seed=1, split="train").load_state_dict(state)


def test_thread_workers_give_the_same_batches_and_stop_cleanly(cache):
    plain = [rows_of(b) for b in CacheLoader(cache, 4, seed=9, split=None)]
    threaded = CacheLoader(cache, 4, seed=9, split=None, workers=1, worker_mode="thread", prefetch=2)
    it = iter(threaded)
    got = take(it, 2)
    it.close()  # consumer stops early: position is what it received
    assert threaded.offset == 8
    got += [rows_of(b) for b in threaded]  # the rest of the epoch resumes at sample 8
    assert got == plain


@pytest.mark.process
def test_spawned_process_workers_give_the_same_batches(cache):
    reference = CacheLoader(cache, 4, seed=9, split=None)
    plain = [rows_of(b) for b in reference]
    plain_next = [rows_of(b) for b in reference]
    loader = CacheLoader(cache, 4, seed=9, split=None, workers=1, worker_mode="process")
    try:
        it = iter(loader)
        got = take(it, 2)
        it.close()  # stopped early; prefetched batches do not count
        assert loader.offset == 8
        got += [rows_of(b) for b in loader]
        again = [rows_of(b) for b in loader]  # persistent workers, next epoch
    finally:
        loader.close()
    assert got == plain
    assert again == plain_next


def test_batches_are_copies_with_the_contract_dtypes(cache):
    batch = next(iter(CacheLoader(cache, 4, seed=0, split=None)))
    shapes = TINY.shapes()
    for key in SAMPLE_KEYS:
        assert batch[key].dtype == shapes[key][1] and tuple(batch[key].shape) == (4, *shapes[key][0])
    before = cache.arrays["target"][0].clone()
    batch["target"].add_(100.0)
    assert torch.equal(cache.arrays["target"][0], before)


class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_data_wait_fraction_is_waiting_time_over_step_time(cache):
    clock = FakeClock()
    loader = CacheLoader(cache, 2, seed=0, split=None, clock=clock)
    gather = cache.gather

    def slow_gather(rows, keys):
        clock.now += 1.0  # each batch takes 1 s to arrive
        return gather(rows, keys)

    loader.cache = type(cache)(cache.path, cache.index, cache.layout, cache.arrays)
    loader.cache.gather = slow_gather
    for _ in loader:
        clock.now += 3.0  # each training step computes for 3 s
    figures = loader.reset_meter()
    assert figures["data_batches"] == ROWS // 2
    # Between consecutive batches: 3 s of compute + 1 s waiting -> 0.25 (first batch excluded).
    assert figures["data_wait_fraction"] == pytest.approx(0.25)
    assert figures["data_step_s"] == pytest.approx(4.0 * (ROWS // 2 - 1))
    assert loader.data_wait_fraction() == 0.0  # a fresh window
