"""The latent cache as a BrainWAM training stage reads it: the trainer's data source, the
check of one row against the model's batch contract, and the train split's statistics
the model's standardisation buffers take."""

from __future__ import annotations

from typing import Any

from base.errors import UserError
from training.config import DataSpec
from training.data import EpochSource


class CacheSource(EpochSource):
    """The trainer's DataSource over the latent cache's train split.

    `global_batch` samples per micro-batch across all ranks; rank r gets its slice.  The
    epoch order is `CacheLoader.order` (the one every loader of this split and seed uses).
    """

    def __init__(
        self, cache, global_batch: int, seed: int, rank: int, world_size: int, split: str = "train", where: str = "data"
    ):
        from drive.cache.loader import CacheLoader
        from drive.cache.threads import cpu_threads

        if global_batch < 1 or global_batch % world_size:
            raise UserError(f"{where}: batch size {global_batch} is not a positive multiple of world size {world_size}")
        loader = CacheLoader(
            cache, global_batch // world_size, seed=seed, split=split, rank=rank, world_size=world_size, workers=0
        )

        def fetch(rows):
            # One thread: a parallel copy of a small batch loses to its own wake-up cost.
            with cpu_threads(1):
                return loader.cache.gather(rows, loader.keys)

        super().__init__(loader.order, fetch, len(loader.rows), global_batch, DataSpec(seed, rank, world_size), where)


def open_cache(artifact, cfg) -> Any:
    """Open the latent cache and check one row against the model's batch contract."""
    from drive.cache.store import LatentCache
    from model import validate_batch

    cache = LatentCache.open(artifact.path)
    if len(cache) == 0:
        raise UserError(f"latent cache {artifact.path}: holds no samples")
    try:
        validate_batch(cache.gather([0]), cfg)
    except UserError as exc:
        raise UserError(f"latent cache {artifact.path} does not fit model config {cfg.name!r}: {exc}") from None
    return cache


def train_action_statistics(cache, cfg) -> Any:
    """The action standardisation's std over the cache's train split
    (model.brainwam.action_statistics), or None where `cfg.action_norm` keeps none."""
    from model.brainwam import action_statistics

    if cfg.action_norm != "train":
        return None
    rows = cache.rows_of("train")
    if len(rows) == 0:
        raise UserError(f"latent cache {cache.path}: the train split is empty (the action statistics come from it)")
    batch = cache.gather(rows, ("target", "ego_status"))
    return action_statistics(cfg, batch["target"], batch["ego_status"])


def train_ego_statistics(cache) -> tuple[Any, Any]:
    """(mean, std) of the ego inputs over the cache's train split (model.brainwam.ego_statistics):
    exactly rounded sums, so every rank and every attempt gets the same bits."""
    from model.brainwam import ego_statistics

    rows = cache.rows_of("train")
    if len(rows) == 0:
        raise UserError(f"latent cache {cache.path}: the train split is empty (the ego statistics come from it)")
    batch = cache.gather(rows, ("ego_history", "ego_status"))
    return ego_statistics(batch["ego_history"], batch["ego_status"])
