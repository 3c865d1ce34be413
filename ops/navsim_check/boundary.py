"""Crafted boundary scenes: DAC and DDC decided by the last bit of the footprint arithmetic.

Each scene puts a map-polygon edge exactly through one footprint point as NAVSIM computes
it (`state_array_to_coords_array`: centre = rear axle + 1.461 (cos h, sin h), corners by
`translate_lon_and_lat`), on a rotated ego, and checks that a naive computation of the
same point lies one ulp or so off it, on the other side of the edge:

- `boundary_dac_*`: a standing ego; the edge of its only roadblock passes through one
  corner. Naive: the corner as centre + R(h) (lon, lat) (a rotation matrix).
- `boundary_ddc_*`: an ego at 8 m/s; the end edge of its only (on-route) lane passes
  through the centre at step 38, so steps 38..40 (2.4 m) or 39..40 (1.6 m) are in
  oncoming traffic: DDC 0.5 or 1. Naive: the centre with rear_axle_to_center =
  (front - rear) / 2 = 1.4610000000000003.

`out`: the edge through NAVSIM's point (on the boundary, so outside, as `within`), the naive
point strictly inside; `in`: the edge through the naive point, NAVSIM's strictly inside. The
two are one ulp apart and NAVSIM's result differs between them; the naive arithmetic would
give the opposite result in each. Placements are searched from a fixed seed and checked
with exact rational arithmetic (collinearity) and shapely (which side).

Run with each NAVSIM checkout (the scenes must come out the same); each run adds its
version's scores (NAVSIM's `PDMScorer`, run unmodified on the scene simulated by its
`PDMSimulator`, the plan scored with itself as PDM-Closed, no human filter) to
tests/pdm/data/boundary_*.json:

    PYTHONPATH=.:/tmp/ref/navsim_v11:/tmp/ref/nuplan:/tmp/ref/deps \\
        python -m ops.navsim_check.boundary --version v1
    PYTHONPATH=.:/tmp/ref/navsim:/tmp/ref/nuplan:/tmp/ref/deps \\
        python -m ops.navsim_check.boundary --version v2
"""

from __future__ import annotations

import argparse
import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
import shapely

from ops.navsim_check import navsim_side
from ops.navsim_check.pdm_closed import STEPS, scene_inputs

DATA = Path(__file__).resolve().parents[2] / "tests" / "pdm" / "data"
SEED = 22
TIMESTAMP_US = 1_600_000_123_450_000
HALF_LENGTH, HALF_WIDTH = 5.176 / 2.0, 2.297 / 2.0
NAIVE_REAR_AXLE_TO_CENTER = (4.049 - 1.127) / 2.0  # 1.4610000000000003
CORNERS = (
    (HALF_LENGTH, HALF_WIDTH),
    (-HALF_LENGTH, HALF_WIDTH),
    (-HALF_LENGTH, -HALF_WIDTH),
    (HALF_LENGTH, -HALF_WIDTH),
)
DDC_STEP, DDC_SPEED = 38, 8.0


# ----------------------------------------------------------------------------- NAVSIM


def _trajectory(world: dict, plan: np.ndarray):
    """NAVSIM's tracker reference of an (8, 3) plan, as `pdm_score` makes it."""
    from navsim.common.dataclasses import Trajectory
    from navsim.evaluate.pdm_score import get_trajectory_as_array, transform_trajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    ego = navsim_side._ego(world)
    traj = transform_trajectory(Trajectory(plan, TrajectorySampling(num_poses=8, interval_length=0.5)), ego)
    return get_trajectory_as_array(traj, TrajectorySampling(num_poses=40, interval_length=0.1), ego.time_point)


def simulate(world: dict, plan: np.ndarray) -> np.ndarray:
    """NAVSIM's simulated states (41, 11) of the plan (the world's `ego` and `timestamp_us`)."""
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    sim = PDMSimulator(TrajectorySampling(num_poses=40, interval_length=0.1))
    return sim.simulate_proposals(_trajectory(world, plan)[None], navsim_side._ego(world))[0]


def coords(states: np.ndarray) -> np.ndarray:
    """NAVSIM's footprint points (T, 5, 2) of (T, 11) states: FL, RL, RR, FR, centre."""
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_array_representation import (
        state_array_to_coords_array,
    )
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters

    return state_array_to_coords_array(states[None], get_pacifica_parameters())[0]


