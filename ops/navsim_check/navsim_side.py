"""NAVSIM's side of the PDM-Closed check: nuPlan stand-ins built from a `scenes` world, and
NAVSIM's `PDMClosedPlanner` run unmodified on them (with its metric-cache processor's
settings), followed by what `pdm_score` does to the metric cache's trajectory for PDM-Closed's
part of EP's normaliser. Whichever NAVSIM checkout is on the path (v1.1 or `main`) is run;
`navsim_version()` says which. Every NAVSIM / nuPlan import is inside a function: CI has
neither.
"""

from __future__ import annotations

import numpy as np

AGENTS = ("vehicle", "pedestrian", "bicycle")


def navsim_version() -> str:
    """ "v2" for NAVSIM `main` (its scorer takes map parameters), "v1" for v1.1."""
    import inspect

    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer

    return "v2" if "map_parameters" in inspect.signature(PDMScorer.score_proposals).parameters else "v1"


def _headings(xy: np.ndarray) -> np.ndarray:
    d = np.diff(xy, axis=0)
    a = np.arctan2(d[:, 1], d[:, 0])
    return np.append(a, a[-1])


class _Baseline:
    def __init__(self, xy: np.ndarray):
        from nuplan.common.actor_state.state_representation import StateSE2
        from shapely.geometry import LineString

        self.linestring = LineString(xy)
        self.length = float(self.linestring.length)
        self.discrete_path = [StateSE2(float(x), float(y), float(h)) for (x, y), h in zip(xy, _headings(xy))]


class _Lane:
    def __init__(self, d: dict):
        from shapely.geometry import Polygon

        self.id = d["id"]
        self.polygon = Polygon(d["polygon"])
        self.baseline_path = _Baseline(d["centerline"])
        limit = d["speed_limit"]
        self.speed_limit_mps = None if not np.isfinite(limit) else float(limit)
        self._block = d["block"]
        self.outgoing_edges: list = []
        self.incoming_edges: list = []
        self.parent = None

    def get_roadblock_id(self):
        return self._block

    def contains_point(self, point) -> bool:
        from shapely.geometry import Point

        return bool(self.polygon.contains(Point(point.x, point.y)))


class NuPlanRoadBlock:
    """Named as nuPlan's class: NAVSIM's route code tells roadblocks from connectors by name."""

    def __init__(self, d: dict):
        from shapely.geometry import Polygon

        self.id = d["id"]
        self.polygon = Polygon(d["polygon"])
        self.interior_edges: list = []
        self.incoming_edges: list = []
        self.outgoing_edges: list = []


class NuPlanRoadBlockConnector(NuPlanRoadBlock):
    pass


class _Area:
    def __init__(self, object_id: str, ring: np.ndarray):
        from shapely.geometry import Polygon

        self.id = object_id
        self.polygon = Polygon(ring)


