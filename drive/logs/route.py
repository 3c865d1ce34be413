"""The route centreline as NAVSIM's PDM-Closed builds it, over a map's lane graph.

It belongs to the scene (drive/logs/cutting.py cuts each scene's centreline with it, the
NAVSIM import writes each log's route lanes with it); PDM-Closed's paths along that
centreline are drive/pdm/route_path.py. Headings are nuPlan's per-vertex headings
(`vertex_headings`).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np
import shapely


def vertex_headings(xy: np.ndarray) -> np.ndarray:
    """(M, 2) centreline -> (M,) nuPlan headings, per run between repeated vertices."""
    xy = np.asarray(xy, dtype=np.float64)
    out = np.zeros(len(xy))
    same = np.all(xy[1:] == xy[:-1], axis=1)
    starts = np.concatenate([[0], np.flatnonzero(same) + 1])
    ends = np.concatenate([np.flatnonzero(same) + 1, [len(xy)]])
    last = 0.0
    for a, b in zip(starts, ends):
        if b - a < 2:  # a lone vertex (a run of repeats): the heading before it
            out[a:b] = last
            continue
        d = np.diff(xy[a:b], axis=0)
        angles = np.arctan2(d.T[1], d.T[0])
        out[a:b] = np.append(angles, angles[-1])
        last = out[b - 1]
    return out


def normalize_angle(angle: np.ndarray | float) -> np.ndarray:
    """NAVSIM's `normalize_angle`: arctan2(sin, cos)."""
    return np.arctan2(np.sin(angle), np.cos(angle))


# NAVSIM's PDM-Closed builds its centreline from the scene's route roadblocks in four
# steps (pdm_planner/abstract_pdm_planner.py, utils/route_utils.py, utils/graph_search/):
#
# 1. roadblock correction: the roadblock under the ego (those whose polygon meets a 2 m
#    box around the rear axle, else the nearest of each layer), scored by its lanes'
#    nearest vertex (heading error < pi/4, distance < 3 m, on-route ones first); an
#    off-route start is joined to the route by a breadth-first search over the roadblock
#    graph, backwards from the first route roadblock (depth 15), else forwards to one of
#    the first three (depth 30); consecutive roadblocks that are not linked get the
#    roadblocks between them (a forward search, depth 30, kept when it adds any); the
#    route is cut before the first roadblock connector overlapping an earlier one by
#    more than 1 m^2 (a loop);
# 2. the starting lane: of the on-route lanes whose polygon meets the rear axle (among
#    the lanes of the roadblocks within 100 m of the box centre, in the order of an
#    STR-tree query over those roadblocks, lanes, intersections and car parks), the one
#    whose nearest vertex heads most like the ego; else the first on-route lane that
#    contains the box centre, else the one nearest the ego's footprint;
# 3. a Dijkstra search over the on-route lanes from the starting lane (cost: each
#    entered lane's length, from 1) until a lane of the last roadblock of the 30 from
#    the starting lane's; when none is reached, the path to the cheapest of the deepest
#    lanes expanded;
# 4. the baseline paths of the lanes found, concatenated (a lane's last vertex and the
#    next lane's first both kept).
#
# `navsim_route` reproduces each step, queue order and ties included. The graph's
# roadblock links are read from the lane graph (a lane of A with a successor in B links
# A to B), as nuPlan's roadblock connectors name them.

ROUTE_RULES = ("navsim", "shortest")  # drive/navsim/route.py keeps the earlier rule as "shortest"
CORRECTION_RADIUS_M = 1.0  # half side of the box around the rear axle
CANDIDATE_HEADING_RAD = np.pi / 4
CANDIDATE_DISTANCE_M = 3.0
BACKWARD_DEPTH = 15
FORWARD_DEPTH = 30
SEARCH_DEPTH = 30  # roadblocks ahead of the starting lane's that the Dijkstra aims at
DRIVABLE_RADIUS_M = 100.0  # PDM-Closed's map radius (the metric-cache processor's)
LOOP_AREA_M2 = 1.0


class RouteError(ValueError):
    """A route the rule cannot follow (a roadblock not in the map, no on-route lane)."""


