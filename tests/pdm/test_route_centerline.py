"""The route centreline by NAVSIM's rule (drive/logs/route.py `navsim_route`) against
NAVSIM's own planner on crafted lane graphs.

tests/pdm/data/navsim_route_centerline.json holds, for each lane graph of
ops/navsim_check/scenes.py `crafted_route_worlds` (one per branch of the rule: the starting
lane by heading, by the box centre and by the footprint; the backward and forward searches
of an off-route start; a gap filled; a loop cut; no path found; an unconnected start), what
NAVSIM's `PDMClosedPlanner` built from it: the corrected roadblocks, the route lanes, the
starting lane, the Dijkstra's lanes and whether they reach the target, and the centreline
with its headings. Written by

    PYTHONPATH=.:/tmp/ref/navsim:/tmp/ref/nuplan:/tmp/ref/deps \\
        python -m ops.navsim_check.pdm_closed --scenes 0 --write-route-golden PATH

Ours must give the same, vertex for vertex (the vertices are the lanes' own, so equal bits).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from drive.logs.route import GraphLane, LaneGraph, RouteError, correct_roadblocks, navsim_route
from drive.logs.vehicle import VehicleParams

DATA = Path(__file__).parent / "data" / "navsim_route_centerline.json"
GOLDEN = json.loads(DATA.read_text())
PACIFICA = VehicleParams()
VEHICLE = (PACIFICA.length, PACIFICA.width, PACIFICA.rear_axle_to_center)


def graph_of(case: dict, where: str = "golden") -> LaneGraph:
    g = case["graph"]
    lanes = {
        k: GraphLane(k, np.asarray(v["centerline"], float), shapely.Polygon(v["polygon"]), v["block"], tuple(v["succ"]))
        for k, v in g["lanes"].items()
    }
    blocks = {k: (v["kind"] == "connector", shapely.Polygon(v["polygon"])) for k, v in g["blocks"].items()}
    return LaneGraph.linked(lanes, blocks, where=where)


def test_every_branch_is_in_the_golden_file():
    # the cases the file must hold, each taking its branch in NAVSIM's run
    nav = {k: v["navsim"] for k, v in GOLDEN.items()}
    assert len(nav) == 9
    assert nav["start lane by heading"]["start_lane"] == "b0"  # not the first lane, a0
    assert nav["start lane holds the centre"]["start_lane"] == "a0"  # b0 comes first, touches too
    assert nav["start lane nearest the footprint"]["start_lane"] == "a0"
    assert nav["backward search"]["route_roadblock_ids"] == ["R0", "R1", "R2", "R3"]
    assert nav["forward search"]["route_roadblock_ids"] == ["S", "R2", "R3"]
    assert nav["gap filled"]["route_roadblock_ids"] == ["R0", "R1", "R2", "R3"]
    assert nav["loop cut"]["route_roadblock_ids"] == ["R0", "C0", "R1"]
    assert nav["no path found"]["path_found"] is False
    assert nav["no path found"]["lane_path"] == ["a0", "a1"]  # the cheaper of the two deepest
    assert nav["off route, unconnected"]["route_roadblock_ids"] == ["R0", "R1", "R2"]


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_navsim_route_as_navsim(name):
    case, nav = GOLDEN[name], GOLDEN[name]["navsim"]
    ours = navsim_route(graph_of(case), case["graph"]["route"], np.array(case["graph"]["ego"]), VEHICLE)
    assert list(ours.roadblock_ids) == nav["route_roadblock_ids"]
    assert list(ours.lane_ids) == nav["route_lane_ids"]
    assert ours.start_lane == nav["start_lane"]
    assert list(ours.lane_path) == nav["lane_path"]
    assert ours.path_found == nav["path_found"]
    np.testing.assert_array_equal(np.column_stack([ours.centerline, ours.headings]), np.array(nav["centerline"]))


def test_correction_keeps_a_linked_route_and_drops_duplicates():
    case = GOLDEN["gap filled"]
    graph = graph_of(case)
    ego = np.array(case["graph"]["ego"])
    assert correct_roadblocks(graph, ["R0", "R0", "R1", "R2", "R3"], ego) == ["R0", "R1", "R2", "R3"]


def test_bad_routes_are_one_line_errors():
    case = GOLDEN["gap filled"]
    graph = graph_of(case, where="log x: scene y")
    ego = np.array(case["graph"]["ego"])
    with pytest.raises(RouteError, match=r"^log x: scene y: route roadblock 'R9' is neither"):
        navsim_route(graph, ["R0", "R9"], ego, VEHICLE)
    with pytest.raises(RouteError, match=r"^log x: scene y: the route names no roadblocks$"):
        navsim_route(graph, [], ego, VEHICLE)
