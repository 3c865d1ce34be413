"""Reference planners: PDM-Closed (normalises ego progress) and constant velocity.

PDM-Closed is NAVSIM's, as its metric-cache processor runs it (`PDMClosedPlanner` with
`pdm_generator`, `batch_idm_policy`, `pdm_observation`, `abstract_pdm_closed_planner`):

1. **Forecast** (drive/pdm/forecast.py): the objects detected at t0, moved on at constant
   velocity along their heading, at 0.2 s resolution; the red on-route lights at t0.
2. **Paths**: the route centreline (drive/pdm/route_path.py) and copies of it 1 m to the
   right and 1 m to the left, in that order; 5 IDM policies each, target speeds 0.2 ..
   1.0 x the speed limit of the starting lane (15 m/s when unknown): proposal
   `5 * path + policy`.
3. **IDM** (accel 1.5, decel 3.0 m/s^2, minimum gap 1 m, headway 1.5 s, exponent 10), one
   explicit Euler step of 0.1 s at a time (progress with the old speed, speed
   unclamped). The lead is searched every second step (0.2, 0.4, ... s; the odd steps
   repeat the last one, the first step reads the all-zero row: a stopped lead at arc
   length 0, i.e. the minimum gap, so every proposal brakes at 3 m/s^2 for 0.1 s) among
   the forecast boxes and red connectors meeting the path's corridor (the path ahead over
   the top target speed x 5 s, buffered by half the ego's width, square caps) whose
   centroid lies ahead along the path: the nearest by footprint-polygon distance, its
   speed projected on the ego's heading (0 for static objects and red lights); with none,
   a stopped lead at the end of the path (half the ego's length behind it). The lead
   vector is one buffer per path and step, overwritten field by field proposal after
   proposal, so a field a proposal does not set keeps the previous proposal's value.
4. Each proposal's 41 poses (t0: the ego projected onto its path) are simulated as they
   are (drive/pdm/simulate.py) and scored against the forecast with the rules of the
   version (`v1`: NAVSIM v1.1, NC DAC (5 EP + 5 TTC + 2 C)/12; `v2`: NAVSIM HEAD,
   NC DAC DDC TLC (5 EP + 5 TTC + 2 LK + 2 HC)/14, HC 1 without a past); the first best
   wins.
5. The winner is driven on to 5 s and sampled at NAVSIM's microsecond time points every
   0.1 s over 0..4 s: the 41 poses the scorer's tracker follows (`reference`); the plan
   is their 0.5 .. 4.0 s rows in the rear-axle frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import shapely
from scipy.interpolate import interp1d

from drive.pdm.combine import check_version, normalize_progress
from drive.pdm.forecast import Forecast, ego_footprint, forecast
from drive.pdm.geometry import global_to_local, principal_value
from drive.pdm.inputs import N_STATE, SIM_DT_S, SIM_STEPS, SceneInputs
from drive.pdm.rollouts import score_rows
from drive.pdm.route_path import RoutePath, normalize_angle, vertex_headings
from drive.pdm.scene_geometry import SceneGeometry
from drive.pdm.simulate import simulate


@dataclass(frozen=True)
class PDMClosedConfig:
    """NAVSIM's metric-cache settings (metric_cache_processor.py)."""

    speed_fractions: tuple[float, ...] = (0.2, 0.4, 0.6, 0.8, 1.0)
    lateral_offsets: tuple[float, ...] = (-1.0, 1.0)  # paths after the centreline, in this order
    fallback_speed_limit: float = 15.0  # m/s when the starting lane has none
    accel_max: float = 1.5
    decel_max: float = 3.0
    min_gap: float = 1.0
    headway_s: float = 1.5
    exponent: float = 10.0  # batch_idm_policy's acceleration exponent
    proposal_steps: int = 40  # 4 s at 0.1 s
    trajectory_steps: int = 50  # the winner is driven on to 5 s
    lead_update_every: int = 2
    plan_interval_s: float = 0.5
    plan_steps: int = 8


@dataclass(frozen=True)
class PDMClosedPlan:
    reference: np.ndarray  # (41, 3) global poses at t0 + 0.1 k s: what the scorer's tracker follows
    states: np.ndarray  # (41, 11) the reference simulated: the EP normaliser's rollout
    trajectory: np.ndarray  # (8, 3) rear-axle-frame plan at 0.5 .. 4.0 s
    best: int  # winning proposal (5 * path + policy)
    scores: np.ndarray  # (P,) proposal scores
    proposals: np.ndarray  # (P, 41, 3) global proposal poses
    simulated: np.ndarray  # (P, 41, 11) their simulated states
    speed_limit: float | None  # of the starting lane (None: unknown)
    starting_lane: str | None


# ------------------------------------------------------------------------ the start


