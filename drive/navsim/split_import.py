"""A whole NAVSIM split imported as a `log-set` artifact, with ranks taking disjoint logs.

Each rank converts its share of the planned logs (`Importer.convert`), skipping the ones
that cannot be converted unless told to fail, and writes what it did to a part file.
Once every rank has finished, rank 0 merges the parts, checks the skip budget, writes
`log_set.json` and returns the import's metrics: what was converted, skipped and left
out (`pipeline/skips.py`), the throughput and the time of each phase.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from artifacts.atomic import write_json
from base.errors import UserError
from base.ranks import Ranks
from drive.logs.logset import FORMAT, LOG_SET_FILE, VERSION
from drive.navsim.convert import TIMES
from drive.navsim.importer import Importer, Layout, plan_import
from drive.navsim.scene_filter import SceneFilter
from pipeline import skips

IMPORTER = "import_navsim"  # the log set's `importer`: the stage that wrote it


@dataclass(frozen=True)
class ImportConfig:
    scene_filter: str = ""  # a NAVSIM scene-filter YAML; empty: every frame of every log
    max_logs: int = 0  # convert at most this many logs; 0: all
    map_radius: float = 120.0  # metres of map kept around each log's driven path
    assign_split: str = ""  # every log's scene split; empty: the caches assign splits by log
    on_bad_log: str = "skip"  # or "fail"
    budget: skips.Budget = skips.Budget(skips.ANY)  # skipped logs allowed (`max_skipped`)


def import_split(
    layout: Layout,
    config: ImportConfig,
    out_dir: Path,
    parts_dir: Path,
    *,
    where: str,
    rank: int = 0,
    world_size: int = 1,
    ranks: Ranks | None = None,
    echo: Callable[[str], None],
    progress: Callable[[int, int], None],
) -> dict:
    """Convert this rank's logs into `out_dir`; on rank 0, once all ranks are done, write
    `log_set.json` and return the metrics (other ranks return {}).  A bad input on any
    rank raises on every rank; its messages start with `where` (the stage).  `echo` prints
    a line per log; `progress(done, total)` counts this rank's logs."""
    plan = plan_import(layout, config.scene_filter, config.max_logs)
    importer = Importer(layout, out_dir, config.map_radius)
    ranks = ranks or Ranks(world_size)
    error: UserError | None = None
    start = time.perf_counter()
    try:
        part = _convert_share(importer, plan.pickles[rank::world_size], plan.scene_filter, config, echo, progress)
    except UserError as exc:
        error = exc
    if error is None:
        part.update(seconds=time.perf_counter() - start, map_read_s=importer.map_read_s)
        write_json(parts_dir / f"rank-{rank}-of-{world_size}.json", part)
    ranks.raise_together(error, where)
    if rank != 0:
        return {}
    merged = [json.loads((parts_dir / f"rank-{r}-of-{world_size}.json").read_text()) for r in range(world_size)]
    entries = sorted((e for m in merged for e in m["entries"]), key=lambda e: e["log_id"])
    stats = {k: v for m in merged for k, v in m["stats"].items()}
    skipped = sorted((s for m in merged for s in m["skipped"]), key=lambda s: s["item"])
    skipped += [
        skips.record(name, f"named by the scene filter but not in navsim_logs/{layout.split}")
        for name in plan.not_found
    ]
    skips.check(skipped, len(plan.pickles) + len(plan.not_found), config.budget, what="logs", where=where)
    if not entries:
        raise UserError(f"{where}: no log converted: the scene filter keeps no frame of the {len(plan.pickles)} logs")
    write_json(
        out_dir / LOG_SET_FILE,
        {
            "format": FORMAT,
            "version": VERSION,
            "source": str(layout.root.resolve()),
            "importer": IMPORTER,
            "split": layout.split,
            "logs": entries,
        },
    )
    wall = time.perf_counter() - start  # rank 0's: every rank converts at once
    return _metrics(entries, stats, skipped, merged, plan.left_out, wall, world_size)