class StandInMap:
    """The few map-API calls PDM-Closed makes, answered from a world's lanes and roadblocks."""

    map_name = "standin"

    def __init__(self, world: dict):
        from nuplan.common.maps.maps_datatypes import SemanticMapLayer as L

        self.lanes = {k: _Lane(v) for k, v in world["lanes"].items()}
        for k, v in world["lanes"].items():
            self.lanes[k].outgoing_edges = [self.lanes[s] for s in v["succ"]]
            self.lanes[k].incoming_edges = [self.lanes[s] for s in v["pred"]]
        blocks = {}
        for k, v in world["blocks"].items():
            blocks[k] = (NuPlanRoadBlockConnector if v["kind"] == "connector" else NuPlanRoadBlock)(v)
            blocks[k].interior_edges = [self.lanes[x] for x in v["lanes"]]
        for k, v in world["blocks"].items():
            blocks[k].incoming_edges = [blocks[x] for x in v["inc"]]
            blocks[k].outgoing_edges = [blocks[x] for x in v["out"]]
        for lane in self.lanes.values():
            lane.parent = blocks[lane._block]
        kind = {k: v["kind"] for k, v in world["lanes"].items()}
        self.layers = {
            L.ROADBLOCK: {k: b for k, b in blocks.items() if type(b) is NuPlanRoadBlock},
            L.ROADBLOCK_CONNECTOR: {k: b for k, b in blocks.items() if type(b) is NuPlanRoadBlockConnector},
            L.LANE: {k: v for k, v in self.lanes.items() if kind[k] == "lane"},
            L.LANE_CONNECTOR: {k: v for k, v in self.lanes.items() if kind[k] == "connector"},
            L.INTERSECTION: {k: _Area(k, r) for k, r in world["intersections"].items()},
            L.CARPARK_AREA: {},
        }
        self._roadblocks = self.layers[L.ROADBLOCK]
        self._connectors = self.layers[L.ROADBLOCK_CONNECTOR]

    def get_available_map_objects(self):
        return list(self.layers)

    def get_map_object(self, object_id, layer):
        return self.layers[layer].get(object_id)

    def _get_roadblock(self, object_id):
        return self._roadblocks.get(object_id)

    def _get_roadblock_connector(self, object_id):
        return self._connectors.get(object_id)

    def get_proximal_map_objects(self, point, radius, layers):
        import shapely

        patch = shapely.box(point.x - radius, point.y - radius, point.x + radius, point.y + radius)
        return {layer: [o for o in self.layers[layer].values() if o.polygon.intersects(patch)] for layer in layers}

    def get_distance_to_nearest_map_object(self, point, layer):
        from shapely.geometry import Point

        objs = list(self.layers[layer].values())
        if not objs:
            return None, None
        p = Point(point.x, point.y)
        d = [o.polygon.distance(p) for o in objs]
        i = int(np.argmin(d))
        return objs[i].id, d[i]


def _ego(world: dict):
    from nuplan.common.actor_state.ego_state import EgoState
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D, TimePoint
    from nuplan.common.actor_state.vehicle_parameters import get_pacifica_parameters

    e = world["ego"]
    return EgoState.build_from_rear_axle(
        rear_axle_pose=StateSE2(e["x"], e["y"], e["h"]),
        rear_axle_velocity_2d=StateVector2D(e["vx"], 0.0),
        rear_axle_acceleration_2d=StateVector2D(e["ax"], 0.0),
        tire_steering_angle=0.0,
        time_point=TimePoint(world["timestamp_us"]),
        vehicle_parameters=get_pacifica_parameters(),
        is_in_auto_mode=True,
        angular_vel=0.0,
        angular_accel=0.0,
    )


def _detections(world: dict, step: int):
    from nuplan.common.actor_state.agent import Agent
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.scene_object import SceneObjectMetadata
    from nuplan.common.actor_state.state_representation import StateSE2, StateVector2D
    from nuplan.common.actor_state.static_object import StaticObject
    from nuplan.common.actor_state.tracked_objects import TrackedObjects
    from nuplan.common.actor_state.tracked_objects_types import TrackedObjectType
    from nuplan.planning.simulation.observation.observation_type import DetectionsTracks

    objs = []
    ts = world["timestamp_us"] + 100_000 * step
    for a in world["agents"]:
        if not a["valid"][step]:
            continue
        x, y, h = a["poses"][step]
        box = OrientedBox(StateSE2(x, y, h), a["size"][0], a["size"][1], a["size"][2])
        meta = SceneObjectMetadata(ts, a["id"], None, a["id"])
        kind = TrackedObjectType[a["category"].upper()]
        if a["category"] in AGENTS:
            vx, vy = a["vels"][step]
            objs.append(Agent(kind, box, StateVector2D(vx, vy), meta))
        else:
            objs.append(StaticObject(kind, box, meta))
    return DetectionsTracks(TrackedObjects(objs))