@dataclass(frozen=True)
class GraphLane:
    """A lane or lane connector: its baseline path, polygon, roadblock and successors."""

    id: str
    centerline: np.ndarray  # (N, 2)
    polygon: shapely.Geometry
    roadblock_id: str
    successors: tuple[str, ...]

    @property
    def headings(self) -> np.ndarray:
        d = np.diff(self.centerline, axis=0)
        a = np.arctan2(d[:, 1], d[:, 0])
        return np.append(a, a[-1])

    @property
    def length(self) -> float:
        return float(shapely.length(shapely.linestrings(self.centerline)))


@dataclass(frozen=True)
class GraphBlock:
    """A roadblock or roadblock connector: polygon, interior lanes, linked blocks."""

    id: str
    connector: bool
    polygon: shapely.Geometry
    lanes: tuple[str, ...]
    incoming: tuple[str, ...] = ()
    outgoing: tuple[str, ...] = ()


class LaneGraph:
    """The map as NAVSIM's route code reads it. `blocks` in map order (roadblocks and
    connectors may interleave; each layer keeps its own order), `areas` the intersections
    and car parks (polygons by id) that share PDM-Closed's drivable-map query."""

    def __init__(
        self,
        lanes: dict[str, GraphLane],
        blocks: dict[str, GraphBlock],
        areas: tuple[tuple[str, shapely.Geometry], ...] = (),
        where: str = "map",
    ) -> None:
        for lane in lanes.values():
            if lane.roadblock_id not in blocks:
                raise RouteError(f"{where}: lane {lane.id!r} names roadblock {lane.roadblock_id!r}, not in the map")
            if len(lane.centerline) < 2:
                raise RouteError(f"{where}: lane {lane.id!r} has fewer than 2 centreline vertices")
        self.lanes = lanes
        self.blocks = blocks
        self.areas = areas
        self.where = where

    @classmethod
    def linked(
        cls,
        lanes: dict[str, GraphLane],
        blocks: dict[str, tuple[bool, shapely.Geometry]],
        areas: tuple[tuple[str, shapely.Geometry], ...] = (),
        where: str = "map",
    ) -> LaneGraph:
        """Blocks from (is connector, polygon) by id; interior lanes in lane order and the
        roadblock links from the lane successors (successors outside the map dropped)."""
        lanes = {
            k: GraphLane(v.id, v.centerline, v.polygon, v.roadblock_id, tuple(s for s in v.successors if s in lanes))
            for k, v in lanes.items()
        }
        interior: dict[str, list[str]] = {b: [] for b in blocks}
        inc: dict[str, list[str]] = {b: [] for b in blocks}
        out: dict[str, list[str]] = {b: [] for b in blocks}
        for lane in lanes.values():
            if lane.roadblock_id not in blocks:
                raise RouteError(f"{where}: lane {lane.id!r} names roadblock {lane.roadblock_id!r}, not in the map")
            interior[lane.roadblock_id].append(lane.id)
        for lane in lanes.values():
            a = lane.roadblock_id
            for s in lane.successors:
                b = lanes[s].roadblock_id
                if b != a:
                    if b not in out[a]:
                        out[a].append(b)
                    if a not in inc[b]:
                        inc[b].append(a)
        built = {
            k: GraphBlock(k, conn, poly, tuple(interior[k]), tuple(inc[k]), tuple(out[k]))
            for k, (conn, poly) in blocks.items()
        }
        return cls(lanes, built, areas, where)

    def layer(self, connector: bool) -> list[GraphBlock]:
        return [b for b in self.blocks.values() if b.connector == connector]

    def block(self, block_id: str) -> GraphBlock | None:
        return self.blocks.get(block_id)


@dataclass(frozen=True)
class NavsimRoute:
    """What NAVSIM's planner holds after building its centreline."""

    roadblock_ids: tuple[str, ...]  # the corrected route (duplicates removed)
    lane_ids: tuple[str, ...]  # its lanes and connectors, block by block (route_lane_dict)
    start_lane: str
    lane_path: tuple[str, ...]  # the Dijkstra's lanes, in driving order
    path_found: bool  # whether the path reaches the target roadblock
    centerline: np.ndarray  # (M, 2) the lanes' baseline paths concatenated
    headings: np.ndarray  # (M,) each vertex's heading within its lane


def _nearest_vertex(lane: GraphLane, xy: np.ndarray) -> tuple[int, float]:
    dist = ((lane.centerline - xy[None]) ** 2.0).sum(axis=-1) ** 0.5
    k = int(np.argmin(dist))
    return k, float(dist[k])