def starting_lane(inputs: SceneInputs) -> tuple[str | None, float | None]:
    """NAVSIM's starting lane (`_get_starting_lane`) and its speed limit (None: unknown).

    The on-route lanes and connectors whose polygon meets the rear axle, the one whose
    nearest centreline vertex heads most like the ego; else the first on-route lane
    holding the ego's centre, else the one nearest the ego's footprint.
    """
    m = inputs.map
    table = {}
    for group in (m.lanes, m.lane_connectors):
        for lid, poly, cl, lim in zip(group.ids, group.polygons, group.centerlines, group.speed_limits_mps):
            table[lid] = (poly, cl, lim)
    route = [lid for lid in dict.fromkeys(inputs.route.lane_ids) if lid in table]
    if not route:
        return None, None
    ego = inputs.ego
    rear = shapely.Point(ego.x, ego.y)
    xy = np.array([ego.x, ego.y])
    chosen, errors = [], []
    for lid in route:
        poly, cl, _ = table[lid]
        if not shapely.Polygon(poly).intersects(rear):
            continue
        d = ((xy[None] - cl) ** 2).sum(axis=-1) ** 0.5
        err = np.abs(normalize_angle(vertex_headings(cl)[int(np.argmin(d))] - ego.heading))
        chosen.append(lid)
        errors.append(err)
    if chosen:
        best = chosen[int(np.argmin(np.abs(errors)))]
    else:
        center, corners = ego_footprint(np.array([ego.x, ego.y, ego.heading]), inputs.vehicle)
        foot = shapely.Polygon(corners)
        best, closest = None, np.inf
        for lid in route:
            poly = shapely.Polygon(table[lid][0])
            if poly.contains(shapely.Point(center[0], center[1])):
                best = lid
                break
            d = poly.distance(foot)
            if d < closest:
                best, closest = lid, d
    lim = float(table[best][2])
    return best, (lim if np.isfinite(lim) else None)


def _paths(inputs: SceneInputs, cfg: PDMClosedConfig) -> list[RoutePath]:
    center = RoutePath.from_centerline(inputs.route.centerline)
    return [center] + [center.offset(d) for d in cfg.lateral_offsets]


# ---------------------------------------------------------------------- proposals