def _lights(world: dict, step: int) -> list:
    from nuplan.common.maps.maps_datatypes import TrafficLightStatusData, TrafficLightStatusType

    ts = world["timestamp_us"] + 100_000 * step
    return [TrafficLightStatusData(TrafficLightStatusType.RED, int(c), ts) for c in world["red"][step]]


def _planner():
    """PDM-Closed with the settings of NAVSIM's metric-cache processor."""
    from navsim.planning.simulation.planner.pdm_planner.pdm_closed_planner import PDMClosedPlanner
    from navsim.planning.simulation.planner.pdm_planner.proposal.batch_idm_policy import BatchIDMPolicy
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    return PDMClosedPlanner(
        trajectory_sampling=TrajectorySampling(num_poses=50, interval_length=0.1),
        proposal_sampling=TrajectorySampling(num_poses=40, interval_length=0.1),
        idm_policies=BatchIDMPolicy(
            speed_limit_fraction=[0.2, 0.4, 0.6, 0.8, 1.0],
            fallback_target_velocity=15.0,
            min_gap_to_lead_agent=1.0,
            headway_time=1.5,
            accel_max=1.5,
            decel_max=3.0,
        ),
        lateral_offsets=[-1.0, 1.0],
        map_radius=100,
    )


def run(world: dict) -> dict:
    """NAVSIM's PDM-Closed on `world`: the chosen proposal and its 15 scores, what the
    metric cache keeps of the run (route lane ids, Dijkstra centreline, drivable-map set)
    and the EP normaliser (`ep_normaliser`)."""
    from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer
    from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput
    from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import SimulationIteration

    v2 = navsim_version() == "v2"
    ego = _ego(world)
    planner = _planner()
    scores = {}
    score_proposals = planner._scorer.score_proposals

    def capture(*args, **kwargs):  # the planner's own scores, read on their way out
        out = score_proposals(*args, **kwargs)
        if v2:
            import pandas as pd

            scores["pdm"] = np.array(pd.concat(out)["pdm_score"])
        else:
            scores["pdm"] = np.asarray(out).copy()
        return out

    planner._scorer.score_proposals = capture
    planner.initialize(
        PlannerInitialization(route_roadblock_ids=list(world["route"]), mission_goal=None, map_api=StandInMap(world))
    )
    searches = _watch_route_search()
    history = SimulationHistoryBuffer.initialize_from_list(
        buffer_size=1, ego_states=[ego], observations=[_detections(world, 0)]
    )
    trajectory = planner.compute_planner_trajectory(
        PlannerInput(
            iteration=SimulationIteration(index=0, time_point=ego.time_point),
            history=history,
            traffic_light_data=_lights(world, 0),
        )
    )
    drivable = planner._drivable_area_map
    return dict(
        best=int(np.argmax(scores["pdm"])),
        scores=scores["pdm"],
        route_lane_ids=list(planner._route_lane_dict.keys()),
        drivable_tokens=list(drivable.tokens),
        drivable_types=[t.name for t in drivable.map_types],
        centerline=np.array([[s.x, s.y, s.heading] for s in planner._centerline.discrete_path]),
        route_roadblock_ids=list(planner._route_roadblock_dict.keys()),
        **searches[0],
        ep_norm=ep_normaliser(world, planner, trajectory, ego, v2),
    )


def _watch_route_search() -> list[dict]:
    """Records each lane search PDM-Closed runs (its start lane, lanes and whether it
    reached the target roadblock): a subclass of NAVSIM's `Dijkstra` put where the planner
    looks it up, its search itself untouched."""
    from navsim.planning.simulation.planner.pdm_planner import abstract_pdm_planner
    from navsim.planning.simulation.planner.pdm_planner.utils.graph_search.dijkstra import Dijkstra

    seen: list[dict] = []

    class Watched(Dijkstra):
        def search(self, target_roadblock):
            start = self._queue[0].id
            plan, found = super().search(target_roadblock)
            seen.append(
                dict(
                    start_lane=start,
                    lane_path=[lane.id for lane in plan],
                    path_found=bool(found),
                    target_roadblock=target_roadblock.id,
                )
            )
            return plan, found

    abstract_pdm_planner.Dijkstra = Watched
    return seen