def _roadblock_candidates(graph: LaneGraph, pose: np.ndarray, route: list[str]) -> tuple[str, list[str]]:
    """The roadblock the ego is on, and the candidates it was chosen from (ids)."""
    x, y, heading = (float(v) for v in pose)
    r = CORRECTION_RADIUS_M
    patch = shapely.box(x - r, y - r, x + r, y + r)
    candidates = [b for conn in (False, True) for b in graph.layer(conn) if b.polygon.intersects(patch)]
    if not candidates:
        point = shapely.Point(x, y)
        for conn in (False, True):
            layer = graph.layer(conn)
            if layer:
                d = [b.polygon.distance(point) for b in layer]
                candidates.append(layer[int(np.argmin(d))])
    on_route, on_route_d, off_route, off_route_d = [], [], [], []
    block_d = []
    xy = np.array([x, y])
    for block in candidates:
        best_d = np.inf
        for lid in block.lanes:
            lane = graph.lanes[lid]
            k, d = _nearest_vertex(lane, xy)
            err = abs(float(normalize_angle(lane.headings[k] - heading)))
            best_d = min(best_d, d)
            if err < CANDIDATE_HEADING_RAD and d < CANDIDATE_DISTANCE_M:
                if block.id in route:
                    on_route.append(block.id)
                    on_route_d.append(d)
                else:
                    off_route.append(block.id)
                    off_route_d.append(d)
        block_d.append(best_d)
    if on_route:
        return on_route[int(np.argmin(on_route_d))], on_route
    if off_route:
        return off_route[int(np.argmin(off_route_d))], off_route
    if not candidates:
        raise RouteError(f"{graph.where}: no roadblock or roadblock connector in the map")
    return candidates[int(np.argmin(block_d))].id, [b.id for b in candidates]


def _bfs(graph: LaneGraph, start: str, targets: list[str], max_depth: int, forward: bool) -> tuple[list[str], bool]:
    """Breadth-first search over roadblocks, level by level (no visited set: a block is
    queued once per way of reaching it); the path in driving order when found."""
    if graph.block(start) is None:
        raise RouteError(f"{graph.where}: roadblock {start!r} is not in the map")
    queue: deque = deque([start, None])
    parent: dict[tuple[str, int], str | None] = {(start, 1): None}
    depth, end, end_depth, found = 1, start, 1, False
    while queue:
        current = queue.popleft()
        if depth > max_depth:
            break
        if current is None:
            depth += 1
            queue.append(None)
            if queue[0] is None:
                break
            continue
        if current in targets:
            end, end_depth, found = current, depth, True
            break
        block = graph.blocks[current]
        for nxt in block.outgoing if forward else block.incoming:
            queue.append(nxt)
            parent[(nxt, depth + 1)] = current
            end, end_depth = nxt, depth + 1
    path = [end]
    while parent[(path[-1], end_depth)] is not None:
        path.append(parent[(path[-1], end_depth)])
        end_depth -= 1
    return (path[::-1] if forward else path), found


def _cut_loops(graph: LaneGraph, route: list[str]) -> list[str]:
    """The route up to the first roadblock connector overlapping an earlier one by > 1 m^2."""
    seen: list[shapely.Geometry] = []
    for i, rid in enumerate(route):
        block = graph.blocks[rid]
        if not block.connector:
            continue
        if seen and i > 0:
            tree = shapely.STRtree(seen)
            if any(seen[j].intersection(block.polygon).area > LOOP_AREA_M2 for j in tree.query(block.polygon)):
                return route[:i]
        seen.append(block.polygon)
    return route


def correct_roadblocks(graph: LaneGraph, roadblock_ids: list[str] | tuple[str, ...], pose: np.ndarray) -> list[str]:
    """NAVSIM's `route_roadblock_correction` of a route (ids, duplicates removed first)."""
    route = list(dict.fromkeys(roadblock_ids))
    for rid in route:
        if graph.block(rid) is None:
            raise RouteError(
                f"{graph.where}: route roadblock {rid!r} is neither a roadblock nor a connector of the map"
            )
    start, candidates = _roadblock_candidates(graph, pose, route)
    if start not in route:
        path, found = _bfs(graph, route[0], candidates, BACKWARD_DEPTH, forward=False)
        if found:
            route = path[:-1] + route
        else:
            path, found = _bfs(graph, start, route[:3], FORWARD_DEPTH, forward=True)
            if found:
                end = route.index(path[-1])
                route = path + route[end + 1 :]
    inserts: dict[int, list[str]] = {}
    for i in range(len(route) - 1):
        if route[i] in graph.blocks[route[i + 1]].incoming:
            continue
        path, found = _bfs(graph, route[i], [route[i + 1]], FORWARD_DEPTH, forward=True)
        if found and len(path) >= 3:
            inserts[i] = path[1:-1]
    offset = 1
    for i, path in inserts.items():
        route[i + offset : i + offset] = path
        offset += len(path)
    return _cut_loops(graph, route)


