"""The scorer as it was before its batched fast path, kept here as the oracle that path
must match bit for bit.

Every `score_scene` call here re-simulates PDM-Closed's plan (and, for v2, the human's
and the previous frame's plan); the tracker and the bicycle step as batched numpy calls
(`BatchLQRTracker.command`, `motion.propagate`); footprint points and boxes are tested
against the map and the agents by STRtree queries with a predicate (what changed is
copied here; the unchanged metrics are shared). The fast path (drive/pdm/scorer.py)
must give bit-identical scores: tests/pdm/test_exactness.py compares the two, and
ops/bench/bench_scorer.py times them paired. Only those two import this module.
"""

from __future__ import annotations

import numpy as np
import shapely

from base.errors import UserError
from drive.pdm.closed import PDMClosedConfig, plan_pdm_closed
from drive.pdm.combine import check_version
from drive.pdm.combine import human_filter as apply_human_filter
from drive.pdm.comfort import comfort_v1, extended_comfort, history_comfort
from drive.pdm.geometry import CENTER, FRONT_LEFT, FRONT_RIGHT, ego_points, polygons_from_points
from drive.pdm.inputs import SIM_STEPS, EgoHistory, EgoState, SceneInputs, VehicleParams
from drive.pdm.metrics import (
    EgoAreas,
    MetricConfig,
    _relative_angle,
    drivable_area_compliance,
    driving_direction_compliance,
    lane_keeping,
    raw_progress,
    traffic_light_compliance,
)
from drive.pdm.motion import BicycleConfig, propagate
from drive.pdm.rollouts import normalized_scores
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.scorer import ordered_row
from drive.pdm.simulate import BICYCLE_STEP_S, tracker_config
from drive.pdm.tracker import BatchLQRTracker, TrackerConfig
from drive.pdm.trajectory import reference_states


class StepwiseGeometry(SceneGeometry):
    """SceneGeometry answering its queries with STRtree predicates (no prepared polygons)."""

    @classmethod
    def of(cls, inputs: SceneInputs) -> StepwiseGeometry:
        geo = SceneGeometry.build(inputs, prepared=False)
        out = cls(**{f: getattr(geo, f) for f in geo.__dataclass_fields__})
        flat = out.agent_flat
        out.agent_tree = shapely.STRtree(out.agent_polygons[flat[:, 0], flat[:, 1]])
        return out

    def points_in_map(self, points: np.ndarray) -> np.ndarray:
        flat = points.reshape(-1, 2)
        hit = np.zeros((len(flat), len(self.map_polygons)), dtype=bool)
        if len(self.map_polygons) and len(flat):
            pairs = self.map_tree.query(shapely.points(flat), predicate="within")
            hit[pairs[0], pairs[1]] = True
        return hit.reshape(points.shape[:-1] + (len(self.map_polygons),))

    def agent_hits(self, polygons: np.ndarray, steps: np.ndarray) -> np.ndarray:
        if len(self.agent_flat) == 0 or len(polygons) == 0:
            return np.zeros((0, 2), dtype=np.int64)
        q, e = self.agent_tree.query(polygons, predicate="intersects")
        same = self.agent_flat[e, 1] == steps[q]
        return np.stack([q[same], self.agent_flat[e[same], 0]], axis=1)


def simulate(
    reference: np.ndarray,
    ego: EgoState,
    vehicle: VehicleParams,
    tracker: TrackerConfig | None = None,
    bicycle: BicycleConfig = BicycleConfig(),
    *,
    simulation: str = "navsim",
) -> np.ndarray:
    """reference (B, T, 11) -> (B, T, 11): one batched numpy step after the other."""
    reference = np.asarray(reference, dtype=np.float64)
    b, t, _ = reference.shape
    lqr = BatchLQRTracker(reference, vehicle.wheelbase, tracker or tracker_config(simulation))
    out = np.empty_like(reference)
    out[:, 0] = ego.to_array()
    for step in range(1, t):
        accel, steer_rate = lqr.command(step - 1, out[:, step - 1])
        out[:, step] = propagate(out[:, step - 1], accel, steer_rate, BICYCLE_STEP_S, vehicle.wheelbase, bicycle)
    return out


def _ego_areas(states: np.ndarray, geo: SceneGeometry) -> EgoAreas:
    pts = ego_points(states, geo.inputs.vehicle)
    inside = geo.points_in_map(pts)  # (P, T, 5, G)
    rear_axle = geo.points_in_map(states[..., :2])  # (P, T, G)
    corners = inside[:, :, :4]
    drivable_corners = corners[..., geo.is_drivable].any(-1).sum(-1)
    lane_corners = corners[..., geo.is_lane]  # (P, T, 4, L)
    lanes_touched = lane_corners.any(axis=2).sum(-1)
    one_lane_holds_all = lane_corners.all(axis=2).any(-1)
    center = inside[:, :, CENTER]
    areas = EgoAreas(
        points=pts,
        non_drivable=drivable_corners < 4,
        multiple_lanes=(lanes_touched > 1) & ~one_lane_holds_all,
        oncoming=~center[..., geo.is_route_lane].any(-1),
        in_intersection=center[..., geo.is_intersection].any(-1),
        rear_axle_in_intersection=rear_axle[..., geo.is_intersection].any(-1),
    )
    areas.__dict__["polygons"] = polygons_from_points(pts)  # made here, as before
    return areas