def _planner_context(world: dict):
    """NAVSIM's PDM-Closed initialised and run once on the world (unmodified): the drivable
    map, route lanes and centreline its metric cache would hold."""
    from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer
    from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput
    from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration

    ego = navsim_side._ego(world)
    planner = navsim_side._planner()
    planner.initialize(
        PlannerInitialization(
            route_roadblock_ids=list(world["route"]), mission_goal=None, map_api=navsim_side.StandInMap(world)
        )
    )
    history = SimulationHistoryBuffer.initialize_from_list(
        buffer_size=1, ego_states=[ego], observations=[navsim_side._detections(world, 0)]
    )
    planner.compute_planner_trajectory(
        PlannerInput(
            iteration=SimulationIteration(index=0, time_point=ego.time_point),
            history=history,
            traffic_light_data=navsim_side._lights(world, 0),
        )
    )
    return planner


def navsim_scores(world: dict, plan: np.ndarray, version: str) -> tuple[dict, dict]:
    """NAVSIM's sub-scores of the plan (scored with itself as PDM-Closed) and the metric
    cache's map data (for our SceneInputs)."""
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums import MultiMetricIndex as M
    from navsim.planning.simulation.planner.pdm_planner.utils.pdm_enums import WeightedMetricIndex as W
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    planner = _planner_context(world)
    drivable = planner._drivable_area_map
    nav = dict(
        route_lane_ids=list(planner._route_lane_dict.keys()),
        drivable_tokens=list(drivable.tokens),
        drivable_types=[t.name for t in drivable.map_types],
        centerline=np.array([[s.x, s.y, s.heading] for s in planner._centerline.discrete_path]),
    )
    v2 = version == "v2"
    states = simulate(world, plan)
    obs = navsim_side._logged_observation(world, planner._route_lane_dict, STEPS[version], v2)
    scorer = PDMScorer(TrajectorySampling(num_poses=40, interval_length=0.1))
    args = (np.stack([states, states]), obs, planner._centerline, nav["route_lane_ids"], drivable)
    out = scorer.score_proposals(*args, None, None, None) if v2 else scorer.score_proposals(*args)
    mm, wm = scorer._multi_metrics[:, 1], scorer._weighted_metrics[:, 1]
    row = dict(nc=mm[M.NO_COLLISION], dac=mm[M.DRIVABLE_AREA], ep=wm[W.PROGRESS], ttc=wm[W.TTC])
    if v2:  # HEAD: DDC multiplies; v1.1: a weighted metric of weight 0
        row.update(ddc=mm[M.DRIVING_DIRECTION], tlc=mm[M.TRAFFIC_LIGHT_COMPLIANCE])
        row.update(lk=wm[W.LANE_KEEPING], hc=wm[W.HISTORY_COMFORT], epdms=float(out[1]["pdm_score"].iloc[0]))
    else:
        row.update(ddc=wm[W.DRIVING_DIRECTION], c=wm[W.COMFORTABLE], pdms=float(np.asarray(out)[1]))
    return {k: float(v) for k, v in row.items()}, nav


# ----------------------------------------------------------------------------- geometry


def naive_corner(center: np.ndarray, heading: float, k: int) -> np.ndarray:
    """Corner k as centre + R(h) (lon, lat): the rotation-matrix arithmetic."""
    lon, lat = CORNERS[k]
    c, s = np.cos(heading), np.sin(heading)
    return np.array([center[0] + (c * lon - s * lat), center[1] + (s * lon + c * lat)])


def naive_center(rear_axle: np.ndarray, heading: float) -> np.ndarray:
    """The centre with rear_axle_to_center = (front - rear) / 2."""
    off = NAIVE_REAR_AXLE_TO_CENTER
    return np.array([rear_axle[0] + off * np.cos(heading), rear_axle[1] + off * np.sin(heading)])


def _q(v: float, step: float = 1 / 1024) -> float:
    """Round to a multiple of `step` (a power of two): exactly representable offsets."""
    return float(np.round(v / step) * step)


