"""Cuts scenes out of an open log (drive.logs.reader.LogReader); see drive/logs/scenes.py.

Anchors are front-camera frames on a `scene_rate_hz` grid.  An anchor is dropped, and
counted by reason, when its 6 s window (t0 - 2 s ... t0 + 4 s) is not covered by the
log, crosses a time gap of a stream the scene reads, or lacks a frame it needs.
"""

from __future__ import annotations

from collections.abc import Collection, Iterator
from pathlib import Path

import numpy as np

from base.errors import UserError
from drive.logs import reader as L
from drive.logs.scenes import (
    COMMANDS,
    FUTURE_S,
    HISTORY_S,
    HORIZON_STEPS,
    LIGHT_STATES,
    SPLITS,
    STEP_S,
    AgentBoxes,
    CameraCalibration,
    MapElement,
    Scene,
    TrafficLights,
    command_one_hot,
    scene_token,
    split_of,
    to_local,
)

MATCH_NS = L.MATCH_NS  # a frame / message counts as "at" t within 60 ms
SEC = 1_000_000_000
WINDOW_NS = (int(HISTORY_S[0] * SEC), int(FUTURE_S[-1] * SEC))  # -2 s, +4 s about t0

# Drop reasons (keys of the `stats` dict besides "anchors" and "scenes").
HISTORY_MISSING = "history before log start"
FUTURE_MISSING = "future past log end"
TIME_GAP = "time gap"
FUTURE_FRAME_MISSING = "future front frame missing"
NOT_IN_TOKENS = "not in tokens"
STRIDE = "stride"


def camera_missing(name: str) -> str:
    return f"camera {name} frame missing"


def _interp_poses(log: L.LogReader, t_ns: np.ndarray) -> np.ndarray:
    t = (log.pose_times - log.start_ns) / 1e9
    q = (np.asarray(t_ns) - log.start_ns) / 1e9
    h = np.unwrap(log.poses[:, 2])
    out = np.stack([np.interp(q, t, log.poses[:, 0]), np.interp(q, t, log.poses[:, 1]), np.interp(q, t, h)], 1)
    out[:, 2] = np.arctan2(np.sin(out[:, 2]), np.cos(out[:, 2]))
    return out


def _nearest(times: np.ndarray, t: int) -> int | None:
    i = int(np.searchsorted(times, t))
    best = None
    for j in (i - 1, i):
        if 0 <= j < len(times) and abs(int(times[j]) - t) <= MATCH_NS:
            if best is None or abs(int(times[j]) - t) < abs(int(times[best]) - t):
                best = j
    return best


def _latest(times: np.ndarray, t: int) -> int | None:
    i = int(np.searchsorted(times, t + MATCH_NS, side="right")) - 1
    return i if i >= 0 else None


def _centerline(m: L.MapData, lane_ids: tuple[str, ...]) -> np.ndarray:
    """The route's lane centrelines joined and resampled to <= 1 m: [M, 3] x, y, heading."""
    route = [m.centerline(lid) for lid in lane_ids]
    pts = [route[0]] + [r[1:] if np.allclose(r[0], prev[-1], atol=0.05) else r for prev, r in zip(route, route[1:])]
    xy = np.concatenate(pts)
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6]
    xy = xy[keep]
    # densify to <= 1 m so consumers can project onto it directly
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    q = np.linspace(0.0, s[-1], max(2, int(np.ceil(s[-1])) + 1))
    xy = np.stack([np.interp(q, s, xy[:, 0]), np.interp(q, s, xy[:, 1])], 1)
    d = np.diff(xy, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0])
    return np.c_[xy, np.r_[h, h[-1:]]]


ROUTE_RULES = ("navsim", "lanes")