def _no_at_fault_collisions(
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
    polys = areas.polygons[:, :t_obs].reshape(-1)
    steps = np.tile(np.arange(t_obs), p_n)
    hits = geo.agent_hits(polys, steps)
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


def _time_to_collision(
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
    polys = shapely.polygons(corners.reshape(-1, 4, 2)[keep])
    p_f, t_f, k_f = p_idx.reshape(-1)[keep], t_idx.reshape(-1)[keep], k_idx.reshape(-1)[keep]
    hits = geo.agent_hits(polys, t_f + offsets[k_f])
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


def score_states(
    states: np.ndarray, geo: SceneGeometry, version: str, past: EgoHistory | None, cfg: MetricConfig = MetricConfig()
) -> dict[str, np.ndarray]:
    check_version(version)
    areas = _ego_areas(states, geo)
    nc = _no_at_fault_collisions(states, areas, geo, cfg)
    obs = geo.num_obs_steps if version == "v1" else min(geo.num_obs_steps, SIM_STEPS)
    out = {
        "nc": nc,
        "dac": drivable_area_compliance(areas),
        "ddc": driving_direction_compliance(areas, exclude_intersections=version == "v2", cfg=cfg),
        "progress_m": raw_progress(areas, geo),
        "ttc": _time_to_collision(states, areas, geo, obs, cfg),
    }
    if version == "v1":
        out["c"] = comfort_v1(states, cfg.dt)
    else:
        out["tlc"] = traffic_light_compliance(areas, geo)
        out["lk"] = lane_keeping(areas, geo, cfg)
        out["hc"] = history_comfort(states, past, geo.inputs.vehicle.rear_axle_to_center, cfg.dt)
    return out


def _sub_metrics(states: np.ndarray, geo: SceneGeometry, versions: tuple[str, ...]) -> dict[str, dict]:
    return {v: score_states(states, geo, v, None) for v in versions}


def pdm_closed(
    inputs: SceneInputs,
    geometry: SceneGeometry | None = None,
    cfg: PDMClosedConfig = PDMClosedConfig(),
    version: str = "v2",
) -> np.ndarray:
    """NAVSIM's PDM-Closed (drive/pdm/closed.py) with this module's simulation and
    metrics: the proposals stepped as batched numpy calls, scored with STRtree predicates."""
    return _plan(inputs, version, cfg).trajectory


def _plan(inputs: SceneInputs, version: str, cfg: PDMClosedConfig = PDMClosedConfig()):
    return plan_pdm_closed(
        inputs,
        version,
        cfg=cfg,
        simulator=simulate,
        sub_metrics=lambda states, scene, versions: _sub_metrics(states, StepwiseGeometry.of(scene), versions),
    )


def simulate_plan(inputs: SceneInputs, trajectory: np.ndarray, interval_s: float = 0.5) -> np.ndarray:
    ref = reference_states(trajectory, interval_s, inputs.ego, inputs.time_us)
    return simulate(ref[None], inputs.ego, inputs.vehicle, simulation=inputs.simulation)[0]


def score_scene(
    inputs: SceneInputs,
    trajectory: np.ndarray,
    version: str = "v1",
    *,
    interval_s: float = 0.5,
    previous: tuple[SceneInputs, np.ndarray] | None = None,
    human_filter: bool | None = None,
    geometry: SceneGeometry | None = None,
) -> dict[str, float]:
    """drive.pdm.score_scene as it was: the references re-simulated on every call."""
    check_version(version)
    geo = geometry if geometry is not None else StepwiseGeometry.of(inputs)
    # EP's normaliser: NAVSIM's PDM-Closed reference of this version (the scene's, else
    # planned here), or the scene's PDM-Closed plan simulated along with the agent's.
    ref_plan = inputs.pdm_closed_trajectory
    normaliser = (inputs.pdm_closed_reference_states or {}).get(version)
    if normaliser is None and ref_plan is None:
        normaliser = _plan(inputs, version).states
    refs = (
        []
        if normaliser is not None
        else [reference_states(ref_plan, inputs.plan_interval_s, inputs.ego, inputs.time_us)]
    )
    refs.append(reference_states(trajectory, interval_s, inputs.ego, inputs.time_us))
    if version == "v1":
        use_filter = False
    elif human_filter is None:
        use_filter = inputs.human_future is not None
    else:
        use_filter = bool(human_filter)
    if use_filter:
        if inputs.human_future is None:
            raise UserError(f"scene {inputs.token}: human filter requested but the scene has no human_future")
        refs.append(reference_states(inputs.human_future, inputs.plan_interval_s, inputs.ego, inputs.time_us))
    states = simulate(np.stack(refs), inputs.ego, inputs.vehicle, simulation=inputs.simulation)
    if normaliser is not None:
        states = np.concatenate([normaliser[None], states])

    sub = score_states(states[:2], geo, version, inputs.human_past)
    agent = normalized_scores(sub, version)[1]
    if version == "v2":
        agent["ec"] = float("nan")
        if previous is not None:
            prev_inputs, prev_plan = previous
            prev_states = simulate_plan(prev_inputs, prev_plan, interval_s)
            agent["ec"], _ = extended_comfort(states[1], prev_states, inputs.timestamp_s - prev_inputs.timestamp_s)
        if use_filter:
            human = normalized_scores(score_states(states[2:3], geo, version, None), version)[0]
            agent = apply_human_filter(agent, human)
    return ordered_row(agent, version)
