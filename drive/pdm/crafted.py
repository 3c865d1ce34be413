"""Small hand-made scenes: a straight two-way road, optionally crossing an intersection.

Used by the tests and the benchmark. The ego drives east (+x) in lane `east` (centre
y = 0); the oncoming lane `west` has its centre at y = 3.5 and runs -x. With an
intersection the eastbound lane is split into `east_in`, connector `east_conn` and
`east_out`, the connector spanning [x0, x0 + 20) inside an intersection polygon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drive.pdm.inputs import (
    N_STATE,
    SIM_DT_S,
    SIM_STEPS,
    Agents,
    EgoHistory,
    EgoState,
    Lanes,
    MapData,
    Polygons,
    Route,
    SceneInputs,
    TrafficLights,
)

LANE_WIDTH = 3.5


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=np.float64)


@dataclass(frozen=True)
class AgentSpec:
    track_id: str
    x: float
    y: float
    heading: float = 0.0
    speed: float = 0.0
    category: str = "vehicle"
    length: float = 4.5
    width: float = 2.0


def agents_from_specs(specs: list[AgentSpec], steps: int = SIM_STEPS) -> Agents:
    """Constant-velocity boxes along their heading."""
    if not specs:
        return Agents.empty(steps)
    t = np.arange(steps) * SIM_DT_S
    poses, vels = [], []
    for a in specs:
        c, s = np.cos(a.heading), np.sin(a.heading)
        poses.append(np.stack([a.x + a.speed * c * t, a.y + a.speed * s * t, np.full(steps, a.heading)], -1))
        vels.append(np.stack([np.full(steps, a.speed * c), np.full(steps, a.speed * s)], -1))
    return Agents(
        tuple(a.track_id for a in specs),
        tuple(a.category for a in specs),
        np.array([[a.length, a.width, 1.6] for a in specs]),
        np.stack(poses),
        np.stack(vels),
        np.ones((len(specs), steps), dtype=bool),
    )


def straight_road(
    ego_speed: float = 10.0,
    agents: list[AgentSpec] | None = None,
    intersection_x: float | None = None,
    red_from_step: int | None = None,
    speed_limit: float | None = None,
    ego_y: float = 0.0,
    token: str = "crafted",
    timestamp_s: float = 0.0,
    with_history: bool = True,
    x_min: float = -60.0,
    x_max: float = 200.0,
    agent_steps: int = SIM_STEPS,
) -> SceneInputs:
    """The ego at (0, ego_y) heading east at `ego_speed`; the human keeps that speed."""
    y_e0, y_e1, y_w1 = -LANE_WIDTH / 2, LANE_WIDTH / 2, 1.5 * LANE_WIDTH
    limit = ego_speed if speed_limit is None else speed_limit
    west = ("west", _rect(x_min, x_max, y_e1, y_w1), np.array([[x_max, LANE_WIDTH], [x_min, LANE_WIDTH]]))
    if intersection_x is None:
        east = [("east", _rect(x_min, x_max, y_e0, y_e1), np.array([[x_min, 0.0], [x_max, 0.0]]))]
        conns: list[tuple[str, np.ndarray, np.ndarray]] = []
        drivable = Polygons(("road",), (_rect(x_min, x_max, y_e0, y_w1),))
        inters = Polygons((), ())
        route_ids: tuple[str, ...] = ("east",)
    else:
        x0, x1 = intersection_x, intersection_x + 20.0
        east = [
            ("east_in", _rect(x_min, x0, y_e0, y_e1), np.array([[x_min, 0.0], [x0, 0.0]])),
            ("east_out", _rect(x1, x_max, y_e0, y_e1), np.array([[x1, 0.0], [x_max, 0.0]])),
        ]
        conns = [("east_conn", _rect(x0, x1, y_e0, y_e1), np.array([[x0, 0.0], [x1, 0.0]]))]
        drivable = Polygons(("road_in", "road_out"), (_rect(x_min, x0, y_e0, y_w1), _rect(x1, x_max, y_e0, y_w1)))
        inters = Polygons(("junction",), (_rect(x0, x1, y_e0, y_w1),))
        route_ids = ("east_in", "east_conn", "east_out")
    lanes = east + [west]
    lane_set = Lanes(
        tuple(lane[0] for lane in lanes),
        tuple(lane[1] for lane in lanes),
        tuple(lane[2] for lane in lanes),
        np.full(len(lanes), limit),
    )
    conn_set = Lanes(
        tuple(c[0] for c in conns), tuple(c[1] for c in conns), tuple(c[2] for c in conns), np.full(len(conns), limit)
    )
    red: tuple[tuple[str, ...], ...] = ()
    if red_from_step is not None and conns:
        red = tuple(("east_conn",) if t >= red_from_step else () for t in range(SIM_STEPS))
    t = 0.5 * np.arange(1, 9)
    human = np.stack([ego_speed * t, np.zeros(8), np.zeros(8)], -1)
    past = None
    if with_history:
        pt = np.array([-1.5, -1.0, -0.5, 0.0])
        st = np.zeros((4, N_STATE))
        st[:, 0], st[:, 1], st[:, 3] = ego_speed * pt, ego_y, ego_speed
        past = EgoHistory(pt, st)
    return SceneInputs(
        token=token,
        timestamp_s=timestamp_s,
        ego=EgoState(0.0, ego_y, 0.0, ego_speed),
        map=MapData(drivable, lane_set, conn_set, inters, drivable_area_types=("roadblock",) * len(drivable)),
        route=Route(route_ids, np.array([[x_min, 0.0], [x_max, 0.0]])),
        agents=agents_from_specs(agents or [], agent_steps),
        traffic_lights=TrafficLights(red),
        human_future=human,
        human_past=past,
    )
