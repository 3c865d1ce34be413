"""Bring a NAVSIM / OpenScene data split into the store as a `log-set` artifact.

Each log pickle of `<root>/navsim_logs/<split>/` (those the scene filter names, at most
`max_logs`) becomes `<log_name>.mcap` in the contract of docs/logs.md, with its camera
JPEGs from `<root>/sensor_blobs/<split>/` and the map around its path from the nuPlan
maps.  docs/navsim.md says what is converted and what is not.  Ranks take disjoint logs;
rank 0 writes `log_set.json` once every rank has finished (drive/navsim/split_import.py).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from base.errors import UserError
from pipeline import skips
from pipeline.program import Param, Program, StageContext, need_file, need_folder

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
    from drive.navsim.heap import keep_large_buffers_on_heap
    from drive.navsim.importer import Layout
    from drive.navsim.split_import import ImportConfig, import_split

    _check(ctx)
    keep_large_buffers_on_heap()
    p = ctx.params
    config = ImportConfig(
        scene_filter=p["scene_filter"],
        max_logs=p["max_logs"],
        map_radius=p["map_radius"],
        assign_split=p["assign_split"],
        on_bad_log=p["on_bad_log"],
        budget=skips.parse_budget(p["max_skipped"], f"stage {ctx.stage}: params.max_skipped"),
    )
    return import_split(
        Layout(Path(p["root"]), p["split"], _maps_root(p)),
        config,
        ctx.out_dir,
        ctx.checkpoint_dir / PARTS_DIR,
        where=ctx.stage,
        rank=ctx.rank,
        world_size=ctx.world_size,
        echo=ctx.log,
        progress=lambda done, total: ctx.progress(done, total, "logs"),
    )