class _Generator:
    """NAVSIM's PDMGenerator: IDM along each path, the lead searched in the forecast."""

    def __init__(
        self, inputs: SceneInputs, fc: Forecast, paths: list[RoutePath], limit: float | None, cfg: PDMClosedConfig
    ) -> None:
        self.inputs, self.fc, self.paths, self.cfg = inputs, fc, paths, cfg
        n_long = len(cfg.speed_fractions)
        self.n_long = n_long
        n = len(paths) * n_long
        fractions = np.array(cfg.speed_fractions, dtype=np.float64)
        self.target = fractions * (cfg.fallback_speed_limit if limit is None else limit)
        self.max_target = float(np.max(self.target))
        horizon = cfg.trajectory_steps + 1
        self.poses = np.zeros((n, horizon, 3))
        self.idm = np.zeros((n, horizon, 2))  # progress, speed
        self.lead = np.zeros((n, horizon, 3))  # progress, speed, rear length
        self.corridors: dict[int, shapely.Geometry] = {}
        veh = inputs.vehicle
        self.length = veh.rear_axle_to_front + veh.rear_axle_to_rear

    def path_of(self, proposal: int) -> int:
        return proposal // self.n_long

    def run(self) -> np.ndarray:
        for lat, path in enumerate(self.paths):
            batch = list(range(lat * self.n_long, (lat + 1) * self.n_long))
            ego_progress = float(path.project(np.array([self.inputs.ego.x, self.inputs.ego.y])))
            self.idm[batch, 0, 0] = ego_progress
            self.idm[batch, 0, 1] = self.inputs.ego.vx
            self.poses[batch, 0] = path.interpolate(np.array([ego_progress]))[0]
            for t in range(1, self.cfg.proposal_steps + 1):
                self.step(batch, t)
        return self.poses

    def extend(self, best: int) -> None:
        for t in range(self.cfg.proposal_steps + 1, self.cfg.trajectory_steps + 1):
            self.step([best], t)

    def step(self, batch: list[int], t: int) -> None:
        self._leads(batch, t)
        self._idm(batch, t)
        path = self.paths[self.path_of(batch[0])]
        self.poses[batch, t] = path.interpolate(self.idm[batch, t, 0])

    def _corridor(self, proposal: int) -> shapely.Geometry:
        lat = self.path_of(proposal)
        if lat not in self.corridors:
            start = float(self.idm[proposal, 0, 0])
            end = start + abs(self.max_target) * self.cfg.trajectory_steps * SIM_DT_S
            ahead = self.paths[lat].substring(start, end)
            self.corridors[lat] = ahead.buffer(self.inputs.vehicle.width / 2, cap_style="square")
        return self.corridors[lat]

    def _leads(self, batch: list[int], t: int) -> None:
        if t % self.cfg.lead_update_every != 0:
            self.lead[batch, t] = self.lead[batch, t - 1]
            return
        path = self.paths[self.path_of(batch[0])]
        tokens, geoms, tree = self.fc.occupancy(t)
        hits = tree.query(self._corridor(batch[0]), predicate="intersects")
        found = [int(i) for i in hits if not (isinstance(tokens[i], tuple) and tokens[i][1] in self.fc.ignored_red)]
        found = np.array(found, dtype=np.int64)
        progress = shapely.line_locate_point(path.line, shapely.centroid(geoms[found]))
        lead = np.zeros(3)  # one buffer for the whole batch, as NAVSIM's
        footprints = None
        for row, p in enumerate(batch):
            current = self.idm[p, t - 1, 0]
            ahead = found[progress > current]
            if len(ahead):
                if footprints is None:
                    footprints = ego_footprint(self.poses[batch, t - 1], self.inputs.vehicle)[1]
                distances = shapely.distance(shapely.Polygon(footprints[row]), geoms[ahead])
                k = int(np.argmin(distances))
                lead[0] = current + float(distances[k])
                token = tokens[ahead[k]]
                if not isinstance(token, tuple):  # not a red light
                    lead[1] = self._lead_speed(self.poses[p, t - 1, 2], token)
            else:
                lead[0] = path.length
                lead[2] = self.length / 2
            self.lead[p, t] = lead

    def _lead_speed(self, ego_heading: float, j: int) -> float:
        """The object's speed projected on the ego's heading (0 for static objects)."""
        if not self.fc.is_agent[j]:
            return 0.0
        relative = normalize_angle(self.fc.headings[j] - ego_heading)
        return float(np.cos(relative) * self.fc.speeds[j])

    def _idm(self, batch: list[int], t: int) -> None:
        cfg = self.cfg
        long = [p % self.n_long for p in batch]
        x, v = self.idm[batch, t - 1, 0], self.idm[batch, t - 1, 1]
        x_lead, v_lead, rear = self.lead[batch, t, 0], self.lead[batch, t, 1], self.lead[batch, t, 2]
        target = self.target[long]
        gap, headway, a_max, d_max = cfg.min_gap, cfg.headway_s, cfg.accel_max, cfg.decel_max
        s_star = gap + v * headway + (v * (v - v_lead)) / (2 * np.sqrt(a_max * d_max))
        s_alpha = np.maximum(x_lead - x - rear, gap)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            accel = a_max * (1 - (v / target) ** cfg.exponent - (s_star / s_alpha) ** 2)
        accel = np.clip(accel, -d_max, a_max)
        self.idm[batch, t, 0] = x + SIM_DT_S * v
        self.idm[batch, t, 1] = v + SIM_DT_S * accel


# ------------------------------------------------------------------------ scoring


def proposal_scores(sub: dict[str, np.ndarray], version: str) -> np.ndarray:
    """NAVSIM's proposal scores from `score_rows` sub-metrics, in its float order.

    v1 (v1.1's PDMScorer): NC DAC ((5 EP + 5 TTC) + 2 C + 0 DDC) / 12, EP raw x m / max.
    v2 (HEAD's `_aggregate_pdm_scores`): NC DAC TLC DDC ((5 EP + 5 TTC) + 2 LK + 2 HC) / 14,
    EP clip(raw / max); two-frame comfort left out.
    """
    if check_version(version) == "v1":
        mult = sub["nc"] * sub["dac"]
        ep = normalize_progress(sub["progress_m"], mult, "v1")
        weighted = 5.0 * ep + 5.0 * sub["ttc"]
        weighted = weighted + 2.0 * sub["c"]
        weighted = weighted + 0.0 * sub["ddc"]
        return mult * (weighted / 12.0)
    mult = sub["nc"] * sub["dac"] * sub["tlc"] * sub["ddc"]
    ep = normalize_progress(sub["progress_m"], mult, "v2")
    weighted = 5.0 * ep + 5.0 * sub["ttc"]
    weighted = weighted + 2.0 * sub["lk"]
    weighted = weighted + 2.0 * sub["hc"]
    return mult * (weighted / 14.0)


def _sub_metrics(states: np.ndarray, scene: SceneInputs, versions: tuple[str, ...]) -> dict[str, dict]:
    """The proposals' sub-metrics per version, scored together in the forecast scene,
    without a past."""
    return score_rows(states, SceneGeometry.build(scene), versions, None)


# -------------------------------------------------------------------- the reference