class _LogIndex:
    """Per-log data computed once for all its scenes."""

    def __init__(self, log: L.LogReader, route_rule: str = "navsim") -> None:
        if route_rule not in ROUTE_RULES:
            raise UserError(f"{log.path}: route rule {route_rule!r} is not one of {list(ROUTE_RULES)}")
        self.log = log
        self.route_rule = route_rule
        self._graph = None
        m = log.map
        elems: list[MapElement] = []
        for lid, lane in m.lanes.items():
            elems.append(
                MapElement(lid, "lane", m.lane_polygon(lid), lane["centerline"], roadblock_id=lane.get("roadblock_id"))
            )
        for cid, c in m.lane_connectors.items():
            elems.append(
                MapElement(
                    cid,
                    "lane_connector",
                    m.lane_polygon(cid),
                    c["centerline"],
                    incoming=(c["incoming_lane"],),
                    outgoing=(c["outgoing_lane"],),
                    intersection_id=c.get("intersection_id"),
                    has_traffic_light=bool(c.get("has_traffic_light", False)),
                    roadblock_id=c.get("roadblock_id"),
                    stop_line_ids=tuple(c.get("stop_line_ids", ())),
                )
            )
        for kind, table in (
            ("intersection", m.intersections),
            ("drivable_area", m.drivable_areas),
            ("crosswalk", m.crosswalks),
            ("roadblock_connector", m.roadblock_connectors),
            ("walkway", m.walkways),
        ):
            for eid, poly in table.items():
                elems.append(
                    MapElement(
                        eid,
                        kind,
                        poly,
                        type=m.drivable_area_types.get(eid, "generic") if kind == "drivable_area" else None,
                    )
                )
        for eid, line in m.stop_lines.items():
            elems.append(MapElement(eid, "stop_line", line["polygon"], type=line["type"]))
        self.elements = elems
        self.bbox = np.array(
            [
                [e.polygon[:, 0].min(), e.polygon[:, 1].min(), e.polygon[:, 0].max(), e.polygon[:, 1].max()]
                for e in elems
            ]
        )
        self.route_times = np.asarray([t for t, _ in log.routes], dtype=np.int64)
        lines: dict[tuple[str, ...], np.ndarray] = {}  # routes with the same lanes share one
        self.routes = []
        for _, r in log.routes:
            if r.lane_ids not in lines:
                lines[r.lane_ids] = _centerline(m, r.lane_ids)
            self.routes.append((self._route_lanes(r), lines[r.lane_ids]))
        ids = sorted({cid for states in log.lights for cid in states})
        self.light_ids = tuple(ids)
        code = {s: i for i, s in enumerate(LIGHT_STATES)}
        unknown = code["unknown"]
        self.light_codes = np.array(
            [[code[s.get(c, "unknown")] if c in s else unknown for c in ids] for s in log.lights], dtype=np.uint8
        ).reshape(len(log.lights), len(ids))
        self.calibrations = {}
        for name, cam in log.cameras.items():
            c = cam.calibration
            trans, quat = cam.extrinsic
            self.calibrations[name] = CameraCalibration(
                name,
                c["frame_id"] or L.camera_frame(name),
                c["width"],
                c["height"],
                c["K"],
                c["D"],
                c["distortion_model"],
                np.asarray(trans),
                np.asarray(quat),
            )

    def _route_lanes(self, route: L.RouteData) -> tuple[str, ...]:
        """NAVSIM's on-route set: with roadblocks, every lane and connector in them (driving
        order lane ids first, then the rest sorted); else the lane ids."""
        if not route.roadblock_ids:
            return route.lane_ids
        blocks = set(route.roadblock_ids)
        m = self.log.map
        inside = {
            k for table in (m.lanes, m.lane_connectors) for k, v in table.items() if v.get("roadblock_id") in blocks
        }
        return tuple(dict.fromkeys(route.lane_ids)) + tuple(sorted(inside - set(route.lane_ids)))

    def graph(self):
        from drive.logs.route import graph_from_map

        if self._graph is None:
            m = self.log.map
            self._graph = graph_from_map(
                list(m.lanes.values()),
                list(m.lane_connectors.values()),
                [{"id": k, "polygon": v, "type": m.drivable_area_types.get(k)} for k, v in m.drivable_areas.items()],
                [{"id": k, "polygon": v} for k, v in m.roadblock_connectors.items()],
                [{"id": k, "polygon": v} for k, v in m.intersections.items()],
                f"{self.log.path}: map",
            )
        return self._graph

    def route_at(self, t0: int, pose: np.ndarray | None = None) -> tuple[tuple[str, ...], np.ndarray]:
        """On-route ids and centreline of the latest route at or before t0 (the first before it).

        Rule "navsim" (a route with roadblocks, an ego `pose`): NAVSIM's PDM-Closed route for
        the ego at t0 (drive/logs/route.py `navsim_route`): the corrected roadblocks'
        lanes and the Dijkstra's baseline paths concatenated, each vertex with its lane's
        heading. Rule "lanes", or a route of lane ids only: the route's lanes and the
        centreline of its lane ids resampled to <= 1 m."""
        i = _latest(self.route_times, t0)
        i = 0 if i is None else i
        roadblocks = self.log.routes[i][1].roadblock_ids
        if self.route_rule != "navsim" or not roadblocks or pose is None:
            return self.routes[i]
        from drive.logs.route import RouteError, navsim_route

        v = self.log.vehicle
        try:
            route = navsim_route(self.graph(), roadblocks, pose, (v.length, v.width, v.rear_axle_to_center))
        except RouteError as exc:
            raise self.log.error(L.ROUTE_TOPIC, t0, f"route centreline: {exc}") from None
        return route.lane_ids, np.column_stack([route.centerline, route.headings])

    def near(self, xy: np.ndarray, radius: float) -> tuple[MapElement, ...]:
        b = self.bbox
        dx = np.maximum(np.maximum(b[:, 0] - xy[0], 0.0), xy[0] - b[:, 2])
        dy = np.maximum(np.maximum(b[:, 1] - xy[1], 0.0), xy[1] - b[:, 3])
        return tuple(e for e, ok in zip(self.elements, np.hypot(dx, dy) <= radius) if ok)

    def agents(self, t0: int) -> AgentBoxes:
        steps = t0 + np.round(np.arange(HORIZON_STEPS) * STEP_S * 1e9).astype(np.int64)
        ids, cats, cols, valid = [], [], [], []
        for tid in sorted(self.log.tracks):
            tr = self.log.tracks[tid]
            ok = (steps >= tr.times[0] - MATCH_NS) & (steps <= tr.times[-1] + MATCH_NS)
            if not ok.any():
                continue
            q = np.clip(steps, tr.times[0], tr.times[-1]).astype(np.float64)
            tt = tr.times.astype(np.float64)
            st = tr.states
            h = np.unwrap(st[:, 2])
            col = np.stack(
                [np.interp(q, tt, st[:, 0]), np.interp(q, tt, st[:, 1]), np.interp(q, tt, h)]
                + [np.interp(q, tt, st[:, k]) for k in range(3, 8)],
                1,
            )
            col[:, 2] = np.arctan2(np.sin(col[:, 2]), np.cos(col[:, 2]))
            col[~ok] = 0.0
            ids.append(tid)
            cats.append(tr.category)
            cols.append(col)
            valid.append(ok)
        boxes = np.stack(cols, 1) if cols else np.zeros((HORIZON_STEPS, 0, 8))
        return AgentBoxes(
            np.arange(HORIZON_STEPS) * STEP_S,
            tuple(ids),
            tuple(cats),
            boxes.astype(np.float64),
            np.stack(valid, 1) if valid else np.zeros((HORIZON_STEPS, 0), bool),
        )

    def lights(self, t0: int) -> TrafficLights:
        states = np.full((HORIZON_STEPS, len(self.light_ids)), LIGHT_STATES.index("unknown"), dtype=np.uint8)
        for k in range(HORIZON_STEPS):
            i = _latest(self.log.light_times, t0 + int(round(k * STEP_S * 1e9)))
            if i is not None and len(self.light_ids):
                states[k] = self.light_codes[i]
        return TrafficLights(self.light_ids, states)


