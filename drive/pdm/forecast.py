"""The world PDM-Closed plans in: NAVSIM's constant-velocity forecast of the current
detections (pdm_planner/observation/pdm_observation.py `update`, pdm_object_manager.py).

NAVSIM's PDM-Closed sees only the objects detected at t0 and moves them on:

- objects whose centre is more than 100 m from the ego's centre are dropped; of the rest
  the nearest 50 vehicles, 25 pedestrians, 10 bicycles and 50 static objects are kept
  (nearest by centre distance, per class);
- an agent moves along its box heading (turned by pi when its velocity points backwards,
  more than 90 degrees off the heading) at its speed, the box translated, never turned;
  static objects stay;
- the forecast has a resolution of 0.2 s: steps 2k and 2k + 1 (10 Hz) both show the
  boxes at 0.2 k s;
- an object whose box meets the ego's footprint at t0 is ignored by everything
  (NAVSIM's `collided_track_ids`): it is left out of the forecast here; a red connector
  the footprint lies within is ignored by the IDM lead search only;
- the red lights are those at t0 on route connectors, held for the whole horizon.

The occupancy order is NAVSIM's: static objects, then vehicles, pedestrians, bicycles,
each nearest first, then red connectors; the IDM lead search reads intersections in the
order of an STRtree over them (`occupancy`), as NAVSIM's occupancy maps answer them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import shapely

from drive.pdm.inputs import AGENT_CATEGORIES, Agents, SceneInputs, TrafficLights

RADIUS_M = 100.0
MAX_AGENTS = {"vehicle": 50, "pedestrian": 25, "bicycle": 10}
MAX_STATIC = 50
SAMPLE_EVERY = 2  # forecast resolution in 10 Hz steps (observation_sample_res)
DT_S = 0.1
# nuPlan's TrackedObjectType order (TrackedObjects sorts detections by it); the project's
# generic "static" category has no nuPlan type and sorts with the generic objects.
TYPE_ORDER = {
    "vehicle": 0,
    "pedestrian": 1,
    "bicycle": 2,
    "traffic_cone": 3,
    "barrier": 4,
    "czone_sign": 5,
    "generic_object": 6,
    "static": 6,
}
RED = "red"


def nuplan_box(center: np.ndarray, half_length, half_width) -> np.ndarray:
    """(..., 3) centre poses -> (..., 4, 2) corners FL, RL, RR, FR as nuPlan computes them
    (`translate_longitudinally_and_laterally`: x + (lat cos(h + pi/2) + lon cos(h)))."""
    h = center[..., 2]
    hp = h + np.pi / 2.0
    corners = []
    for lon_sign, lat_sign in ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0)):
        lon, lat = lon_sign * np.asarray(half_length), lat_sign * np.asarray(half_width)
        dx = lat * np.cos(hp) + lon * np.cos(h)
        dy = lat * np.sin(hp) + lon * np.sin(h)
        corners.append(np.stack([center[..., 0] + dx, center[..., 1] + dy], -1))
    return np.stack(corners, axis=-2)


def ego_footprint(pose: np.ndarray, vehicle) -> tuple[np.ndarray, np.ndarray]:
    """Rear-axle pose(s) (..., 3) -> nuPlan's car footprint: centre (..., 3), corners (..., 4, 2)."""
    length = vehicle.rear_axle_to_front + vehicle.rear_axle_to_rear
    half_length = length / 2.0
    to_center = half_length - vehicle.rear_axle_to_rear
    pose = np.asarray(pose, dtype=np.float64)
    center = np.stack(
        [
            pose[..., 0] + to_center * np.cos(pose[..., 2]),
            pose[..., 1] + to_center * np.sin(pose[..., 2]),
            pose[..., 2],
        ],
        -1,
    )
    return center, nuplan_box(center, half_length, vehicle.width / 2.0)


@dataclass
class Forecast:
    """The forecast objects (indices into `inputs.agents`, NAVSIM's occupancy order), their
    motion, and the scene to score proposals in (`inputs`: these objects moving so, the red
    lights held)."""

    objects: np.ndarray  # (K,) agent indices, statics first
    corners: np.ndarray  # (K, 4, 2) box corners at t0 (nuPlan's arithmetic)
    dxy: np.ndarray  # (K, 2) velocity along the (possibly reversed) heading, 0 for statics
    speeds: np.ndarray  # (K,) |v| at t0 (0 for statics)
    headings: np.ndarray  # (K,) box headings
    is_agent: np.ndarray  # (K,) vehicle, pedestrian or bicycle
    red_ids: tuple[str, ...]  # red on-route connectors at t0 (traffic-light order)
    red_polygons: tuple[shapely.Polygon, ...]
    ignored_red: frozenset[str]  # red connectors the ego lies within at t0
    inputs: SceneInputs  # for scoring: the forecast agents and held lights
    _maps: dict = field(default_factory=dict)

    def occupancy(self, step: int) -> tuple[list, np.ndarray, shapely.STRtree]:
        """Tokens ((RED, id) or (index into objects)), polygons and STRtree at 10 Hz `step`."""
        k = step // SAMPLE_EVERY
        if k not in self._maps:
            delta = float(k * SAMPLE_EVERY) * DT_S
            corners = self.corners + delta * self.dxy[:, None, :]
            ring = np.concatenate([corners, corners[:, :1]], axis=1)
            polys = list(shapely.polygons(ring)) if len(ring) else []
            tokens = list(range(len(polys))) + [(RED, i) for i in self.red_ids]
            geoms = np.empty(len(tokens), dtype=object)
            geoms[:] = polys + list(self.red_polygons)
            self._maps[k] = (tokens, geoms, shapely.STRtree(geoms, 10))
        return self._maps[k]