def sample_reference(poses: np.ndarray, t0_us: int, steps: int = SIM_STEPS) -> np.ndarray:
    """(N, 3) global poses stamped t0 + 0.1 s k (microseconds) -> (steps, 3) at NAVSIM's
    query times `int((k * 0.1 + t0_s) * 1e6)`, clipped to the span (get_trajectory_as_array:
    x, y linear, the unwrapped heading linear then wrapped)."""
    knots = [t0_us + k * int(SIM_DT_S * 1e6) for k in range(len(poses))]
    t0_s = t0_us * 1e-6
    query_s = np.arange(0.0, (steps - 1) * SIM_DT_S + SIM_DT_S, SIM_DT_S)[:steps] + t0_s
    query = np.clip([int(t * 1e6) for t in query_s.tolist()], knots[0], knots[-1])
    out = np.empty((steps, 3))
    out[:, :2] = interp1d(knots, poses[:, :2], axis=0)(query)
    out[:, 2] = principal_value(interp1d(knots, np.unwrap(poses[:, 2], axis=0), axis=0)(query))
    return out


def reference_rows(poses: np.ndarray) -> np.ndarray:
    """(..., T, 3) poses -> (..., T, 11) reference states (dynamics 0: the tracker reads poses)."""
    out = np.zeros(poses.shape[:-1] + (N_STATE,))
    out[..., :3] = poses
    return out


# --------------------------------------------------------------------- the planner


def plan_pdm_closed(
    inputs: SceneInputs,
    version: str = "v2",
    geometry: SceneGeometry | None = None,
    cfg: PDMClosedConfig = PDMClosedConfig(),
    **hooks,
) -> PDMClosedPlan:
    """NAVSIM's PDM-Closed with the proposal-scoring rules of `version` ("v1": NAVSIM
    v1.1's, "v2": HEAD's). geometry: unused (proposals are scored in the forecast, not in
    the logged future); accepted for callers that pass the scene's."""
    return plan_pdm_closed_versions(inputs, (version,), cfg, **hooks)[version]


def plan_pdm_closed_versions(
    inputs: SceneInputs,
    versions: tuple[str, ...] = ("v1", "v2"),
    cfg: PDMClosedConfig = PDMClosedConfig(),
    *,
    simulator: Callable[..., np.ndarray] = simulate,
    sub_metrics: Callable[[np.ndarray, SceneInputs, tuple[str, ...]], dict[str, dict]] = _sub_metrics,
) -> dict[str, PDMClosedPlan]:
    """PDM-Closed for each version: the forecast, proposals and their simulation are the
    same for all, only the scoring rules differ. simulator, sub_metrics: how proposals
    are simulated (as drive.pdm.simulate.simulate) and scored in the forecast scene
    (`_sub_metrics`); tests/pdm/old_scorer.py passes its own."""
    for v in versions:
        check_version(v)
    fc = forecast(inputs)
    lane, limit = starting_lane(inputs)
    gen = _Generator(inputs, fc, _paths(inputs, cfg), limit, cfg)
    poses = gen.run()
    n = cfg.proposal_steps + 1
    proposals = poses[:, :n].copy()
    sim = dict(simulation=inputs.simulation)
    states = simulator(reference_rows(proposals), inputs.ego, inputs.vehicle, **sim)
    subs = sub_metrics(states, fc.inputs, tuple(versions))
    stride = int(round(cfg.plan_interval_s / SIM_DT_S))
    done: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    out = {}
    for v in versions:
        scores = proposal_scores(subs[v], v)
        best = int(np.argmax(scores))
        if best not in done:
            gen.extend(best)
            reference = sample_reference(gen.poses[best], inputs.time_us)
            done[best] = (reference, simulator(reference_rows(reference)[None], inputs.ego, inputs.vehicle, **sim)[0])
        reference, ref_states = done[best]
        out[v] = PDMClosedPlan(
            reference=reference,
            states=ref_states,
            trajectory=global_to_local(reference[stride::stride][: cfg.plan_steps], inputs.ego.to_array()[:3]),
            best=best,
            scores=scores,
            proposals=proposals,
            simulated=states,
            speed_limit=limit,
            starting_lane=lane,
        )
    return out


def pdm_closed(
    inputs: SceneInputs,
    geometry: SceneGeometry | None = None,
    cfg: PDMClosedConfig = PDMClosedConfig(),
    version: str = "v2",
) -> np.ndarray:
    """The PDM-Closed plan: (8, 3) rear-axle-frame poses, 0.5 s apart."""
    return plan_pdm_closed(inputs, version, geometry, cfg).trajectory


def constant_velocity(inputs: SceneInputs, steps: int = 8, interval_s: float = 0.5) -> np.ndarray:
    """Straight ahead at the current speed: (steps, 3) rear-axle-frame poses."""
    speed = float(np.hypot(inputs.ego.vx, inputs.ego.vy))
    t = interval_s * np.arange(1, steps + 1)
    return np.stack([speed * t, np.zeros(steps), np.zeros(steps)], axis=1)
