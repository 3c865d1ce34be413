"""Bring a NAVSIM / OpenScene data split into the store as a `log-set` artifact.

Each log pickle of `<root>/navsim_logs/<split>/` (those the scene filter names, at most
`max_logs`) becomes `<log_name>.mcap` in the contract of docs/logs.md, with its camera
JPEGs from `<root>/sensor_blobs/<split>/` and the map around its path from the nuPlan
maps.  docs/navsim.md says what is converted and what is not.  Ranks take disjoint logs;
rank 0 writes `log_set.json` once every rank has finished.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from base.errors import UserError
from pipeline import skips
from pipeline.program import Param, Program, StageContext, need_file, need_folder

LOG_SET_FILE = "log_set.json"
PARTS_DIR = "import-parts"
SPLITS = ("train", "val", "test")


def _maps_root(params: dict) -> Path:
    return Path(params["maps_root"]) if params["maps_root"] else Path(params["root"]) / "maps"


def observe(params: dict[str, Any]) -> dict:
    """What the import reads, cheaply: the pickles, the scene filter, the map files (sensor
    blobs are not listed: millions of files; a changed blob needs --force)."""
    logs = Path(params["root"]) / "navsim_logs" / params["split"]
    files = sorted(p for p in logs.iterdir() if p.is_file()) if logs.is_dir() else []
    seen = {"logs": [[p.name, p.stat().st_size, p.stat().st_mtime_ns] for p in files]}
    maps = _maps_root(params)
    if maps.is_dir():
        seen["maps"] = [
            [p.relative_to(maps).as_posix(), p.stat().st_size, p.stat().st_mtime_ns]
            for p in sorted(maps.rglob("*"))
            if p.is_file() and p.suffix in (".gpkg", ".json")
        ]
    if params["scene_filter"]:
        f = Path(params["scene_filter"])
        seen["scene_filter"] = [f.stat().st_size, f.stat().st_mtime_ns] if f.is_file() else "missing"
    return seen


def preflight(params: dict[str, Any]) -> list[tuple[str, str]]:
    """The paths the import reads, checked before any stage starts: the root, its split
    folders (named as `split`'s), the maps root and the scene filter when given."""
    root = Path(params["root"])
    problems = need_folder("root", params["root"], required="the dataset root (navsim_logs/, sensor_blobs/, maps/)")
    below_root = [] if problems else [root / top / params["split"] for top in ("navsim_logs", "sensor_blobs")]
    for folder in below_root:  # the folders below a missing root would only repeat it
        problems += need_folder("split", folder)
    if params["maps_root"] or below_root:
        problems += need_folder("maps_root", _maps_root(params))
    return problems + need_file("scene_filter", params["scene_filter"])


PROGRAM = Program(
    name="import_navsim",
    output_kind="log-set",
    params={
        "root": Param(str, "", "dataset root holding navsim_logs/<split>/, sensor_blobs/<split>/ and maps/"),
        "split": Param(str, "mini", "the data split folder: mini, trainval, test, ..."),
        "maps_root": Param(str, "", "nuPlan maps root (default <root>/maps)"),
        "scene_filter": Param(str, "", "optional NAVSIM scene-filter YAML (navtrain / navtest style)"),
        "max_logs": Param(int, 0, "convert at most this many logs (0: all), for trials"),
        "map_radius": Param(float, 120.0, "metres of map kept around each log's driven path (>= 100)"),
        "assign_split": Param(
            str, "", "give every log this scene split (train, val or test); empty: the caches assign splits by log"
        ),
        "on_bad_log": Param(
            str, "skip", "a log that cannot be converted: skip it (printed) or fail", choices=("skip", "fail")
        ),
        "max_skipped": Param(str, "any", "skipped logs allowed: a count ('2'), a share ('25%') or 'any' short of all"),
    },
    doc="Converts a NAVSIM / OpenScene split (log pickles, sensor blobs, nuPlan maps) into MCAP logs.",
    observe=observe,
    preflight=preflight,
)


def _check(ctx: StageContext) -> None:
    p = ctx.params
    if not p["root"] or not Path(p["root"]).is_dir():
        raise UserError(f"stage {ctx.stage}: params.root: {p['root']!r} is not a folder")
    if p["assign_split"] and p["assign_split"] not in SPLITS:
        raise UserError(f"stage {ctx.stage}: params.assign_split: {p['assign_split']!r} is not one of {list(SPLITS)}")
    if p["map_radius"] < 100.0:
        raise UserError(
            f"stage {ctx.stage}: params.map_radius: {p['map_radius']} m is less than the 100 m "
            "that scenes and NAVSIM's metric cache use"
        )
    if p["max_logs"] < 0:
        raise UserError(f"stage {ctx.stage}: params.max_logs: must be >= 0, got {p['max_logs']}")


def main(ctx: StageContext) -> dict:
    from artifacts.atomic import write_json
    from base.ranks import Ranks
    from drive.navsim.convert import TIMES
    from drive.navsim.heap import keep_large_buffers_on_heap
    from drive.navsim.importer import Importer, Layout, plan_import

    _check(ctx)
    keep_large_buffers_on_heap()
    p = ctx.params
    budget = skips.parse_budget(p["max_skipped"], f"stage {ctx.stage}: params.max_skipped")
    layout = Layout(Path(p["root"]), p["split"], _maps_root(p))
    plan = plan_import(layout, p["scene_filter"], p["max_logs"])
    importer = Importer(layout, ctx.out_dir, p["map_radius"])
    ranks = Ranks(ctx.world_size)
    parts = ctx.checkpoint_dir / PARTS_DIR
    entries, stats, skipped, filtered = [], {}, [], []
    error: UserError | None = None
    start = time.perf_counter()
    mine = plan.pickles[ctx.rank :: ctx.world_size]
    try:
        for done, path in enumerate(mine):
            ctx.progress(done, len(mine), "logs")
            try:
                entry, log_stats = importer.convert(path, plan.scene_filter)
            except UserError as exc:
                if p["on_bad_log"] == "fail":
                    raise
                skipped.append(skips.record(path.stem, exc))
                ctx.log(f"skipped log {path.stem}: {skipped[-1]['reason']}")
                continue
            if entry is None:
                filtered.append(path.stem)
                continue
            if p["assign_split"]:
                entry["split"] = p["assign_split"]
            entries.append(entry)
            stats[entry["log_id"]] = log_stats
            lost = sum(log_stats["skipped_images"].values())
            ctx.log(
                f"{entry['log_id']}: {log_stats['frames']} frames, {log_stats['images']} images"
                + (f", {lost} images left out" if lost else "")
                + (f", {log_stats['dropped_source_frames']} source frames missing" if log_stats["gaps"] else "")
            )
        ctx.progress(len(mine), len(mine), "logs")
    except UserError as exc:
        error = exc
    if error is None:
        write_json(
            parts / f"rank-{ctx.rank}-of-{ctx.world_size}.json",
            {
                "entries": entries,
                "stats": stats,
                "skipped": skipped,
                "filtered": filtered,
                "seconds": time.perf_counter() - start,
                "map_read_s": importer.map_read_s,
            },
        )
    ranks.raise_together(error, ctx.stage)
    if not ctx.is_rank0:
        return {}
    merged = [json.loads((parts / f"rank-{r}-of-{ctx.world_size}.json").read_text()) for r in range(ctx.world_size)]
    all_entries = sorted((e for m in merged for e in m["entries"]), key=lambda e: e["log_id"])
    all_stats = {k: v for m in merged for k, v in m["stats"].items()}
    all_skipped = sorted((s for m in merged for s in m["skipped"]), key=lambda s: s["item"])
    all_skipped += [
        skips.record(name, f"named by the scene filter but not in navsim_logs/{p['split']}") for name in plan.not_found
    ]
    skips.check(all_skipped, len(plan.pickles) + len(plan.not_found), budget, what="logs", where=ctx.stage)
    if not all_entries:
        raise UserError(
            f"{ctx.stage}: no log converted: the scene filter keeps no frame of the {len(plan.pickles)} logs"
        )
    write_json(
        ctx.out_dir / LOG_SET_FILE,
        {
            "format": "brainwam.log-set",
            "version": 1,
            "source": str(layout.root.resolve()),
            "importer": "import_navsim",
            "split": p["split"],
            "logs": all_entries,
        },
    )
    frames = sum(s["frames"] for s in all_stats.values())
    busy = sum(m["seconds"] for m in merged)
    wall = time.perf_counter() - start  # rank 0's: every rank converts at once
    totals = {k: round(sum(s[k] for s in all_stats.values()), 3) for k in TIMES}
    totals["map_read_s"] = round(sum(m["map_read_s"] for m in merged), 3)
    missing: dict[str, int] = {}
    for s in all_stats.values():
        for reason, n in s["skipped_images"].items():
            missing[reason] = missing.get(reason, 0) + n
    dropped = sum(s["dropped_source_frames"] for s in all_stats.values())
    return {
        "logs": len(all_entries),
        "frames": frames,
        "images": sum(s["images"] for s in all_stats.values()),
        "bytes": sum(e["bytes"] for e in all_entries),
        skips.METRICS_KEY: all_skipped,
        "filtered_out_logs": sorted(n for m in merged for n in m["filtered"]),
        "left_out_by_max_logs": plan.left_out,
        "images_skipped": missing,
        "dropped_source_frames": dropped,
        skips.LEFT_OUT_KEY: _left_out(all_stats, missing, dropped),
        "frames_per_s": round(frames / busy, 2) if busy > 0 else 0.0,
        "throughput": {
            "logs_per_s": round(len(all_entries) / wall, 3) if wall > 0 else 0.0,
            "frames_per_s": round(frames / wall, 3) if wall > 0 else 0.0,
            "wall_s": round(wall, 3),
        },
        "seconds": totals,
        "world_size": ctx.world_size,
        "per_log": all_stats,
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