def _convert_share(
    importer: Importer,
    mine: list[Path],
    scene_filter: SceneFilter | None,
    config: ImportConfig,
    echo: Callable[[str], None],
    progress: Callable[[int, int], None],
) -> dict:
    """This rank's part: the log-set entries and stats of its converted logs, the skip
    records of the bad ones, and the names of those the scene filter keeps nothing of."""
    entries, stats, skipped, filtered = [], {}, [], []
    for done, path in enumerate(mine):
        progress(done, len(mine))
        try:
            entry, log_stats = importer.convert(path, scene_filter)
        except UserError as exc:
            if config.on_bad_log == "fail":
                raise
            skipped.append(skips.record(path.stem, exc))
            echo(f"skipped log {path.stem}: {skipped[-1]['reason']}")
            continue
        if entry is None:
            filtered.append(path.stem)
            continue
        if config.assign_split:
            entry["split"] = config.assign_split
        entries.append(entry)
        stats[entry["log_id"]] = log_stats
        lost = sum(log_stats["skipped_images"].values())
        echo(
            f"{entry['log_id']}: {log_stats['frames']} frames, {log_stats['images']} images"
            + (f", {lost} images left out" if lost else "")
            + (f", {log_stats['dropped_source_frames']} source frames missing" if log_stats["gaps"] else "")
        )
    progress(len(mine), len(mine))
    return {"entries": entries, "stats": stats, "skipped": skipped, "filtered": filtered}


def _metrics(
    entries: list[dict],
    stats: dict[str, dict],
    skipped: list[dict],
    merged: list[dict],
    left_out_by_max_logs: int,
    wall: float,
    world_size: int,
) -> dict:
    """The stage's metrics from the merged parts: counts, losses, throughput, phase times."""
    frames = sum(s["frames"] for s in stats.values())
    busy = sum(m["seconds"] for m in merged)
    totals = {k: round(sum(s[k] for s in stats.values()), 3) for k in TIMES}
    totals["map_read_s"] = round(sum(m["map_read_s"] for m in merged), 3)
    missing: dict[str, int] = {}
    for s in stats.values():
        for reason, n in s["skipped_images"].items():
            missing[reason] = missing.get(reason, 0) + n
    dropped = sum(s["dropped_source_frames"] for s in stats.values())
    return {
        "logs": len(entries),
        "frames": frames,
        "images": sum(s["images"] for s in stats.values()),
        "bytes": sum(e["bytes"] for e in entries),
        skips.METRICS_KEY: skipped,
        "filtered_out_logs": sorted(n for m in merged for n in m["filtered"]),
        "left_out_by_max_logs": left_out_by_max_logs,
        "images_skipped": missing,
        "dropped_source_frames": dropped,
        skips.LEFT_OUT_KEY: _left_out(stats, missing, dropped),
        "frames_per_s": round(frames / busy, 2) if busy > 0 else 0.0,
        "throughput": {
            "logs_per_s": round(len(entries) / wall, 3) if wall > 0 else 0.0,
            "frames_per_s": round(frames / wall, 3) if wall > 0 else 0.0,
            "wall_s": round(wall, 3),
        },
        "seconds": totals,
        "world_size": world_size,
        "per_log": stats,
    }


def _left_out(stats: dict[str, dict], missing: dict[str, int], dropped: int) -> list[dict]:
    """What `brainwam run` prints of the kept logs' losses: the camera images left out
    (by reason) and the frames their pickles lack (time gaps), with the first few of each."""
    out = []
    logs = sorted(stats)  # the examples in log order
    if missing:
        out.append(
            skips.left_out(
                "camera images",
                sum(missing.values()),
                [e for log in logs for e in stats[log]["examples"]],
                detail=", ".join(f"{reason} {n}" for reason, n in sorted(missing.items())),
            )
        )
    if dropped:
        gaps = sum(stats[log]["gaps"] for log in logs)
        with_gaps = sum(1 for log in logs if stats[log]["gaps"])
        out.append(
            skips.left_out(
                "source frames",
                dropped,
                [e for log in logs for e in stats[log]["gap_examples"]],
                examples=gaps,
                detail=f"absent from the pickles: {_n(gaps, 'time gap')} in {_n(with_gaps, 'log')}; no scene crosses a gap",
            )
        )
    return out


def _n(count: int, noun: str) -> str:
    return f"{count} {noun}" + ("" if count == 1 else "s")