def _footprint(pose: np.ndarray, length: float, width: float, rear_axle_to_center: float):
    """nuPlan's car footprint from the rear axle: its centre and its box polygon."""
    x, y, h = (float(v) for v in pose)
    cx, cy = x + rear_axle_to_center * np.cos(h), y + rear_axle_to_center * np.sin(h)
    hl, hw = length / 2.0, width / 2.0
    corners = []
    for lon, lat in ((hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)):
        corners.append(
            (
                cx + (lat * np.cos(h + np.pi / 2.0)) + (lon * np.cos(h)),
                cy + (lat * np.sin(h + np.pi / 2.0)) + (lon * np.sin(h)),
            )
        )
    return (cx, cy), shapely.Polygon(corners)


def starting_lane(
    graph: LaneGraph, route: list[str], route_lanes: list[str], pose: np.ndarray, vehicle: tuple[float, float, float]
) -> str:
    """NAVSIM's `_get_starting_lane` (vehicle: length, width, rear axle to centre)."""
    (cx, cy), footprint = _footprint(pose, *vehicle)
    r = DRIVABLE_RADIUS_M
    patch = shapely.box(cx - r, cy - r, cx + r, cy + r)
    tokens: list[str] = []
    geoms: list[shapely.Geometry] = []
    near = [b for conn in (False, True) for b in graph.layer(conn) if b.polygon.intersects(patch)]
    for b in near:
        if not b.connector:
            tokens.append(b.id)
            geoms.append(b.polygon)
    for b in near:
        for lid in b.lanes:
            tokens.append(lid)
            geoms.append(graph.lanes[lid].polygon)
    for aid, poly in graph.areas:
        if poly.intersects(patch):
            tokens.append(aid)
            geoms.append(poly)
    on_route = set(route_lanes)
    x, y, heading = (float(v) for v in pose)
    lanes, errors = [], []
    if geoms:
        tree = shapely.STRtree(geoms, 10)
        for i in tree.query(shapely.Point(x, y), predicate="intersects"):
            if tokens[i] in on_route:
                lane = graph.lanes[tokens[i]]
                k, _ = _nearest_vertex(lane, np.array([x, y]))
                lanes.append(lane.id)
                errors.append(abs(float(normalize_angle(lane.headings[k] - heading))))
    if lanes:
        return lanes[int(np.argmin(np.abs(errors)))]
    best, closest = None, np.inf
    center = shapely.Point(cx, cy)
    for lid in route_lanes:
        poly = graph.lanes[lid].polygon
        if poly.contains(center):
            return lid
        d = poly.distance(footprint)
        if d < closest:
            best, closest = lid, d
    if best is None:
        raise RouteError(f"{graph.where}: route roadblocks {route[:3]} hold no lanes")
    return best


def _dijkstra(graph: LaneGraph, start: str, candidates: list[str], target: str) -> tuple[list[str], bool]:
    """NAVSIM's lane-level Dijkstra: queue order, ties by queue position, its fallback."""
    allowed = set(candidates)
    queue, dist, depth, frontier = [start], [1.0], [1], [start]
    parent: dict[str, str | None] = {start: None}
    expanded: list[str] = []
    expanded_set: set[str] = set()
    expanded_dist: list[float] = []
    expanded_depth: list[int] = []
    end, found = start, False
    while queue:
        d, i = min((v, k) for k, v in enumerate(dist))
        current, current_depth = queue[i], depth[i]
        del dist[i], queue[i], frontier[i], depth[i]
        if graph.lanes[current].roadblock_id == target:
            end, found = current, True
            break
        expanded.append(current)
        expanded_set.add(current)
        expanded_dist.append(d)
        expanded_depth.append(current_depth)
        for nxt in graph.lanes[current].successors:
            if nxt not in allowed:
                continue
            alt = d + graph.lanes[nxt].length
            if nxt not in expanded_set and nxt not in frontier:
                parent[nxt] = current
                queue.append(nxt)
                frontier.append(nxt)
                dist.append(alt)
                depth.append(current_depth + 1)
            elif nxt in frontier:
                k = frontier.index(nxt)
                if alt < dist[k]:
                    parent[nxt] = current
                    dist[k] = alt
                    depth[k] = current_depth + 1
    if not found:
        deepest = max(expanded_depth)
        at = [k for k, v in enumerate(expanded_depth) if v == deepest]
        _, j = min((expanded_dist[k], n) for n, k in enumerate(at))
        end = expanded[at[j]]
    path = [end]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1], found