def _grid(front: np.ndarray, rate_hz: float | None) -> list[int]:
    """Front frames on a `rate_hz` grid: the first frame, then each first frame at least one
    period (less the 60 ms match tolerance) after the last one taken."""
    if rate_hz is None:
        return list(range(len(front)))
    step = int(round(SEC / rate_hz)) - MATCH_NS
    out: list[int] = []
    for i, t in enumerate(front):
        if not out or int(t) - int(front[out[-1]]) >= step:
            out.append(i)
    return out


def _gap_windows(log: L.LogReader) -> np.ndarray:
    """[G, 2] start, end of the gaps a scene must not cross: the ego pose, the front camera,
    dynamics and agents (other cameras are only needed at t0, frame by frame)."""
    streams = {L.TF_TOPIC, L.image_topic("front"), L.DYNAMICS_TOPIC, L.AGENTS_TOPIC}
    return np.array([(g.start_ns, g.end_ns) for g in log.gaps if g.topic in streams], dtype=np.int64).reshape(-1, 2)


def cut_scenes(
    log: L.LogReader,
    split: str,
    *,
    stride: int = 1,
    map_radius: float = 100.0,
    tokens: Collection[str] | None = None,
    stats: dict[str, int] | None = None,
    scene_rate_hz: float | None = 2.0,
    route_rule: str = "navsim",
) -> Iterator[Scene]:
    """Scenes of one log, labelled `split`.  `tokens`: keep only these scene tokens.
    `stats`: counts added to it (anchors, scenes, and one key per drop reason).
    `route_rule`: "navsim" (NAVSIM's PDM-Closed route per scene, `_LogIndex.route_at`) or
    "lanes" (the centreline of the log's route lane ids, the rule before)."""
    idx = _LogIndex(log, route_rule)
    front = log.front_frames
    gaps = _gap_windows(log)
    # The model's views (CAMERA_ORDER) must be at every anchor; the others join when present.
    required = [c for c in L.CAMERA_ORDER if c in log.cameras and c != "front"]
    token_times = np.asarray(sorted(log.frame_tokens), dtype=np.int64)
    # The window must be covered: poses over all of it, dynamics and agents from t0 on.
    first_ok = max(int(log.pose_times[0]) - WINDOW_NS[0], int(log.dyn_times[0]), int(log.agent_times[0])) - MATCH_NS
    last_ok = min(int(log.pose_times[-1]), int(log.dyn_times[-1]), int(log.agent_times[-1])) - WINDOW_NS[1] + MATCH_NS
    counts: dict[str, int] = {"anchors": 0, "scenes": 0}

    def drop(reason: str) -> None:
        counts[reason] = counts.get(reason, 0) + 1

    anchors = []
    for i in _grid(front, scene_rate_hz):
        t = int(front[i])
        counts["anchors"] += 1
        if t < first_ok:
            drop(HISTORY_MISSING)
            continue
        if t > last_ok:
            drop(FUTURE_MISSING)
            continue
        # The window crosses a gap when it overlaps the gap by more than MATCH_NS, the
        # tolerance the log-end checks above give: a frame a few ms off its slot at a
        # gap's edge does not drop the scene, as it would not at the log's ends.
        if len(gaps) and np.any(
            (gaps[:, 0] < t + WINDOW_NS[1] - MATCH_NS) & (gaps[:, 1] > t + WINDOW_NS[0] + MATCH_NS)
        ):
            drop(TIME_GAP)
            continue
        fut = [_nearest(front, t + int(s * SEC)) for s in FUTURE_S]
        if any(f is None for f in fut):
            drop(FUTURE_FRAME_MISSING)
            continue
        missing = next((n for n in required if _nearest(log.cameras[n].times, t) is None), None)
        if missing is not None:
            drop(camera_missing(missing))
            continue
        k = _nearest(token_times, t)
        token = log.frame_tokens[int(token_times[k])] if k is not None else scene_token(log.log_id, t)
        if tokens is not None and token not in tokens:
            drop(NOT_IN_TOKENS)
            continue
        anchors.append((t, fut, token))
    kept = anchors[::stride]
    if len(kept) < len(anchors):
        counts[STRIDE] = len(anchors) - len(kept)
    if stats is not None:
        for k, n in counts.items():
            stats[k] = stats.get(k, 0) + n
    for t, fut, token in kept:
        origin = _interp_poses(log, np.array([t]))[0]
        hist_g = _interp_poses(log, t + (np.array(HISTORY_S) * SEC).astype(np.int64))
        fut_g = _interp_poses(log, t + (np.array(FUTURE_S) * SEC).astype(np.int64))
        views = {n: _nearest(log.cameras[n].times, t) for n in log.camera_names}
        names = tuple(n for n in log.camera_names if views[n] is not None)
        images = {n: log.cameras[n].jpegs[views[n]] for n in names}
        d = _nearest(log.dyn_times, t)
        if d is None:
            raise log.error(L.DYNAMICS_TOPIC, t, "no ego dynamics within 60 ms of the frame")
        c = _latest(log.cmd_times, t)
        if c is None:
            raise log.error(L.COMMAND_TOPIC, t, "no driving command at or before the frame")
        command = log.commands[c]
        vel, acc = log.velocity[d], log.acceleration[d]
        status = np.concatenate([vel, acc, command_one_hot(command)]).astype(np.float32)
        steps = t + np.round(np.arange(HORIZON_STEPS) * STEP_S * SEC).astype(np.int64)
        poses10 = _interp_poses(log, steps)
        q = (steps - log.start_ns) / 1e9
        dt = (log.dyn_times - log.start_ns) / 1e9
        v10 = np.interp(q, dt, np.hypot(log.velocity[:, 0], log.velocity[:, 1]))
        a10 = np.interp(q, dt, log.acceleration[:, 0])
        w10 = np.interp(q, dt, log.yaw_rate)
        route_ids, route_line = idx.route_at(t, origin)
        if stats is not None:
            stats["scenes"] += 1
        yield Scene(
            log_id=log.log_id,
            token=token,
            timestamp_ns=t,
            split=split,
            camera_names=names,
            images=images,
            future_front=tuple(front_jpeg for front_jpeg in (log.cameras["front"].jpegs[f] for f in fut)),
            calibrations=idx.calibrations,
            ego_history=to_local(hist_g, origin).astype(np.float32),
            ego_status=status,
            command=command if command in COMMANDS else "unknown",
            instruction=log.instructions[c],
            target=to_local(fut_g, origin).astype(np.float32),
            ego_pose=origin,
            ego_velocity=np.asarray(vel, dtype=np.float64),
            ego_acceleration=np.asarray(acc, dtype=np.float64),
            vehicle=log.vehicle,
            map_elements=idx.near(origin[:2], map_radius),
            route_lane_ids=route_ids,
            route_centerline=route_line,
            agents=idx.agents(t),
            traffic_lights=idx.lights(t),
            human_trajectory=fut_g,
            past_human_trajectory=np.concatenate([hist_g, origin[None]], 0),
            ego_states_10hz=np.c_[(steps - t) / 1e9, poses10, v10, a10, w10],
        )


