"""Per-proposal sub-metrics on simulated states (P, T, 11): NC, DAC, DDC, TLC, EP, TTC, LK."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
import shapely

from drive.pdm.geometry import CENTER, FRONT_LEFT, FRONT_RIGHT, ego_points, polygons_from_points
from drive.pdm.scene_geometry import SceneGeometry


@dataclass(frozen=True)
class MetricConfig:
    stopped_speed: float = 5e-2  # ego or track at or below: stopped (collision typing)
    ttc_stopped_speed: float = 5e-3  # ego below: TTC step skipped
    behind_angle_deg: float = 150.0
    ahead_angle_deg: float = 30.0
    ttc_horizon_s: float = 1.0
    ttc_stride: int = 3
    ddc_horizon_s: float = 1.0
    ddc_compliant_m: float = 2.0
    ddc_violation_m: float = 6.0
    lk_max_distance_m: float = 0.5
    lk_horizon_s: float = 2.0
    dt: float = 0.1


@dataclass
class EgoAreas:
    """Where each footprint is, per (proposal, step)."""

    points: np.ndarray  # (P, T, 5, 2)
    non_drivable: np.ndarray  # (P, T) bool
    multiple_lanes: np.ndarray
    oncoming: np.ndarray  # centre in no on-route lane or connector
    in_intersection: np.ndarray  # centre in an intersection (DDC, LK)
    rear_axle_in_intersection: np.ndarray  # rear-axle point in an intersection (TTC)

    @cached_property
    def polygons(self) -> np.ndarray:
        """(P, T) shapely polygons of the footprints, made when first asked for."""
        return polygons_from_points(self.points)


def ego_areas(states: np.ndarray, geo: SceneGeometry) -> EgoAreas:
    """Footprint areas per step; every point-in-polygon test treats the boundary as outside."""
    pts = ego_points(states, geo.inputs.vehicle)
    # The footprint points and the rear axle in one query, (P, T, 6, G), each point
    # against the polygons read below: corners drivable areas and lanes, the centre
    # route lanes and intersections, the rear axle intersections.
    corner_wants = geo.is_drivable | geo.is_lane
    wanted = np.stack([corner_wants] * 4 + [geo.is_route_lane | geo.is_intersection, geo.is_intersection])
    both = geo.points_in_map(np.concatenate([pts, states[..., None, :2]], axis=-2), wanted)
    inside, rear_axle = both[:, :, :5], both[:, :, 5]
    corners = inside[:, :, :4]
    drivable_corners = corners[..., geo.is_drivable].any(-1).sum(-1)
    lane_corners = corners[..., geo.is_lane]  # (P, T, 4, L)
    lanes_touched = lane_corners.any(axis=2).sum(-1)
    one_lane_holds_all = lane_corners.all(axis=2).any(-1)
    center = inside[:, :, CENTER]
    return EgoAreas(
        points=pts,
        non_drivable=drivable_corners < 4,
        multiple_lanes=(lanes_touched > 1) & ~one_lane_holds_all,
        oncoming=~center[..., geo.is_route_lane].any(-1),
        in_intersection=center[..., geo.is_intersection].any(-1),
        rear_axle_in_intersection=rear_axle[..., geo.is_intersection].any(-1),
    )


def _relative_angle(ego_xyh: np.ndarray, target_xy: np.ndarray) -> float:
    """Angle in [0, pi] between the ego heading and the direction to the target."""
    d = np.asarray(target_xy, dtype=np.float64) - ego_xyh[:2]
    n = float(np.hypot(d[0], d[1]))
    if n < 1e-9:
        return 0.0
    cosang = (np.cos(ego_xyh[2]) * d[0] + np.sin(ego_xyh[2]) * d[1]) / n
    return float(np.arccos(np.clip(cosang, -1.0, 1.0)))


def no_at_fault_collisions(
    states: np.ndarray, areas: EgoAreas, geo: SceneGeometry, cfg: MetricConfig = MetricConfig()
) -> np.ndarray:
    """NC per proposal (0, 0.5, 1).

    An agent hit without fault is ignored for the rest of NC only: TTC keeps its own
    ignore list (NAVSIM copies `observation.collided_track_ids`, empty in the cache, for
    each metric).
    """
    p_n, t_n = states.shape[:2]
    t_obs = min(t_n, geo.num_obs_steps)
    scores = np.ones(p_n)
    ignored: list[set[int]] = [set() for _ in range(p_n)]
    steps = np.tile(np.arange(t_obs), p_n)
    hits = geo.box_hits(areas.points[:, :t_obs, :4].reshape(-1, 4, 2), steps)
    behind = np.deg2rad(cfg.behind_angle_deg)
    for q, a in hits[np.lexsort((hits[:, 1], hits[:, 0]))]:  # proposal-major, then time
        p, t = divmod(int(q), t_obs)
        a = int(a)
        if a in ignored[p]:
            continue
        s = states[p, t]
        obj = geo.agent_polygons[a, t]
        at_fault: bool
        if np.hypot(s[3], s[4]) <= cfg.stopped_speed:
            at_fault = False  # stopped ego
        elif not geo.agent_is_vehicle_like[a] or geo.agent_first_speed[a] <= cfg.stopped_speed:
            at_fault = True  # static object, or a track at rest when first seen
        elif _relative_angle(s[:3], shapely.get_coordinates(obj.centroid)[0]) > behind:
            at_fault = False  # rear-ended by the object
        elif shapely.LineString(areas.points[p, t, [FRONT_LEFT, FRONT_RIGHT]]).intersects(obj):
            at_fault = True  # front bumper
        else:  # lateral: the ego's fault only when it straddles lanes or left the road
            at_fault = bool(areas.multiple_lanes[p, t] or areas.non_drivable[p, t])
        if at_fault:
            scores[p] = min(scores[p], 0.0 if geo.agent_is_vehicle_like[a] else 0.5)
        else:
            ignored[p].add(a)
    return scores


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    return (~areas.non_drivable.any(axis=1)).astype(np.float64)


def driving_direction_compliance(
    areas: EgoAreas, exclude_intersections: bool, cfg: MetricConfig = MetricConfig()
) -> np.ndarray:
    center = areas.points[:, :, CENTER]
    step = np.zeros(center.shape[:2])
    step[:, 1:] = np.linalg.norm(np.diff(center, axis=1), axis=-1)
    mask = areas.oncoming & ~areas.in_intersection if exclude_intersections else areas.oncoming
    step = step * mask
    w = int(round(cfg.ddc_horizon_s / cfg.dt))
    cs = np.concatenate([np.zeros((len(step), 1)), np.cumsum(step, axis=1)], axis=1)
    t = np.arange(step.shape[1])
    window = cs[:, t + 1] - cs[:, np.maximum(t - w, 0)]  # steps t-w .. t
    return ddc_from_progress(window.max(axis=1), cfg)


def ddc_from_progress(worst_m: np.ndarray, cfg: MetricConfig = MetricConfig()) -> np.ndarray:
    """Worst oncoming progress within any 1 s window -> 1 (< 2 m), 0.5 (< 6 m) or 0."""
    worst_m = np.asarray(worst_m, dtype=np.float64)
    return np.where(worst_m < cfg.ddc_compliant_m, 1.0, np.where(worst_m < cfg.ddc_violation_m, 0.5, 0.0))


def traffic_light_compliance(areas: EgoAreas, geo: SceneGeometry) -> np.ndarray:
    p_n, t_n = areas.points.shape[:2]
    scores = np.ones(p_n)
    route = set(geo.inputs.route.lane_ids)
    for t in range(t_n):
        red = [geo.connector_polygons[i] for i in geo.inputs.traffic_lights.red_at(t) if i in route]
        if not red:
            continue
        hit = shapely.intersects(areas.polygons[:, t, None], np.array(red, dtype=object)[None]).any(axis=1)
        scores[hit] = 0.0
    return scores


def raw_progress(areas: EgoAreas, geo: SceneGeometry) -> np.ndarray:
    """Arc length along the route centreline between first and last centre, >= 0."""
    c = areas.points[:, :, CENTER]
    s0 = shapely.line_locate_point(geo.route_line, shapely.points(c[:, 0]))
    s1 = shapely.line_locate_point(geo.route_line, shapely.points(c[:, -1]))
    return np.maximum(s1 - s0, 0.0)


def time_to_collision(
    states: np.ndarray, areas: EgoAreas, geo: SceneGeometry, obs_steps: int, cfg: MetricConfig = MetricConfig()
) -> np.ndarray:
    """TTC per proposal: 0 if the footprint projected 0-0.9 s ahead meets a relevant object.

    The ignore list starts empty (not from NC's not-at-fault agents): an object first met
    in a harmless position (not ahead, ego not in a risky area) is ignored from then on.
    """
    p_n, t_n = states.shape[:2]
    scores = np.ones(p_n)
    offsets = np.arange(0, int(round(cfg.ttc_horizon_s / cfg.dt)), cfg.ttc_stride)
    t_last = min(t_n, obs_steps - int(offsets[-1]))
    if t_last <= 0:
        return scores
    speed = np.hypot(states[:, :t_last, 3], states[:, :t_last, 4])
    heading = states[:, :t_last, 2]
    shift = np.stack([np.cos(heading), np.sin(heading)], -1) * speed[..., None]  # (P, T, 2) m/s
    corners = (
        areas.points[:, :t_last, None, :4] + shift[:, :, None, None, :] * (offsets * cfg.dt)[None, None, :, None, None]
    )
    p_idx, t_idx, k_idx = np.meshgrid(np.arange(p_n), np.arange(t_last), np.arange(len(offsets)), indexing="ij")
    keep = (speed[p_idx, t_idx] >= cfg.ttc_stopped_speed).reshape(-1)
    p_f, t_f, k_f = p_idx.reshape(-1)[keep], t_idx.reshape(-1)[keep], k_idx.reshape(-1)[keep]
    hits = geo.box_hits(corners.reshape(-1, 4, 2)[keep], t_f + offsets[k_f])
    if len(hits) == 0:
        return scores
    q, a = hits[:, 0], hits[:, 1]
    order = np.lexsort((a, k_f[q], t_f[q], p_f[q]))
    ahead, behind = np.deg2rad(cfg.ahead_angle_deg), np.deg2rad(cfg.behind_angle_deg)
    ign: list[set[int]] = [set() for _ in range(p_n)]
    for i in order:
        p, t, obs_t, agent = int(p_f[q[i]]), int(t_f[q[i]]), int(t_f[q[i]] + offsets[k_f[q[i]]]), int(a[i])
        if scores[p] == 0.0 or agent in ign[p]:
            continue
        centroid = shapely.get_coordinates(geo.agent_polygons[agent, obs_t].centroid)[0]
        angle = _relative_angle(states[p, t, :3], centroid)
        # NAVSIM asks whether the rear axle (the state's point), not the centre, is in an intersection.
        risky_area = areas.multiple_lanes[p, t] or areas.non_drivable[p, t] or areas.rear_axle_in_intersection[p, t]
        if angle < ahead or (risky_area and angle <= behind):
            scores[p] = 0.0
        else:
            ign[p].add(agent)
    return scores


def lane_keeping(areas: EgoAreas, geo: SceneGeometry, cfg: MetricConfig = MetricConfig()) -> np.ndarray:
    """0 if the centre stays > 0.5 m off the route centreline for 2 s (intersections skipped)."""
    c = areas.points[:, :, CENTER]
    dist = shapely.distance(geo.route_line, shapely.points(c.reshape(-1, 2))).reshape(c.shape[:2])
    need = int(np.ceil(cfg.lk_horizon_s / cfg.dt - 1e-9))
    return lane_keeping_from_distances(dist, areas.in_intersection, need, cfg.lk_max_distance_m)


def lane_keeping_from_distances(
    dist: np.ndarray, in_intersection: np.ndarray, need: int, max_dist: float
) -> np.ndarray:
    scores = np.ones(len(dist))
    for p in range(len(dist)):
        run = 0
        for t in range(dist.shape[1]):
            if in_intersection[p, t]:
                continue  # neither counts nor resets
            run = run + 1 if dist[p, t] > max_dist else 0
            if run >= need:
                scores[p] = 0.0
                break
    return scores
