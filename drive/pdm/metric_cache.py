"""The metric cache: for each evaluation scene, what the PDM scorer needs, precomputed.

Each scene becomes a `drive.pdm.SceneInputs` (map polygons near the ego, the route,
agent boxes at 10 Hz, red lane connectors per step, the human trajectory and its past,
and the PDM-Closed reference plan that normalises ego progress, with the simulated
states of that plan and of the human's, so that scoring never simulates them again),
saved as one safetensors file (header JSON in its metadata, no pickle), plus the current
front JPEG for plots.  Layout of the artifact:

    index.json                  format, version, scenes by token (file, log, split, time,
                                events, stratum), per-log records (split, scenes, dropped
                                anchors, skip reason)
    skipped.json                logs left out, with the reason
    scenes/<token>.safetensors  SceneInputs.save()
    scenes/<token>.front.jpg    the current front camera frame

Every log, whatever its split, goes through the acceptance contract of drive/logs/logset.py,
the one the latent cache applies, so both caches skip exactly the same logs; a scene of
an accepted log that cannot become scorer inputs is an error, never a skip.  Ranks take
disjoint logs (round-robin over the sorted names); rank 0 writes the index.

A scene's `events` are the names of its log's event windows (`LogEntry.event_windows`:
(event, start_ns, end_ns) on the scenes' clock) that overlap its future horizon
[t0, t0 + 4 s], both ends included; `stratum` is the log's.  Both are optional in the
index: a cache written before they existed reads as no events and no stratum.
Version 3: scenes simulated as NAVSIM simulates them (scene-inputs format 3).
Version 4: NAVSIM's PDM-Closed, its reference per scoring version (scene-inputs format 4).
The route (`Route`: on-route ids, the centreline) is the scene's, which the cutter builds by
NAVSIM's rule from the route's roadblocks (drive/logs/route.py `navsim_route`,
docs/scoring.md "The route centreline"); that changed what a v4 file holds, not its format,
so the version stays and a cache built before is rebuilt through the stage's code version.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from artifacts.atomic import write_bytes, write_json
from artifacts.rank_parts import build_by_rank
from base.errors import CorruptArtifactError, UserError
from base.ranks import Ranks
from drive.logs.logset import (
    CutLog,
    LogSet,
    accept_log,
    as_log_set,
    dropped_totals,
    log_record,
    require_scenes,
    require_splits,
)
from drive.logs.reader import LogError
from drive.logs.scenes import FUTURE_S, Scene
from drive.pdm.inputs import (
    CATEGORIES,
    FORMAT_VERSION,
    N_STATE,
    SIMULATIONS,
    Agents,
    EgoHistory,
    EgoState,
    Lanes,
    MapData,
    Polygons,
    Route,
    SceneInputs,
    TrafficLights,
)
from drive.pdm.scorer import with_reference_states
from pipeline import skips

FORMAT = "brainwam-metric-cache"
# 2: scenes hold the simulated states of PDM-Closed's and the human's plans; 3: NAVSIM's
# simulation; 4: NAVSIM's PDM-Closed and its reference rollout per scoring version
VERSION = 4
INDEX = "index.json"
SKIPPED = "skipped.json"
SCENES = "scenes"
EVAL_SPLITS = ("val", "test")
PARTS = "metric-parts"
HORIZON_NS = round(FUTURE_S[-1] * 1e9)  # a scene's future: t0 .. t0 + 4 s


# ---------------------------------------------------------------------------- conversion


def _polygons(elements, kind: str):

    chosen = [e for e in elements if e.kind == kind]
    return Polygons(tuple(e.id for e in chosen), tuple(np.asarray(e.polygon, float) for e in chosen))


def _lanes(elements, kind: str, where: str):

    chosen = [e for e in elements if e.kind == kind]
    for e in chosen:
        if e.centerline is None or len(e.centerline) < 2:
            raise UserError(f"{where}: map {kind} {e.id!r} has no centerline")
    return Lanes(
        tuple(e.id for e in chosen),
        tuple(np.asarray(e.polygon, float) for e in chosen),
        tuple(np.asarray(e.centerline, float)[:, :2] for e in chosen),
    )


def _agents(scene: Scene, where: str):

    boxes = np.asarray(scene.agents.boxes, float)  # [S, N, 8]
    valid = np.asarray(scene.agents.valid, bool)  # [S, N]
    n = len(scene.agents.track_ids)
    for tid, cat in zip(scene.agents.track_ids, scene.agents.categories):
        if cat not in CATEGORIES:
            raise UserError(f"{where}: agent {tid!r} has category {cat!r}, not one of {list(CATEGORIES)}")
    sizes = np.zeros((n, 3))
    for i in range(n):
        seen = np.flatnonzero(valid[:, i])
        # Size from the first sighting (boxes do not change size); unseen tracks get a unit box.
        sizes[i] = boxes[seen[0], i, 3:6] if len(seen) else (1.0, 1.0, 1.0)
    poses = np.where(valid.T[..., None], boxes.transpose(1, 0, 2)[..., 0:3], 0.0)
    vel = np.where(valid.T[..., None], boxes.transpose(1, 0, 2)[..., 6:8], 0.0)
    return Agents(tuple(scene.agents.track_ids), tuple(scene.agents.categories), sizes, poses, vel, valid.T)


def _past_states(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """Past ego states (t = -2.0 ... 0 s at 2 Hz) with speeds and accelerations from the poses."""

    poses = np.asarray(scene.past_human_trajectory, float)  # [P, 3] global, last one is t0
    p = len(poses)
    times = 0.5 * (np.arange(p) - (p - 1))
    states = np.zeros((p, N_STATE))
    states[:, :3] = poses
    step = np.diff(poses[:, :2], axis=0)
    heading = poses[1:, 2]
    forward = np.cos(heading) * step[:, 0] + np.sin(heading) * step[:, 1]
    speed = np.concatenate([[forward[0] / 0.5], forward / 0.5]) if p > 1 else np.zeros(1)
    states[:, 3] = speed
    states[:, 5] = np.gradient(speed, 0.5) if p > 2 else 0.0
    states[-1, 3:5] = scene.ego_velocity
    states[-1, 5:7] = scene.ego_acceleration
    return times, states


def scene_inputs(scene: Scene, with_pdm_closed: bool = True, where: str = "", simulation: str = "navsim"):
    """A `drive.pdm.SceneInputs` from a scene (with its PDM-Closed reference plan and the
    simulated states of that plan and of the human's: `drive.pdm.scorer.with_reference_states`).

    The ego starts as NAVSIM's metric cache starts it (`ego_status_to_ego_state`): pose,
    velocity and acceleration from the log, steering angle and rate, yaw rate and yaw
    acceleration 0, even when the ego is already turning."""

    where = where or f"scene {scene.token}"
    v = scene.vehicle
    x, y, heading = (float(a) for a in scene.ego_pose)
    vx, vy = (float(a) for a in scene.ego_velocity)
    ax, ay = (float(a) for a in scene.ego_acceleration)
    elements = scene.map_elements
    connectors = _lanes(elements, "lane_connector", where)
    known = set(connectors.ids)
    steps = len(scene.agents.times_s)
    # Lights of connectors outside the map radius cannot be entered within 4 s: dropped.
    red = (
        tuple(tuple(c for c in scene.traffic_lights.red_at(s) if c in known) for s in range(steps))
        if scene.traffic_lights.lane_connector_ids
        else ()
    )
    times, states = _past_states(scene)
    area_types = tuple(e.type or "generic" for e in elements if e.kind == "drivable_area")
    inputs = SceneInputs(
        token=scene.token,
        timestamp_s=scene.timestamp_ns / 1e9,
        ego=EgoState(x, y, heading, vx, vy, ax, ay),
        simulation=simulation,
        map=MapData(
            _polygons(elements, "drivable_area"),
            _lanes(elements, "lane", where),
            connectors,
            _polygons(elements, "intersection"),
            drivable_area_types=area_types,
        ),
        route=Route(tuple(scene.route_lane_ids), np.asarray(scene.route_centerline, float)[:, :2]),
        agents=_agents(scene, where),
        traffic_lights=TrafficLights(red),
        vehicle=v,
        human_future=np.asarray(scene.target, float),
        human_past=EgoHistory(times, states),
    )
    return with_reference_states(inputs) if with_pdm_closed else inputs


# ------------------------------------------------------------------------------- build


def scene_events(windows, t0_ns: int, horizon_ns: int = HORIZON_NS, where: str = "") -> tuple[str, ...]:
    """Sorted names of the event windows (event, start_ns, end_ns) that overlap
    [t0_ns, t0_ns + horizon_ns]; a window touching either end overlaps."""
    found = set()
    for i, w in enumerate(windows or ()):
        ok = isinstance(w, (tuple, list)) and len(w) == 3
        name, start, end = w if ok else (None, None, None)
        if not (
            ok
            and isinstance(name, str)
            and name
            and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in (start, end))
            and start <= end
        ):
            raise UserError(
                f"{where}: event_windows[{i}] must be (event name, start_ns, end_ns) with start <= end, got {w!r}"
            )
        if start <= t0_ns + horizon_ns and end >= t0_ns:
            found.add(name)
    return tuple(sorted(found))


def scene_entry(name: str, log_entry, scene) -> dict:
    """A scene's index record; `events` and `stratum` come from the log-set entry where it has
    them (getattr: entries from before the scenario fields have neither)."""
    stratum = getattr(log_entry, "stratum", None)
    if stratum is not None and not isinstance(stratum, str):
        raise UserError(f"{name}: stratum must be a string or null, got {stratum!r}")
    t0 = int(scene.timestamp_ns)
    return {
        "file": f"{SCENES}/{scene.token}.safetensors",
        "front": f"{SCENES}/{scene.token}.front.jpg",
        "log": name,
        "split": scene.split,
        "timestamp_ns": t0,
        "events": list(scene_events(getattr(log_entry, "event_windows", ()), t0, where=name)),
        "stratum": stratum,
    }


@dataclass(frozen=True)
class MetricCacheConfig:
    split_seed: int = 0
    splits: tuple[str, ...] = EVAL_SPLITS
    stride: int = 1
    on_bad_log: str = "skip"
    required_splits: tuple[str, ...] = ()  # splits that must come out non-empty (the stage: all of `splits`)
    max_skipped: str = skips.ANY  # pipeline/skips.py: "any", a count or "P%"
    simulation: str = "navsim"  # drive/pdm/simulate.py

    def __post_init__(self) -> None:
        if self.on_bad_log not in ("skip", "fail"):
            raise UserError(f"metric_cache: on_bad_log {self.on_bad_log!r} is not one of ['skip', 'fail']")
        bad = [s for s in self.splits if s not in ("train", "val", "test")]
        if bad or not self.splits:
            raise UserError(f"metric_cache: splits {list(self.splits)} must be a non-empty subset of train/val/test")
        if self.stride < 1:
            raise UserError(f"metric_cache: stride must be >= 1, got {self.stride}")
        if not set(self.required_splits) <= set(self.splits):
            raise UserError(
                f"metric_cache: required splits {list(self.required_splits)} are not all cached ({list(self.splits)})"
            )
        skips.parse_budget(self.max_skipped, "metric_cache.max_skipped")
        if self.simulation not in SIMULATIONS:
            raise UserError(f"metric_cache: simulation {self.simulation!r} is not one of {list(SIMULATIONS)}")


def _log_scenes(
    log_set: LogSet, name: str, split: str, config: MetricCacheConfig, reader: CutLog | None, stats: dict
) -> list[tuple[Scene, object]]:
    """Every wanted scene of one log with its inputs; nothing is written until all succeed.
    A log of a split not cached here is still put through the contract, like in every cache."""
    scenes = accept_log(log_set.entry(name), split, stride=config.stride, stats=stats, cut=reader)
    out = []
    for scene in scenes:
        if scene.split not in config.splits:
            continue
        if "front" not in scene.images:
            raise UserError(f"{name}: scene {scene.token} at log time {scene.timestamp_ns} ns has no front camera")
        out.append(
            (
                scene,
                scene_inputs(
                    scene,
                    where=f"{name}: scene {scene.token} at log time {scene.timestamp_ns} ns",
                    simulation=config.simulation,
                ),
            )
        )
    return out


def build_metric_cache(
    logs: LogSet | dict[str, Path],
    out_dir: Path,
    parts_dir: Path,
    config: MetricCacheConfig,
    *,
    rank: int = 0,
    world_size: int = 1,
    ranks: Ranks | None = None,
    reader: CutLog | None = None,
    echo: Callable[[str], None] | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict | None:
    """Write this rank's scenes; after all ranks agree (and every rank checked the skips and
    splits), rank 0 writes the index and returns a summary.  `reader` replaces the contract's
    log opener and scene cutter (tests)."""
    ranks = ranks or Ranks()
    echo = echo or (lambda msg: print(f"metric_cache: rank {rank}: {msg}", file=sys.stderr, flush=True))
    log_set = as_log_set(logs)
    if not log_set:
        raise UserError("metric_cache: the log set holds no .mcap logs")
    assigned = log_set.splits(config.split_seed)
    require_splits(assigned, config.required_splits, "metric_cache")
    names = sorted(log_set)
    entries: dict[str, dict] = {}
    skipped: list[dict] = []
    records: list[dict] = []
    start = time.perf_counter()

    def cut(name: str) -> None:
        stats: dict = {}
        try:
            scenes = _log_scenes(log_set, name, assigned[name], config, reader, stats)
        except LogError as exc:
            if config.on_bad_log == "fail":
                raise
            reason = str(exc)  # one line naming the log (accept_log)
            skipped.append({"log": name, "reason": reason})
            records.append(log_record(log_set.entry(name), assigned[name], 0, stats, reason))
            echo(f"skipped log {name}: {reason}")
            return
        records.append(log_record(log_set.entry(name), assigned[name], len(scenes), stats))
        for scene, inputs in scenes:
            inputs.save(out_dir / SCENES / f"{scene.token}.safetensors")
            write_bytes(out_dir / SCENES / f"{scene.token}.front.jpg", scene.images["front"])
            entries[scene.token] = scene_entry(name, log_set.entry(name), scene)
        echo(f"{name}: {len(scenes)} scenes")

    parts = build_by_rank(
        names[rank::world_size],
        cut,
        lambda: {"scenes": entries, "skipped": skipped, "logs": records, "seconds": time.perf_counter() - start},
        parts_dir,
        rank=rank,
        world_size=world_size,
        ranks=ranks,
        who="metric_cache",
        progress=progress,
    )
    # Every rank reads every part, so all of them stop alike on a bad outcome.
    all_scenes: dict[str, dict] = {}
    all_skipped: list[dict] = []
    all_records: list[dict] = []
    busy = 0.0
    for part in parts:
        for token, entry in part["scenes"].items():
            if token in all_scenes:
                raise UserError(
                    f"metric_cache: scene token {token} occurs in logs {all_scenes[token]['log']} and {entry['log']}"
                )
            all_scenes[token] = entry
        all_skipped += part["skipped"]
        all_records += part["logs"]
        busy += part["seconds"]
    records_out = [skips.record(s["log"], s["reason"]) for s in sorted(all_skipped, key=lambda s: s["log"])]
    skips.check(
        records_out,
        len(names),
        skips.parse_budget(config.max_skipped, "metric_cache.max_skipped"),
        what="logs",
        where="metric_cache",
    )
    splits: dict[str, int] = {}
    for entry in all_scenes.values():
        splits[entry["split"]] = splits.get(entry["split"], 0) + 1
    require_scenes(splits, config.required_splits, all_records, "metric_cache")
    if rank != 0:
        return None
    all_records.sort(key=lambda r: r["log"])

    write_json(out_dir / SKIPPED, sorted(all_skipped, key=lambda s: s["log"]))
    write_json(
        out_dir / INDEX,
        {
            "format": FORMAT,
            "version": VERSION,
            "scene_inputs_format": FORMAT_VERSION,
            "splits_included": list(config.splits),
            "split_seed": config.split_seed,
            "stride": config.stride,
            "count": len(all_scenes),
            "splits": dict(sorted(splits.items())),
            "scenes": dict(sorted(all_scenes.items())),
            "skipped": len(all_skipped),
            "logs": all_records,
        },
    )
    return {
        "scenes": len(all_scenes),
        "splits": dict(sorted(splits.items())),
        skips.METRICS_KEY: records_out,
        "anchors": sum(r["anchors"] for r in all_records),
        "dropped": dropped_totals(all_records),
        "logs": len(names),
        "scenes_per_s": len(all_scenes) / busy if busy > 0 else 0.0,
        "world_size": world_size,
    }


# -------------------------------------------------------------------------------- read


class MetricCache:
    """An opened metric cache: scene tokens and their SceneInputs, loaded on demand."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        try:
            self.index = json.loads((self.path / INDEX).read_text())
        except FileNotFoundError:
            raise UserError(f"metric cache {self.path}: no {INDEX}") from None
        except ValueError as exc:
            raise CorruptArtifactError(f"metric cache {self.path}: {INDEX} is not JSON ({exc})") from None
        if self.index.get("format") != FORMAT or self.index.get("version") != VERSION:
            old = (
                self.index.get("format") == FORMAT
                and isinstance(self.index.get("version"), int)
                and self.index["version"] < VERSION
            )
            raise UserError(
                f"metric cache {self.path}: format {self.index.get('format')!r} "
                f"v{self.index.get('version')}, expected {FORMAT!r} v{VERSION}"
                + (" (an older cache: rebuild it, e.g. `brainwam run SPEC --force metric_cache`)" if old else "")
            )

    @property
    def tokens(self) -> list[str]:
        return list(self.index["scenes"])

    def __len__(self) -> int:
        return len(self.index["scenes"])

    def tokens_of(self, split: str) -> list[str]:
        return [t for t, e in self.index["scenes"].items() if e["split"] == split]

    def entry(self, token: str) -> dict:
        try:
            return self.index["scenes"][token]
        except KeyError:
            raise UserError(f"metric cache {self.path}: no scene with token {token!r}") from None

    def events(self, token: str) -> tuple[str, ...]:
        """Event names tagged on the scene; () for a cache written before events existed."""
        value = self.entry(token).get("events", [])
        if not isinstance(value, list) or not all(isinstance(e, str) for e in value):
            raise CorruptArtifactError(
                f"metric cache {self.path}: {INDEX} scenes.{token}.events is not a list of names"
            )
        return tuple(value)

    def stratum(self, token: str) -> str | None:
        value = self.entry(token).get("stratum")
        if value is not None and not isinstance(value, str):
            raise CorruptArtifactError(f"metric cache {self.path}: {INDEX} scenes.{token}.stratum is not a string")
        return value

    @property
    def events_tagged(self) -> bool:
        """Whether the cache records events per scene (caches before that do not)."""
        return all("events" in e for e in self.index["scenes"].values())

    def load(self, token: str):

        inputs = SceneInputs.load(self.path / self.entry(token)["file"])
        if inputs.token != token:
            raise CorruptArtifactError(f"metric cache {self.path}: file of {token} holds scene {inputs.token}")
        return inputs

    def front_jpeg(self, token: str) -> bytes:
        return (self.path / self.entry(token)["front"]).read_bytes()

    @property
    def skipped(self) -> list[dict]:
        return json.loads((self.path / SKIPPED).read_text())


def latent_rows(metric, latent, tokens: list[str], what: str = "scene") -> dict[str, int]:
    """token -> latent-cache row for every metric-cache scene in `tokens`; a scene the
    latent cache lacks is a UserError naming it, its log and time (and how many more)."""
    rows = {t: i for i, t in enumerate(latent.tokens)}
    missing = [t for t in tokens if t not in rows]
    if missing:
        e = metric.entry(missing[0])
        raise UserError(
            f"latent cache {latent.path}: no sample for {what} {missing[0]} "
            f"(log {e['log']}, time {e['timestamp_ns']} ns) of metric cache {metric.path}"
            + (f", and {len(missing) - 1} more" if len(missing) > 1 else "")
        )
    return {t: rows[t] for t in tokens}