def forecast(inputs: SceneInputs, steps: int = 52) -> Forecast:
    """NAVSIM's forecast of `inputs` at t0 over `steps` 10 Hz steps (52: NAVSIM's 0..5.1 s)."""
    ag = inputs.agents
    ego_pose = inputs.ego.to_array()[:3]
    ego_center, ego_corners = ego_footprint(ego_pose, inputs.vehicle)
    ego_poly = shapely.Polygon(ego_corners)
    present = [i for i in range(len(ag.track_ids)) if ag.valid.shape[1] and ag.valid[i, 0]]
    present.sort(key=lambda i: TYPE_ORDER[ag.categories[i]])  # stable, as TrackedObjects sorts
    kept = []
    for i in present:
        cx, cy = ag.poses[i, 0, :2]
        if float(np.hypot(ego_center[0] - cx, ego_center[1] - cy)) > RADIUS_M:
            continue
        kept.append(i)

    def nearest(idx: list[int], cap: int) -> list[int]:
        if not idx:
            return []
        c = ag.poses[idx, 0, :2]
        d = ((c - ego_center[None, :2]) ** 2.0).sum(axis=-1) ** 0.5
        return [idx[j] for j in np.argsort(d)][:cap]

    statics = nearest([i for i in kept if ag.categories[i] not in AGENT_CATEGORIES], MAX_STATIC)
    dynamic = []
    for cat, cap in MAX_AGENTS.items():
        dynamic += nearest([i for i in kept if ag.categories[i] == cat], cap)
    order = np.array(statics + dynamic, dtype=np.int64)
    poses = ag.poses[order, 0] if len(order) else np.zeros((0, 3))
    corners = (
        nuplan_box(poses, ag.sizes[order, 0] / 2.0, ag.sizes[order, 1] / 2.0) if len(order) else np.zeros((0, 4, 2))
    )
    is_agent = np.array([ag.categories[i] in AGENT_CATEGORIES for i in order], dtype=bool)
    vel = ag.velocities[order, 0] if len(order) else np.zeros((0, 2))
    speed = np.array([float(np.hypot(v[0], v[1])) for v in vel]) if len(order) else np.zeros(0)
    dxy = np.zeros((len(order), 2))
    for j in range(len(order)):
        if not is_agent[j]:
            continue
        h = poses[j, 2]
        forward = np.abs(_normalize(h - np.arctan2(vel[j, 1], vel[j, 0]))) < np.pi / 2
        th = h if forward else _normalize(h + np.pi)
        dxy[j] = (np.cos(th) * speed[j], np.sin(th) * speed[j])
    speed = np.where(is_agent, speed, 0.0)

    route = set(inputs.route.lane_ids)
    conns = dict(zip(inputs.map.lane_connectors.ids, inputs.map.lane_connectors.polygons))
    red_ids = tuple(c for c in inputs.traffic_lights.red_at(0) if c in route and c in conns)
    red_polys = tuple(shapely.Polygon(conns[c]) for c in red_ids)

    # What the ego's footprint meets at t0 is ignored from the start.
    ring = np.concatenate([corners, corners[:, :1]], axis=1)
    touching = shapely.intersects(shapely.polygons(ring), ego_poly) if len(order) else np.zeros(0, bool)
    keep = ~touching
    ignored_red = frozenset(c for c, p in zip(red_ids, red_polys) if ego_poly.within(p))

    fc = Forecast(
        objects=order[keep],
        corners=corners[keep],
        dxy=dxy[keep],
        speeds=speed[keep],
        headings=poses[keep, 2] if len(order) else np.zeros(0),
        is_agent=is_agent[keep],
        red_ids=red_ids,
        red_polygons=red_polys,
        ignored_red=ignored_red,
        inputs=inputs,
    )
    fc.inputs = _forecast_inputs(inputs, fc, steps)
    return fc


def _normalize(a):
    return np.arctan2(np.sin(a), np.cos(a))


def _forecast_inputs(inputs: SceneInputs, fc: Forecast, steps: int) -> SceneInputs:
    """The scene as the forecast sees it: the kept objects' boxes moved on, lights held."""
    ag = inputs.agents
    k = len(fc.objects)
    t = np.arange(steps)
    delta = (SAMPLE_EVERY * (t // SAMPLE_EVERY)).astype(np.float64) * DT_S  # (T,)
    center = ag.poses[fc.objects, 0] if k else np.zeros((0, 3))
    poses = np.repeat(center[:, None, :], steps, axis=1)
    poses[..., :2] = center[:, None, :2] + delta[None, :, None] * fc.dxy[:, None, :]
    vel = np.repeat((ag.velocities[fc.objects, 0] if k else np.zeros((0, 2)))[:, None, :], steps, axis=1)
    agents = Agents(
        tuple(ag.track_ids[i] for i in fc.objects),
        tuple(ag.categories[i] for i in fc.objects),
        ag.sizes[fc.objects] if k else np.zeros((0, 3)),
        poses,
        vel,
        np.ones((k, steps), dtype=bool),
    )
    lights = TrafficLights(tuple(fc.red_ids for _ in range(steps)) if fc.red_ids else ())
    return replace(inputs, agents=agents, traffic_lights=lights, pdm_closed_states=None, human_states=None)
