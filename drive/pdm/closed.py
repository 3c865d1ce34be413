"""Reference planners: PDM-Closed (normalises ego progress) and constant velocity.

PDM-Closed builds 15 proposals along the route centreline: IDM longitudinal profiles
at 5 target speeds (fractions of the speed limit) x 3 lateral offsets. Each is
simulated with the same tracker and bicycle model and scored (NC * DAC * DDC *
(5 EP + 5 TTC + 2 C) / 12, EP normalised over the proposals); the best is returned.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely

from drive.pdm.combine import normalize_progress
from drive.pdm.geometry import global_to_local, interpolate_polyline
from drive.pdm.inputs import SIM_DT_S, SIM_STEPS, SceneInputs
from drive.pdm.rollouts import score_states
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.simulate import simulate
from drive.pdm.trajectory import reference_states


@dataclass(frozen=True)
class PDMClosedConfig:
    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets: tuple[float, ...] = (-1.0, 0.0, 1.0)
    fallback_speed_limit: float = 15.0  # m/s when the map gives none
    accel_max: float = 1.5
    decel_max: float = 3.0
    min_gap: float = 1.0
    headway_s: float = 1.5
    exponent: float = 4.0
    plan_interval_s: float = 0.5
    plan_steps: int = 8


def speed_limit(inputs: SceneInputs, geo: SceneGeometry, cfg: PDMClosedConfig) -> float:
    """Limit of the on-route lane whose centreline is nearest the ego rear axle."""
    lanes = inputs.map.lanes, inputs.map.lane_connectors
    route = set(inputs.route.lane_ids)
    ego = shapely.Point(inputs.ego.x, inputs.ego.y)
    best, best_d = float("nan"), np.inf
    for group in lanes:
        for lid, cl, lim in zip(group.ids, group.centerlines, group.speed_limits_mps):
            if lid in route:
                d = ego.distance(shapely.LineString(cl))
                if d < best_d:
                    best, best_d = float(lim), d
    return best if np.isfinite(best) and best > 0 else cfg.fallback_speed_limit


def _frenet(xy: np.ndarray, geo: SceneGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Arc length and signed lateral offset (left +) of points (..., 2) on the route line."""
    pts = shapely.points(xy.reshape(-1, 2))
    s = shapely.line_locate_point(geo.route_line, pts)
    foot = interpolate_polyline(geo.route_xy, s)
    d = xy.reshape(-1, 2) - foot[:, :2]
    lat = np.cos(foot[:, 2]) * d[:, 1] - np.sin(foot[:, 2]) * d[:, 0]
    return s.reshape(xy.shape[:-1]), lat.reshape(xy.shape[:-1])


def _obstacles(inputs: SceneInputs, geo: SceneGeometry, steps: int) -> tuple[np.ndarray, ...]:
    """Per (object, step): rear arc length, lateral extent, speed along the route."""
    ag = inputs.agents
    s_min = np.full((0, steps), np.inf)
    lat_lo = lat_hi = v_along = np.zeros((0, steps))
    if len(ag.track_ids):
        corners = []
        for a in range(len(ag.track_ids)):
            row = [
                shapely.get_coordinates(p)[:4] if p is not None else np.full((4, 2), np.nan)
                for p in geo.agent_polygons[a, :steps]
            ]
            corners.append(row)
        c = np.asarray(corners)  # (A, T, 4, 2)
        ok = np.isfinite(c[..., 0, 0])
        s = np.full(c.shape[:3], np.inf)
        lat = np.zeros(c.shape[:3])
        if ok.any():
            s[ok], lat[ok] = _frenet(c[ok], geo)
        s_min = np.where(ok, s.min(-1), np.inf)
        lat_lo, lat_hi = lat.min(-1), lat.max(-1)
        foot = interpolate_polyline(geo.route_xy, np.where(ok, s_min, 0.0))
        vel = ag.velocities[:, :steps]
        v_along = vel[..., 0] * np.cos(foot[..., 2]) + vel[..., 1] * np.sin(foot[..., 2])
    # Red on-route connectors: stop before their start, across the whole road.
    route = set(inputs.route.lane_ids)
    red = np.full((1, steps), np.inf)
    for t in range(steps):
        ids = [i for i in inputs.traffic_lights.red_at(t) if i in route]
        if ids:
            verts = np.concatenate([shapely.get_coordinates(geo.connector_polygons[i]) for i in ids])
            red[0, t] = _frenet(verts, geo)[0].min()
    s_min = np.concatenate([s_min, red])
    lat_lo = np.concatenate([lat_lo, np.full((1, steps), -np.inf)])
    lat_hi = np.concatenate([lat_hi, np.full((1, steps), np.inf)])
    v_along = np.concatenate([v_along, np.zeros((1, steps))])
    return s_min, lat_lo, lat_hi, v_along


