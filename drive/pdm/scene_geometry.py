"""Per-scene geometry shared by every proposal scored in that scene.

Built once from `SceneInputs`: a spatial index over the map polygons, the agent boxes
at every observation step with their bounding boxes, the route centreline, red-light
connectors. Map polygons and agent boxes are prepared (GEOS indexes their edges once),
and a footprint meets an agent only if their bounding boxes do, so only those pairs get
the exact test.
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
    agent_bounds: np.ndarray  # (A, T_obs, 4) xmin, ymin, xmax, ymax of each box, NaN where invalid
    agent_flat: np.ndarray  # (K, 2) int: (agent index, step) of each valid box
    agent_is_vehicle_like: np.ndarray  # (A,) bool: category in AGENT_CATEGORIES
    agent_first_speed: np.ndarray  # (A,) speed at the track's first valid step (NAVSIM's "stopped track")

    @classmethod
    def build(cls, inputs: SceneInputs, prepared: bool = True) -> SceneGeometry:
        """prepared: prepare the map polygons and agent boxes (GEOS indexes their edges
        once, so each point-in-polygon or overlap test against them is cheap)."""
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
        if prepared:
            shapely.prepare(polys_arr)
            shapely.prepare(agent_polys[flat[:, 0], flat[:, 1]])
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
            agent_bounds=np.where(
                ag.valid[..., None], np.concatenate([pts[..., :4, :].min(-2), pts[..., :4, :].max(-2)], -1), np.nan
            ),
            agent_flat=flat.reshape(-1, 2),
            agent_is_vehicle_like=np.array([c in AGENT_CATEGORIES for c in ag.categories], dtype=bool),
            agent_first_speed=_first_speeds(ag.velocities, ag.valid),
        )

    @property
    def num_obs_steps(self) -> int:
        return self.inputs.agents.num_steps

    def points_in_map(self, points: np.ndarray, wanted: np.ndarray | None = None) -> np.ndarray:
        """(..., 2) points -> (..., G) bool: point lies strictly inside map polygon g.

        A point on a polygon's boundary is outside, as in NAVSIM, which tests footprint
        points with `shapely.vectorized.contains` (`PDMDrivableMap.points_in_polygons`)
        and single points with an STRtree query `within` (`is_in_layer`).
        wanted: (K, G) bool for points (..., K, 2): point k is tested against polygon g
        only where wanted[k, g] (False elsewhere).
        """
        n_g = len(self.map_polygons)
        flat = points.reshape(-1, 2)
        hit = np.zeros((len(flat), n_g), dtype=bool)
        idx = np.arange(len(flat))
        if wanted is not None:
            kind = idx % points.shape[-2]
            idx = idx[wanted.any(axis=1)[kind]]
        if n_g and len(idx):
            # Candidates by bounding box, then the exact test against each (prepared)
            # polygon: `contains_xy` is `contains(polygon, point)`, i.e. `within`.
            p, g = self.map_tree.query(shapely.points(flat[idx]))
            p = idx[p]
            if wanted is not None:
                keep = wanted[p % points.shape[-2], g]
                p, g = p[keep], g[keep]
            inside = shapely.contains_xy(self.map_polygons[g], flat[p, 0], flat[p, 1])
            hit[p[inside], g[inside]] = True
        return hit.reshape(points.shape[:-1] + (n_g,))

    def agent_hits(self, polygons: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """Ego polygons (N,) at observation steps (N,) -> (K, 2) pairs (query index, agent).

        Boxes that only touch count, as NAVSIM's occupancy-map query `intersects` does.
        """
        if len(self.agent_flat) == 0 or len(polygons) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        q, a = self._candidates(shapely.bounds(polygons), steps)
        meets = shapely.intersects(self.agent_polygons[a, steps[q]], polygons[q])
        return np.stack([q[meets], a[meets]], axis=1)

    def box_hits(self, corners: np.ndarray, steps: np.ndarray) -> np.ndarray:
        """`agent_hits` of the boxes with corners (N, 4, 2); only boxes whose bounding box
        meets an agent's at that step become polygons."""
        if len(self.agent_flat) == 0 or len(corners) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        q, a = self._candidates(np.concatenate([lo, hi], axis=1), steps)
        boxes, inverse = np.unique(q, return_inverse=True)
        meets = shapely.intersects(self.agent_polygons[a, steps[q]], shapely.polygons(corners[boxes])[inverse])
        return np.stack([q[meets], a[meets]], axis=1)

    def _candidates(self, bounds: np.ndarray, steps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(query, agent) pairs whose bounding boxes (xmin, ymin, xmax, ymax) meet at the
        query's step, touching included (as GEOS envelopes): a superset of the hits."""
        ab = self.agent_bounds[:, steps]  # (A, N, 4), NaN where the agent is absent
        meet = (
            (bounds[:, 0] <= ab[..., 2])
            & (bounds[:, 2] >= ab[..., 0])
            & (bounds[:, 1] <= ab[..., 3])
            & (bounds[:, 3] >= ab[..., 1])
        )
        a, q = np.nonzero(meet)
        return q, a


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
