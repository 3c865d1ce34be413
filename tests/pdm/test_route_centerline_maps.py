"""NAVSIM's route rule on the maps the project carries: the synthetic world's map message
(roadblocks per direction, roadblock connectors per turn) and a `brainwam.Map` as the
NAVSIM import writes it; the import's lane ids by rule; the rule before as a named option."""

from __future__ import annotations

import numpy as np
import pytest

from drive.logs.route import graph_from_map, navsim_route
from drive.logs.vehicle import VehicleParams
from drive.navsim.route import lane_path
from drive.navsim.source import NavsimError
from drive.world.layout import make_layout

V = VehicleParams()
VEHICLE = (V.length, V.width, V.rear_axle_to_center)


def _junction():
    m = make_layout("intersection", np.random.default_rng(0), 120.0).to_json()
    graph = graph_from_map(
        m["lanes"], m["lane_connectors"], m["drivable_areas"], m["roadblock_connectors"], m["intersections"], "world"
    )
    return m, graph


def test_world_map_carries_the_roadblock_graph():
    m, graph = _junction()
    assert set(graph.blocks["road_0_in"].lanes) == {"in_0_0", "in_0_1"}
    assert not graph.blocks["road_0_in"].connector and graph.blocks["rbc_0_3"].connector
    assert graph.blocks["rbc_0_3"].lanes == ("conn_0_3_0",)
    # linked through the junction's connectors, as nuPlan's roadblock connectors link
    assert graph.blocks["rbc_0_3"].incoming == ("road_0_in",)
    assert graph.blocks["rbc_0_3"].outgoing == ("road_3_out",)
    assert set(graph.blocks["road_0_in"].outgoing) == {"rbc_0_1", "rbc_0_2", "rbc_0_3"}


def test_left_turn_through_the_junction():
    m, graph = _junction()
    lanes = {e["id"]: e for e in m["lanes"] + m["lane_connectors"]}
    # the ego on the outer incoming lane, the route turning left: NAVSIM starts on its own
    # lane, and the Dijkstra reaches road_3_out only through the inner lane's connector,
    # which the outer lane does not lead to: no path, the outer lane's deepest instead
    route = navsim_route(graph, ["road_0_in", "rbc_0_3", "road_3_out"], np.array([100.0, 5.25, np.pi]), VEHICLE)
    assert route.start_lane == "in_0_1" and not route.path_found and route.lane_path == ("in_0_1",)
    # on the inner lane: the turn
    route = navsim_route(graph, ["road_0_in", "rbc_0_3", "road_3_out"], np.array([100.0, 1.75, np.pi]), VEHICLE)
    assert route.start_lane == "in_0_0" and route.path_found
    assert route.lane_path == ("in_0_0", "conn_0_3_0", "out_3_0")
    assert route.lane_ids == ("in_0_0", "in_0_1", "conn_0_3_0", "out_3_0", "out_3_1")
    expect = np.concatenate([np.asarray(lanes[k]["centerline"], float) for k in route.lane_path])
    np.testing.assert_array_equal(route.centerline, expect)
    # each lane's vertices keep their own heading, the repeated vertex included
    n0 = len(lanes["in_0_0"]["centerline"])
    assert route.headings[n0 - 1] == pytest.approx(np.pi) and route.headings[n0] != route.headings[n0 - 1]


def _import_map():
    """A straight brainwam.Map as the NAVSIM import writes it: two roadblocks joined by a
    roadblock connector with one lane connector; a multi-part first roadblock."""

    def lane(i, x0, x1, rb, **kw):
        return {
            "id": i,
            "centerline": [[x0, 0.0], [(x0 + x1) / 2, 0.0], [x1, 0.0]],
            "polygon": [[x0, -1.75], [x1, -1.75], [x1, 1.75], [x0, 1.75]],
            "roadblock_id": rb,
            **kw,
        }

    return {
        "lanes": [lane("1", 0.0, 40.0, "10", successors=["3"]), lane("2", 50.0, 90.0, "11", successors=[])],
        "lane_connectors": [lane("3", 40.0, 50.0, "20", incoming_lane="1", outgoing_lane="2")],
        "drivable_areas": [
            {"id": "10", "polygon": [[0, -2], [20, -2], [20, 2], [0, 2]], "type": "roadblock"},
            {"id": "10#1", "polygon": [[20, -2], [40, -2], [40, 2], [20, 2]], "type": "roadblock"},
            {"id": "11", "polygon": [[50, -2], [90, -2], [90, 2], [50, 2]], "type": "roadblock"},
            {"id": "carpark-5", "polygon": [[0, 10], [9, 10], [9, 19], [0, 19]], "type": "car_park"},
        ],
        "roadblock_connectors": [{"id": "20", "polygon": [[40, -2], [50, -2], [50, 2], [40, 2]]}],
        "intersections": [],
    }


def test_import_map_rules():
    m = _import_map()
    graph = graph_from_map(
        m["lanes"], m["lane_connectors"], m["drivable_areas"], m["roadblock_connectors"], m["intersections"]
    )
    assert graph.blocks["10"].polygon.geom_type == "MultiPolygon"
    assert graph.areas[0][0] == "carpark-5"
    # the route's middle connector missing: NAVSIM's correction puts it back
    assert lane_path(m, ("10", "11"), np.array([30.0, 0.0]), 0.0, "log") == ["1", "3", "2"]
    assert lane_path(m, ("10", "11"), np.array([30.0, 0.0]), 0.0, "log", rule="shortest") == ["1"]
    with pytest.raises(NavsimError, match=r"^log: route rule 'longest' is not one of \['navsim', 'shortest'\]$"):
        lane_path(m, ("10", "11"), np.array([30.0, 0.0]), 0.0, "log", rule="longest")
    with pytest.raises(NavsimError, match=r"^log: route roadblock '99' is neither"):
        lane_path(m, ("10", "99"), np.array([30.0, 0.0]), 0.0, "log")