def navsim_route(
    graph: LaneGraph,
    roadblock_ids: list[str] | tuple[str, ...],
    pose: np.ndarray,
    vehicle: tuple[float, float, float],
) -> NavsimRoute:
    """NAVSIM's centreline for an ego at rear-axle `pose` (x, y, heading) on a route of
    roadblock ids; `vehicle` is (length, width, rear axle to box centre)."""
    if not roadblock_ids:
        raise RouteError(f"{graph.where}: the route names no roadblocks")
    pose = np.asarray(pose, dtype=np.float64)
    route = list(dict.fromkeys(correct_roadblocks(graph, roadblock_ids, pose)))
    lane_ids = [lid for rid in route for lid in graph.blocks[rid].lanes]
    start = starting_lane(graph, route, lane_ids, pose, vehicle)
    first = graph.lanes[start].roadblock_id
    k = route.index(first) if first in route else 0
    target = route[k : k + SEARCH_DEPTH][-1]
    plan, found = _dijkstra(graph, start, lane_ids, target)
    xy = np.concatenate([graph.lanes[lid].centerline for lid in plan])
    headings = np.concatenate([graph.lanes[lid].headings for lid in plan])
    return NavsimRoute(tuple(route), tuple(lane_ids), start, tuple(plan), found, xy, headings)


def _lane_polygon(entry: dict) -> np.ndarray:
    if "polygon" in entry:
        return np.asarray(entry["polygon"], dtype=np.float64)
    return np.concatenate(
        [np.asarray(entry["left_boundary"], float), np.asarray(entry["right_boundary"], float)[::-1]], axis=0
    )


def graph_from_map(
    lanes: list[dict],
    connectors: list[dict],
    drivable_areas: list[dict],
    roadblock_connectors: list[dict],
    intersections: list[dict],
    where: str = "map",
) -> LaneGraph:
    """The lane graph of a `brainwam.Map` (docs/logs.md): lanes and connectors with their
    `roadblock_id`; roadblocks are the drivable areas of type `roadblock` (the parts of a
    multi-part one, `ID#k`, joined), connectors the roadblock connectors; lane successors
    from `successors` (lanes) and `outgoing_lane` (connectors); intersections and car parks
    as PDM-Closed's drivable map holds them. Lanes whose roadblock the map lacks are left out."""
    parts: dict[str, list[shapely.Geometry]] = {}
    for area in drivable_areas:
        if area.get("type") == "roadblock":
            parts.setdefault(str(area["id"]).split("#")[0], []).append(shapely.Polygon(area["polygon"]))
    blocks: dict[str, tuple[bool, shapely.Geometry]] = {
        k: (False, p[0] if len(p) == 1 else shapely.MultiPolygon(p)) for k, p in parts.items()
    }
    for rc in roadblock_connectors:
        blocks[str(rc["id"])] = (True, shapely.Polygon(rc["polygon"]))
    graph_lanes: dict[str, GraphLane] = {}
    for entry, connector in [(e, False) for e in lanes] + [(e, True) for e in connectors]:
        block = entry.get("roadblock_id")
        if block is None or str(block) not in blocks:
            continue
        succ = (entry["outgoing_lane"],) if connector else tuple(entry.get("successors", ()))
        graph_lanes[str(entry["id"])] = GraphLane(
            str(entry["id"]),
            np.asarray(entry["centerline"], dtype=np.float64)[:, :2],
            shapely.Polygon(_lane_polygon(entry)),
            str(block),
            tuple(str(s) for s in succ),
        )
    areas = [(str(i["id"]), shapely.Polygon(i["polygon"])) for i in intersections]
    areas += [(str(a["id"]), shapely.Polygon(a["polygon"])) for a in drivable_areas if a.get("type") == "car_park"]
    return LaneGraph.linked(graph_lanes, blocks, tuple(areas), where)