def idm_proposals(
    inputs: SceneInputs, geo: SceneGeometry, cfg: PDMClosedConfig = PDMClosedConfig()
) -> tuple[np.ndarray, list[tuple[float, float]]]:
    """(P, 40, 3) global proposal poses at 0.1 s .. 4.0 s and their (speed, offset)."""
    steps = SIM_STEPS
    limit = speed_limit(inputs, geo, cfg)
    combos = [(f * limit, d) for d in cfg.lateral_offsets for f in cfg.speed_fractions]
    target = np.array([c[0] for c in combos])
    offset = np.array([c[1] for c in combos])
    s_obj, lo, hi, v_obj = _obstacles(inputs, geo, steps)
    half_w = inputs.vehicle.width / 2.0
    front = inputs.vehicle.rear_axle_to_front
    s0, _ = _frenet(np.array([[inputs.ego.x, inputs.ego.y]]), geo)
    s = np.full(len(combos), float(s0[0]))
    v = np.full(len(combos), max(float(inputs.ego.vx), 0.0))
    blocks = (lo[None] < offset[:, None, None] + half_w) & (hi[None] > offset[:, None, None] - half_w)  # (P, O, T)
    out_s = np.empty((len(combos), steps - 1))
    for t in range(steps - 1):
        gap = s_obj[None, :, t] - (s[:, None] + front)  # (P, O)
        ahead = blocks[:, :, t] & (s_obj[None, :, t] > s[:, None])
        gap = np.where(ahead, gap, np.inf)
        lead = np.argmin(gap, axis=1)
        g = gap[np.arange(len(s)), lead]
        dv = v - v_obj[lead, t]
        s_star = cfg.min_gap + v * cfg.headway_s + v * dv / (2.0 * np.sqrt(cfg.accel_max * cfg.decel_max))
        interaction = np.where(np.isfinite(g), (np.maximum(s_star, 0.0) / np.maximum(g, 1e-3)) ** 2, 0.0)
        acc = cfg.accel_max * (1.0 - (v / np.maximum(target, 1e-3)) ** cfg.exponent - interaction)
        acc = np.clip(acc, -cfg.decel_max, cfg.accel_max)
        v = np.maximum(v + acc * SIM_DT_S, 0.0)
        s = s + v * SIM_DT_S
        out_s[:, t] = s
    base = interpolate_polyline(geo.route_xy, out_s)  # (P, 40, 3)
    poses = base.copy()
    poses[..., 0] -= np.sin(base[..., 2]) * offset[:, None]
    poses[..., 1] += np.cos(base[..., 2]) * offset[:, None]
    return poses, combos


def pdm_closed(
    inputs: SceneInputs, geometry: SceneGeometry | None = None, cfg: PDMClosedConfig = PDMClosedConfig()
) -> np.ndarray:
    """The PDM-Closed plan: (8, 3) rear-axle-frame poses, 0.5 s apart."""
    geo = geometry if geometry is not None else SceneGeometry.build(inputs)
    poses, _ = idm_proposals(inputs, geo, cfg)
    origin = inputs.ego.to_array()[:3]
    local = global_to_local(poses, origin)  # (P, 40, 3) at 0.1 s
    refs = np.stack([reference_states(p, SIM_DT_S, inputs.ego, inputs.time_us) for p in local])
    states = simulate(refs, inputs.ego, inputs.vehicle, simulation=inputs.simulation)
    sub = score_states(states, geo, "v1", None)
    mult = sub["nc"] * sub["dac"] * sub["ddc"]
    ep = normalize_progress(sub["progress_m"], mult, "v1")
    score = mult * (5.0 * ep + 5.0 * sub["ttc"] + 2.0 * sub["c"]) / 12.0
    best = int(np.argmax(score))
    stride = int(round(cfg.plan_interval_s / SIM_DT_S))
    return local[best, stride - 1 :: stride][: cfg.plan_steps].copy()


def constant_velocity(inputs: SceneInputs, steps: int = 8, interval_s: float = 0.5) -> np.ndarray:
    """Straight ahead at the current speed: (steps, 3) rear-axle-frame poses."""
    speed = float(np.hypot(inputs.ego.vx, inputs.ego.vy))
    t = interval_s * np.arange(1, steps + 1)
    return np.stack([speed * t, np.zeros(steps), np.zeros(steps)], axis=1)
