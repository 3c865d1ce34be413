"""A NAVSIM data split (log pickles, sensor blobs, maps) converted log by log.

`plan_import` lists the logs to convert (after the scene filter and `max_logs`);
`Importer.convert` turns one pickle into `<log_name>.mcap` and its log-set entry.  Maps
are read once per location and process, then cropped per log.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from drive.navsim.convert import convert_log
from drive.navsim.frames import parse_log
from drive.navsim.heap import collector_paused
from drive.navsim.maps import LocationMap, load_location
from drive.navsim.scene_filter import SceneFilter, read_scene_filter
from drive.navsim.source import NavsimError, load_log_pickle


@dataclass(frozen=True)
class Layout:
    root: Path
    split: str
    maps_root: Path

    @property
    def logs_dir(self) -> Path:
        return self.root / "navsim_logs" / self.split

    @property
    def sensor_dir(self) -> Path:
        return self.root / "sensor_blobs" / self.split


@dataclass(frozen=True)
class ImportPlan:
    pickles: list[Path]
    scene_filter: SceneFilter | None
    not_found: list[str]  # scene-filter logs absent from the split folder
    left_out: int  # logs beyond max_logs


def plan_import(layout: Layout, scene_filter: str = "", max_logs: int = 0) -> ImportPlan:
    if not layout.logs_dir.is_dir():
        raise NavsimError(
            f"{layout.logs_dir}: no such folder (expected navsim_logs/{layout.split}/ below {layout.root})"
        )
    pickles = sorted(p for p in layout.logs_dir.iterdir() if p.is_file() and p.suffix == ".pkl")
    others = sorted(p.name for p in layout.logs_dir.iterdir() if p.suffix != ".pkl" and not p.name.startswith("."))
    if others:
        # NAVSIM unpickles every entry of this folder: anything else there is a mistake.
        raise NavsimError(f"{layout.logs_dir}: {others[0]} is not a log pickle (.pkl)")
    filt = read_scene_filter(Path(scene_filter)) if scene_filter else None
    not_found: list[str] = []
    if filt is not None and filt.log_names is not None:
        have = {p.stem for p in pickles}
        not_found = sorted(filt.log_names - have)
        pickles = [p for p in pickles if p.stem in filt.log_names]
    if not pickles:
        raise NavsimError(f"{layout.logs_dir}: no log pickles" + (" named by the scene filter" if filt else ""))
    left_out = max(0, len(pickles) - max_logs) if max_logs > 0 else 0
    return ImportPlan(pickles[:max_logs] if max_logs > 0 else pickles, filt, not_found, left_out)


class Importer:
    def __init__(self, layout: Layout, out_dir: Path, map_radius: float) -> None:
        self.layout, self.out_dir, self.map_radius = layout, out_dir, map_radius
        self._maps: dict[str, LocationMap] = {}

    def location(self, name: str) -> LocationMap:
        if name not in self._maps:
            self._maps[name] = load_location(self.layout.maps_root, name)
        return self._maps[name]

    @property
    def map_read_s(self) -> float:
        return sum(m.read_s for m in self._maps.values())

    def convert(self, pickle_path: Path, scene_filter: SceneFilter | None) -> tuple[dict | None, dict]:
        """(log-set entry, stats); the entry is None when the scene filter keeps no frame."""
        with collector_paused():  # drive/navsim/heap.py
            return self._convert(pickle_path, scene_filter)

    def _convert(self, pickle_path: Path, scene_filter: SceneFilter | None) -> tuple[dict | None, dict]:
        start = time.perf_counter()
        obj, source_digest = load_log_pickle(pickle_path)
        frames = parse_log(obj, pickle_path)
        parse_s = time.perf_counter() - start
        name = frames[0].log_name
        tokens = None
        if scene_filter is not None and scene_filter.tokens is not None:
            tokens = sorted(f.token for f in frames if f.token in scene_filter.tokens)
            if not tokens:
                return None, {"frames": len(frames), "filtered_out": True}
        location = self.location(frames[0].map_location)
        out = self.out_dir / f"{name}.mcap"
        stats = convert_log(
            frames,
            location,
            self.layout.sensor_dir,
            out,
            map_radius=self.map_radius,
            source={
                "pickle": f"navsim_logs/{self.layout.split}/{pickle_path.name}",
                "pickle_sha256": source_digest,
                "data_split": self.layout.split,
            },
        )
        stats.parse_s = parse_s
        entry = {"file": out.name, "log_id": name, "bytes": out.stat().st_size}
        if tokens is not None:
            entry["tokens"] = tokens
        return entry, stats.to_json()