def scenes_from_log(
    log,
    *,
    split: str | None = None,
    split_seed: int = 0,
    stride: int = 1,
    map_radius: float = 100.0,
    log_split: str | None = None,
    tokens: Collection[str] | None = None,
    stats: dict[str, int] | None = None,
    scene_rate_hz: float | None = 2.0,
    route_rule: str = "navsim",
) -> Iterator[Scene]:
    """Yield every scene of a log (a path or an open `drive.logs.reader.LogReader`).

    Anchors are front-camera frames on a `scene_rate_hz` grid (None: every frame) with
    full history and future; `stride` keeps every n-th anchor.  The log's scenes are
    labelled `log_split`, or `split_of(log_id, split_seed)` when it is None; when `split`
    is given, a log of another split yields nothing.  `tokens` keeps only scenes whose
    token is in it.  `stats`, when given, gets counts added: `anchors`, `scenes` and one
    key per drop reason.  `route_rule`: the route centreline's rule (`cut_scenes`).  Raises
    `drive.logs.reader.LogError` (a UserError) naming file, topic and log time on bad input.
    """
    for name, value in (("split", split), ("log_split", log_split)):
        if value is not None and value not in SPLITS:
            raise UserError(f"scenes: unknown {name} {value!r}; expected one of {list(SPLITS)}")
    if stride < 1:
        raise UserError(f"scenes: stride must be >= 1, got {stride}")
    if scene_rate_hz is not None and not (scene_rate_hz > 0 and np.isfinite(scene_rate_hz)):
        raise UserError(f"scenes: scene_rate_hz must be a positive number or None, got {scene_rate_hz}")
    if isinstance(tokens, str):
        raise UserError("scenes: tokens must be a collection of tokens, not one string")
    if stats is not None:
        for key in ("anchors", "scenes"):
            stats.setdefault(key, 0)
    if not hasattr(log, "front_frames"):
        log = L.open_log(Path(log))
    label = log_split if log_split is not None else split_of(log.log_id, split_seed)
    if split is not None and split != label:
        return
    if tokens is not None and not isinstance(tokens, (set, frozenset)):
        tokens = frozenset(tokens)  # one hash lookup per anchor
    yield from cut_scenes(
        log,
        label,
        stride=stride,
        map_radius=map_radius,
        tokens=tokens,
        stats=stats,
        scene_rate_hz=scene_rate_hz,
        route_rule=route_rule,
    )
