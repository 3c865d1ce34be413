"""A build split over the ranks of one stage: each rank works through its own share,
writes what it did as one JSON part, and once all ranks know that none failed, every rank
reads every part, so all of them decide alike what comes next (skip budgets, required
splits) and rank 0 merges.  The latent cache and the metric cache are built this way."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from artifacts.atomic import write_json
from base.errors import UserError
from base.ranks import Ranks


def part_path(parts_dir: Path, rank: int, world_size: int) -> Path:
    return parts_dir / f"rank-{rank}-of-{world_size}.json"


def build_by_rank(
    share: Sequence[Any],
    work: Callable[[Any], None],
    part: Callable[[], dict],
    parts_dir: Path,
    *,
    rank: int,
    world_size: int,
    ranks: Ranks,
    who: str,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict]:
    """Run `work(item)` for each item of this rank's `share`, then write `part()` (only
    when no UserError was raised), raise on every rank if any rank failed, and return
    every rank's part in rank order.  `progress(done, total)` is told before each item
    and once at the end."""
    progress = progress or (lambda done, total: None)
    error: UserError | None = None
    try:
        for done, item in enumerate(share):
            progress(done, len(share))
            work(item)
        progress(len(share), len(share))
    except UserError as exc:
        error = exc
    if error is None:
        write_json(part_path(parts_dir, rank, world_size), part())
    ranks.raise_together(error, who)
    return [json.loads(part_path(parts_dir, r, world_size).read_text()) for r in range(world_size)]