def route(world: dict) -> dict:
    """Only the route part of NAVSIM's PDM-Closed on `world` (the planner's own methods, in
    its order: roadblock correction, drivable map, starting lane, Dijkstra centreline)."""
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_occupancy_map import PDMDrivableMap
    from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization

    ego = _ego(world)
    planner = _planner()
    map_api = StandInMap(world)
    planner.initialize(
        PlannerInitialization(route_roadblock_ids=list(world["route"]), mission_goal=None, map_api=map_api)
    )
    searches = _watch_route_search()
    planner._route_roadblock_correction(ego)
    planner._drivable_area_map = PDMDrivableMap.from_simulation(map_api, ego, planner._map_radius)
    lane = planner._get_starting_lane(ego)
    path = planner._get_discrete_centerline(lane)
    return dict(
        route_roadblock_ids=list(planner._route_roadblock_dict.keys()),
        route_lane_ids=list(planner._route_lane_dict.keys()),
        centerline=np.array([[s.x, s.y, s.heading] for s in path]),
        **searches[0],
    )


def _logged_observation(world: dict, route_lane_dict: dict, steps: int, v2: bool):
    """The logged future as the metric cache's observation holds it."""
    from navsim.planning.simulation.planner.pdm_planner.observation.pdm_observation import PDMObservation
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    sampling = TrajectorySampling(num_poses=steps - 1, interval_length=0.1)
    tracks = [_detections(world, t) for t in range(steps)]
    if v2:
        obs = PDMObservation(sampling, sampling, 100, observation_sample_res=1, extend_observation_for_ttc=False)
        lights = [_lights(world, t) for t in range(steps)]
        obs.update_detections_tracks(tracks, lights, route_lane_dict, compute_traffic_light_data=True)
    else:
        obs = PDMObservation(
            TrajectorySampling(num_poses=50, interval_length=0.1),
            TrajectorySampling(num_poses=40, interval_length=0.1),
            100,
            observation_sample_res=1,
        )
        obs.update_detections_tracks(tracks)
    return obs


def ep_normaliser(world: dict, planner, trajectory, ego, v2: bool) -> dict:
    """PDM-Closed's part of EP's normaliser: raw progress x multipliers of the metric cache's
    trajectory, sampled at 0.1 s, simulated and scored against the logged future (4 s in v2,
    5 s in v1.1) as `pdm_score` does; with the 41 sampled poses and the simulated states."""
    from navsim.evaluate.pdm_score import get_trajectory_as_array
    from navsim.planning.simulation.planner.pdm_planner.scoring.pdm_scorer import PDMScorer
    from navsim.planning.simulation.planner.pdm_planner.simulation.pdm_simulator import PDMSimulator
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling

    sampling = TrajectorySampling(num_poses=40, interval_length=0.1)
    states = get_trajectory_as_array(trajectory, sampling, ego.time_point)
    simulated = PDMSimulator(sampling).simulate_proposals(states[None], ego)
    obs = _logged_observation(world, planner._route_lane_dict, 41 if v2 else 51, v2)
    scorer = PDMScorer(sampling)
    args = (simulated, obs, planner._centerline, list(planner._route_lane_dict.keys()), planner._drivable_area_map)
    if v2:
        scorer.score_proposals(*args, None, None, None)
    else:
        scorer.score_proposals(*args)
    mult = scorer._multi_metrics.prod(axis=0)[0]
    return dict(
        progress=float(scorer._progress_raw[0]),
        mult=float(mult),
        value=float(scorer._progress_raw[0] * mult),
        reference=states[:, :3].copy(),
        simulated=simulated[0].copy(),
    )
