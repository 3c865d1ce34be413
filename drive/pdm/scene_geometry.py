"""Per-scene geometry shared by every proposal scored in that scene.

Built once from `SceneInputs`: spatial indexes over the map polygons and over the
agent boxes at every observation step, the route centreline, red-light connectors.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from drive.pdm.geometry import box_points, dedupe_polyline
from drive.pdm.inputs import AGENT_CATEGORIES, SceneInputs


@dataclass
class SceneGeometry:
    inputs: SceneInputs
    map_tree: shapely.STRtree
    map_polygons: np.ndarray  # map polygons: DAC drivable areas, intersections, lanes, connectors
    is_drivable: np.ndarray  # (G,) bool: roadblock / car-park area or intersection
    is_lane: np.ndarray  # (G,) bool: lane or lane connector
    is_route_lane: np.ndarray  # (G,) bool: lane or connector on the route
    is_intersection: np.ndarray  # (G,) bool
    connector_polygons: dict[str, shapely.Polygon]
    route_line: shapely.LineString
    route_xy: np.ndarray
    agent_polygons: np.ndarray  # (A, T_obs) object array, None where invalid
    agent_tree: shapely.STRtree  # over the valid (agent, step) boxes
    agent_flat: np.ndarray  # (K, 2) int: (agent index, step) of each tree entry
    agent_is_vehicle_like: np.ndarray  # (A,) bool: category in AGENT_CATEGORIES
    agent_first_speed: np.ndarray  # (A,) speed at the track's first valid step (NAVSIM's "stopped track")

    @classmethod
    def build(cls, inputs: SceneInputs) -> SceneGeometry:
        m = inputs.map
        # DAC's drivable set: roadblocks and car parks (generic areas left out) + intersections.
        dac = m.dac_drivable_mask
        drivable = [(r, i) for r, i, keep in zip(m.drivable_areas.rings, m.drivable_areas.ids, dac) if keep]
        groups = [
            ([r for r, _ in drivable], [i for _, i in drivable], "drivable"),
            (m.intersections.rings, m.intersections.ids, "intersection"),
            (m.lanes.polygons, m.lanes.ids, "lane"),
            (m.lane_connectors.polygons, m.lane_connectors.ids, "lane"),
        ]
        polys, kinds, ids = [], [], []
        for rings, gids, kind in groups:
            polys.extend(shapely.polygons(list(r)) for r in rings)
            kinds.extend([kind] * len(rings))
            ids.extend(gids)
        polys_arr = np.empty(len(polys), dtype=object)
        polys_arr[:] = polys
        kinds_arr = np.array(kinds, dtype=object)
        route_ids = set(inputs.route.lane_ids)
        is_lane = kinds_arr == "lane"
        is_route = is_lane & np.array([i in route_ids for i in ids], dtype=bool)
        connectors = {i: shapely.polygons(list(r)) for i, r in zip(m.lane_connectors.ids, m.lane_connectors.polygons)}

        ag = inputs.agents
        n_a, n_t = ag.valid.shape
        pts = box_points(ag.poses, ag.sizes[:, None, 0], ag.sizes[:, None, 1])  # (A, T, 5, 2)
        agent_polys = np.full((n_a, n_t), None, dtype=object)
        flat = np.argwhere(ag.valid)
        if len(flat):
            agent_polys[flat[:, 0], flat[:, 1]] = shapely.polygons(pts[flat[:, 0], flat[:, 1], :4])
        route_xy = dedupe_polyline(inputs.route.centerline)
        return cls(
            inputs=inputs,
            map_tree=shapely.STRtree(polys_arr),
            map_polygons=polys_arr,
            is_drivable=(kinds_arr == "drivable") | (kinds_arr == "intersection"),
            is_lane=is_lane,
            is_route_lane=is_route,
            is_intersection=kinds_arr == "intersection",
            connector_polygons=connectors,
            route_line=shapely.LineString(route_xy),
            route_xy=route_xy,
            agent_polygons=agent_polys,
            agent_tree=shapely.STRtree(agent_polys[flat[:, 0], flat[:, 1]] if len(flat) else np.empty(0, dtype=object)),
            agent_flat=flat.reshape(-1, 2),
            agent_is_vehicle_like=np.array([c in AGENT_CATEGORIES for c in ag.categories], dtype=bool),
            agent_first_speed=_first_speeds(ag.velocities, ag.valid),
        )

    @property
    def num_obs_steps(self) -> int:
        return self.inputs.agents.num_steps

    def points_in_map(self, points: np.ndarray) -> np.ndarray:
        """(..., 2) points -> (..., G) bool: point lies strictly inside map polygon g.

        A point on a polygon's boundary is outside, as in NAVSIM, which tests footprint
        points with `shapely.vectorized.contains` (`PDMDrivableMap.points_in_polygons`)
        and single points with an STRtree query `within` (`is_in_layer`).
        """
        flat = points.reshape(-1, 2)
        hit = np.zeros((len(flat), len(self.map_polygons)), dtype=bool)
        if len(self.map_polygons) and len(flat):
            pairs = self.map_tree.query(shapely.points(flat), predicate="within")
            hit[pairs[0], pairs[1]] = True
        return hit.reshape(points.shape[:-1] + (len(self.map_polygons),))

    def agent_hits(self, polygons: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """Ego polygons (N,) at observation steps (N,) -> (K, 2) pairs (query index, agent).

        Boxes that only touch count, as NAVSIM's occupancy-map query `intersects` does.
        """
        if len(self.agent_flat) == 0 or len(polygons) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        q, e = self.agent_tree.query(polygons, predicate="intersects")
        same = self.agent_flat[e, 1] == steps[q]
        return np.stack([q[same], self.agent_flat[e[same], 0]], axis=1)


def _first_speeds(velocities: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(A, T, 2), (A, T) -> (A,): each track's speed when first observed.

    NAVSIM classifies collisions with `observation.unique_objects[token]`, the first
    occurrence of each track in the observation, so "stopped track" means stopped when
    first seen, whatever the track does later. A never-valid track gets 0 (unused).
    """
    if velocities.shape[0] == 0:
        return np.zeros(0)
    first = np.argmax(valid, axis=1)
    return np.linalg.norm(velocities[np.arange(len(first)), first], axis=-1) * valid.any(axis=1)
