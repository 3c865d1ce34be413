"""A NAVSIM route (roadblock ids) as a lane path in driving order: the lane ids an
imported log's /route message names.

NAVSIM's route is a list of roadblocks; its centreline is the lane path through them
from the ego's lane.  Two rules (`RULES`):

- "navsim" (the default): NAVSIM's own, as its PDM-Closed builds it (roadblock
  correction, starting lane, Dijkstra to the last roadblock; drive/logs/route.py
  `navsim_route`), for the Pacifica NAVSIM's metric cache gives the planner;
- "shortest" (the rule before): start at the route lane (or connector) that holds the ego
  and points its way (else the nearest such), then the shortest path by centreline length
  through lanes and connectors of the route's roadblocks that reaches the furthest
  roadblock along the route.

Scenes cut from the log take their centreline per scene by NAVSIM's rule from the
roadblocks (drive/logs/cutting.py); these lane ids serve the log's own route.
"""

from __future__ import annotations

import heapq

import numpy as np

from drive.navsim.source import NavsimError


def _heading_at(center: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """Distance from xy to the polyline and the polyline's heading at the closest segment."""
    a, b = center[:-1], center[1:]
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", xy - a, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-12), 0, 1)
    p = a + t[:, None] * d
    dist = np.linalg.norm(p - xy, axis=1)
    k = int(np.argmin(dist))
    return float(dist[k]), float(np.arctan2(d[k, 1], d[k, 0]))


RULES = ("navsim", "shortest")


def lane_path(
    map_obj: dict,
    roadblock_ids: tuple[str, ...],
    ego_xy: np.ndarray,
    ego_yaw: float,
    where: str,
    rule: str = "navsim",
) -> list[str]:
    """The route's lanes from the ego at rear-axle (ego_xy, ego_yaw), by `rule`."""
    if rule == "navsim":
        return _navsim_lanes(map_obj, roadblock_ids, ego_xy, ego_yaw, where)
    if rule != "shortest":
        raise NavsimError(f"{where}: route rule {rule!r} is not one of {list(RULES)}")
    return _shortest_lanes(map_obj, roadblock_ids, ego_xy, ego_yaw, where)


def _navsim_lanes(map_obj: dict, roadblock_ids, ego_xy, ego_yaw: float, where: str) -> list[str]:
    from drive.logs.route import RouteError, graph_from_map, navsim_route
    from drive.logs.vehicle import VehicleParams

    v = VehicleParams()  # NAVSIM's metric cache plans for the Pacifica
    try:
        graph = graph_from_map(
            map_obj["lanes"],
            map_obj["lane_connectors"],
            map_obj.get("drivable_areas", []),
            map_obj.get("roadblock_connectors", []),
            map_obj.get("intersections", []),
            where,
        )
        route = navsim_route(
            graph,
            tuple(roadblock_ids),
            np.array([float(ego_xy[0]), float(ego_xy[1]), float(ego_yaw)]),
            (v.length, v.width, v.rear_axle_to_center),
        )
    except RouteError as exc:
        raise NavsimError(str(exc)) from None
    return list(route.lane_path)


def _shortest_lanes(map_obj: dict, roadblock_ids, ego_xy, ego_yaw: float, where: str) -> list[str]:
    from shapely.geometry import Point, Polygon

    order: dict[str, int] = {}
    for rb in roadblock_ids:
        order.setdefault(rb, len(order))
    nodes: dict[str, dict] = {}
    for kind in ("lanes", "lane_connectors"):
        for e in map_obj[kind]:
            if e.get("roadblock_id") in order:
                nodes[e["id"]] = e
    if not nodes:
        raise NavsimError(f"{where}: route roadblocks {list(order)[:3]}... hold no lanes in the map")
    centers = {k: np.asarray(e["centerline"], float) for k, e in nodes.items()}
    point = Point(float(ego_xy[0]), float(ego_xy[1]))

    def start_key(k: str):
        dist, heading = _heading_at(centers[k], np.asarray(ego_xy, float)[None])
        aligned = abs(np.arctan2(np.sin(heading - ego_yaw), np.cos(heading - ego_yaw))) < np.pi / 2
        inside = Polygon(nodes[k]["polygon"]).contains(point) if "polygon" in nodes[k] else False
        return (not (inside and aligned), not aligned, dist, k)

    start = min(nodes, key=start_key)

    def successors(k: str) -> list[str]:
        e = nodes[k]
        nxt = [e["outgoing_lane"]] if "outgoing_lane" in e else list(e.get("successors", []))
        return [n for n in nxt if n in nodes]

    length = {k: float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) for k, c in centers.items()}
    best = {start: 0.0}
    parent: dict[str, str | None] = {start: None}
    heap = [(0.0, start)]
    while heap:
        cost, k = heapq.heappop(heap)
        if cost > best[k]:
            continue
        for n in successors(k):
            c = cost + length[n]
            if c < best.get(n, np.inf):
                best[n], parent[n] = c, k
                heapq.heappush(heap, (c, n))
    # furthest roadblock along the route, then the shortest way there
    goal = min(best, key=lambda k: (-order[nodes[k]["roadblock_id"]], best[k], k))
    path = [goal]
    while parent[path[-1]] is not None:
        path.append(parent[path[-1]])
    return path[::-1]