def _exact_edge(p: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Endpoints p + u, p - u of an edge through p, if both are exact (so p lies on it)."""
    a, b = p + u, p - u
    for end, sign in ((a, 1), (b, -1)):
        for i in range(2):
            if Fraction(float(end[i])) != Fraction(float(p[i])) + sign * Fraction(float(u[i])):
                return None
    return a, b


def _side(a: np.ndarray, b: np.ndarray, x: np.ndarray) -> int:
    """Exact orientation of x against the line a -> b (+1 left, -1 right, 0 on it)."""
    ax, ay, bx, by, xx, xy = (Fraction(float(v)) for v in (*a, *b, *x))
    cross = (bx - ax) * (xy - ay) - (by - ay) * (xx - ax)
    return (cross > 0) - (cross < 0)


def edge_polygon(p: np.ndarray, normal: np.ndarray, half_edge: float, back: np.ndarray) -> np.ndarray | None:
    """A quadrilateral with an exact edge through p (perpendicular to `normal`), its other
    two vertices `back` from the edge's ends."""
    u = np.array([_q(-normal[1] * half_edge), _q(normal[0] * half_edge)])
    ends = _exact_edge(p, u)
    if ends is None:
        return None
    a, b = ends
    back = np.array([_q(back[0]), _q(back[1])])
    return np.array([b, a, a + back, b + back])


def _placements(on: np.ndarray, off: np.ndarray, normals, inside_pts, outside_pts, half_edge, back=None):
    """The first polygon with an exact edge through `on` that holds `off` and every point of
    `inside_pts` strictly inside and every one of `outside_pts` outside."""
    for n in normals:
        poly = edge_polygon(on, n, half_edge, 12.0 * n if back is None else back)
        if poly is None or _side(poly[0], poly[1], on) != 0:
            continue
        g = shapely.Polygon(poly)
        if shapely.contains_xy(g, *on) or not shapely.contains_xy(g, *off):
            continue
        if all(shapely.contains_xy(g, *x) for x in inside_pts) and not any(
            shapely.contains_xy(g, *x) for x in outside_pts
        ):
            return poly
    return None


# ----------------------------------------------------------------------------- worlds


def _world(ego: dict, lane_poly, centerline, block_poly) -> dict:
    lane = dict(
        id="1000",
        name="B0L0",
        kind="lane",
        block="B0",
        centerline=np.asarray(centerline, float),
        polygon=np.asarray(lane_poly, float),
        speed_limit=15.0,
        succ=[],
        pred=[],
    )
    block = dict(id="B0", kind="roadblock", polygon=np.asarray(block_poly, float), lanes=["1000"], inc=[], out=[])
    return dict(
        seed=SEED,
        lanes={"1000": lane},
        blocks={"B0": block},
        intersections={},
        route=["B0"],
        ego=ego,
        red=[[] for _ in range(51)],
        agents=[],
        timestamp_us=TIMESTAMP_US,
    )


def _rect(center: np.ndarray, h: float, back: float, front: float, half_w: float) -> np.ndarray:
    f, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
    pts = [center + front * f + half_w * left, center - back * f + half_w * left]
    pts += [center - back * f - half_w * left, center + front * f - half_w * left]
    return np.round(np.array(pts), 3)


def _normals(e1: np.ndarray, e2: np.ndarray, angles=(20, 35, 50, 65, 80)) -> list:
    return [np.cos(np.radians(a)) * e1 + np.sin(np.radians(a)) * e2 for a in angles]


def dac_scenes(rng: np.random.Generator, tries: int = 5000) -> dict:
    """A standing ego at an odd heading; the roadblock's edge through one corner."""
    zero = np.zeros((8, 3))
    for _ in range(tries):
        x, y = rng.uniform(-60, 60, 2)
        h = float(rng.choice([np.pi / 2, -np.pi / 2, 0.0, np.pi])) + rng.uniform(-0.3, 0.3)
        x, y, h = float(x), float(y), float(h)
        ego = dict(x=x, y=y, h=h, vx=0.0, ax=0.0)
        state = np.zeros((1, 11))
        state[0, :3] = x, y, h
        pts = coords(state)[0]
        f, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
        for k in range(4):
            p, q = pts[k], naive_corner(pts[4], h, k)
            if (p == q).all():
                continue
            lon, lat = CORNERS[k]
            normals = _normals(-np.sign(lon) * f, -np.sign(lat) * left)
            others = [pts[j] for j in range(4) if j != k]
            out = _placements(p, q, normals, others, [], 10.0)
            inn = _placements(q, p, normals, others, [], 10.0)
            if out is None or inn is None:
                continue
            states = simulate(dict(ego=ego, timestamp_us=TIMESTAMP_US), zero)
            if not (coords(states) == pts).all():  # standing: every step the same footprint
                continue
            lane = _rect(pts[4], h, 30.0, 30.0, 1.75)
            line = np.round([pts[4] - 30 * f, pts[4] + 30 * f], 3)
            return {
                f"boundary_dac_{side}": dict(
                    world=_world(ego, lane, line, poly),
                    plan=zero,
                    point=dict(kind="corner", index=k, step=0, navsim=p, naive=q),
                    naive="rotation-matrix corners",
                )
                for side, poly in (("out", out), ("in", inn))
            }
    raise SystemExit("no DAC placement found")


def ddc_scenes(rng: np.random.Generator, tries: int = 2000) -> dict:
    """An ego at 8 m/s; the route lane's end edge through the centre at step DDC_STEP."""
    plan = np.stack([DDC_SPEED * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1)
    for _ in range(tries):
        x, y = rng.uniform(-60, 60, 2)
        h = float(rng.choice([np.pi / 2, -np.pi / 2, np.pi])) + rng.uniform(-0.3, 0.3)
        ego = dict(x=float(x), y=float(y), h=h, vx=DDC_SPEED, ax=0.0)
        states = simulate(dict(ego=ego, timestamp_us=TIMESTAMP_US), plan)
        m = DDC_STEP
        p = coords(states)[m, 4]
        q = naive_center(states[m, :2], float(states[m, 2]))
        if (p == q).all():
            continue
        # the naive centres of the other steps must be on the same side as NAVSIM's
        centers = coords(states)[:, 4]
        naive = np.array([naive_center(s[:2], float(s[2])) for s in states])
        f, left = np.array([np.cos(h), np.sin(h)]), np.array([-np.sin(h), np.cos(h)])
        normals = _normals(-f, left, (-50, -35, -20, -10, 10, 20, 35, 50))
        before = list(centers[:m]) + list(naive[:m])
        after = list(centers[m + 1 :]) + list(naive[m + 1 :])

        # the lane: an exact (tilted) end edge through one point, reaching 45 m back
        out = _placements(p, q, normals, before, after, 1.75, -45.0 * f)
        inn = _placements(q, p, normals, before, after, 1.75, -45.0 * f)
        if out is None or inn is None:
            continue
        c0 = centers[0]
        line = np.round([c0 - 20 * f, c0 + 60 * f], 3)
        block = _rect(c0, h, 30.0, 60.0, 6.0)
        return {
            f"boundary_ddc_{side}": dict(
                world=_world(ego, lane, line, block),
                plan=plan,
                point=dict(kind="center", index=4, step=m, navsim=p, naive=q),
                naive="rear_axle_to_center = (front - rear) / 2",
            )
            for side, lane in (("out", out), ("in", inn))
        }
    raise SystemExit("no DDC placement found")


def _jsonable(x):
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    return x


def write(version: str, out_dir: Path = DATA) -> None:
    rng = np.random.default_rng(SEED)
    cases = {**dac_scenes(rng), **ddc_scenes(rng)}
    for name, case in cases.items():
        world, plan = case["world"], case["plan"]
        scores, nav = navsim_scores(world, plan, version)
        arrays, header = scene_inputs(world, nav, STEPS[version]).to_arrays()
        arrays = {k: np.asarray(a) for k, a in arrays.items()}  # shapes kept: some are empty
        packed = {k: dict(dtype=str(a.dtype), shape=list(a.shape), data=a.ravel().tolist()) for k, a in arrays.items()}
        scene = {"arrays": packed, "header": header}
        path = out_dir / f"{name}.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        entry = dict(
            plan=plan.tolist(),
            point=_jsonable(case["point"]),
            naive=case["naive"],
            navsim=dict(old.get("navsim", {})),
            scenes=dict(old.get("scenes", {})),
        )
        if old and (old["plan"] != entry["plan"] or old["point"] != entry["point"]):
            raise SystemExit(f"{path}: this run's scene differs from the stored one")
        entry["scenes"][version] = _jsonable(scene)
        entry["navsim"][version] = scores
        entry["navsim"] = dict(sorted(entry["navsim"].items()))
        entry["scenes"] = dict(sorted(entry["scenes"].items()))
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps(entry, separators=(",", ":")) + "\n")
        os.replace(tmp, path)
        print(f"{name} ({version}): {scores}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--version", choices=sorted(STEPS), default="v2", help="the NAVSIM on the path")
    parser.add_argument("--out", type=Path, default=DATA)
    args = parser.parse_args()
    if navsim_side.navsim_version() != args.version:
        raise SystemExit(f"the NAVSIM on the path is {navsim_side.navsim_version()}, not {args.version}")
    write(args.version, args.out)


if __name__ == "__main__":
    main()
