"""Crafted scenes pinning rules where NAVSIM's PDM scorer is easy to misread.

Each test derives NAVSIM's sub-scores by hand in its comment (NAVSIM `main` at 0a380a9:
`scoring/pdm_scorer.py`, `pdm_scorer_utils.py`, `observation/pdm_observation.py`,
`observation/pdm_occupancy_map.py`; nuPlan v1.2 `idm/utils.py`).

Shared numbers. The ego is a Pacifica: rear axle at its state's (x, y); its box runs
from 1.127 m behind to 4.049 m ahead of the rear axle (centre 1.461 m ahead) and is
2.297 m wide (half-width 1.1485). In `straight_road` the eastbound lane `east` is
y in [-1.75, 1.75] and the whole carriageway `road` (the drivable area) y in
[-1.75, 5.25]. A plan at constant speed on y = const is tracked exactly by the
simulator (positions, heading and speed exact to the last bit), so footprints below are
exact. Agents from `AgentSpec` are 4.5 x 2.0 m boxes.
"""

from dataclasses import replace

import numpy as np
import pytest
import shapely

from drive.pdm import Agents, EgoHistory, MapData, Polygons, SceneGeometry, SceneInputs, score_scene
from drive.pdm.comfort import history_states
from drive.pdm.crafted import LANE_WIDTH, AgentSpec, _rect, straight_road
from drive.pdm.inputs import SIM_STEPS, SceneInputError, VehicleParams

HALF_WIDTH = VehicleParams().width / 2


def _same_reference(sc: SceneInputs) -> SceneInputs:
    """PDM-Closed drives the human's (constant-speed) plan: with both compliant, EP = 1."""
    return sc.with_pdm_closed(sc.human_future)


def _with_map(sc: SceneInputs, **changes) -> SceneInputs:
    return replace(sc, map=replace(sc.map, **changes))


# --------------------------------------------------------------------------- rule 1


def test_ttc_does_not_inherit_nc_not_at_fault_set():
    # Ego at 5 m/s on y = 0; a car (centre x = -20, 15 m/s) comes up behind it.
    # Gap between the car's front (-17.75 + 1.5 n) and the ego's rear (-1.127 + 0.5 n)
    # at step n: g(n) = 16.623 - n [m].
    #
    # NC: contact from n = 17 (g < 0). Ego and car both moving, car centroid 3.0 m
    # behind the rear axle (angle 180 > 150 deg): ACTIVE_REAR, not at fault. NC = 1,
    # and NC puts the car on *its own* ignore list.
    #
    # TTC: NAVSIM starts its ignore list from `observation.collided_track_ids`, which
    # the metric cache leaves empty; it never sees NC's list. The footprint at step n
    # shifted by 5 m/s * 0.1 k meets the car at step n + k when g(n) + 0.5 k - 1.5 k
    # <= 0, i.e. n + k >= 17. Scanning n = 0, 1, ... and k = 0, 3, 6, 9, the first hit
    # is n = 8, k = 9: car centroid at step 17 is x = 5.5, the rear axle at step 8 is
    # x = 4.0, straight ahead (0 deg < 30 deg): TTC = 0.
    #
    # EP = 1 (PDM-Closed drives the same plan, 20 m), C = 1 (constant speed).
    # v1: PDMS = (5*0 + 5*1 + 2*1) / 12 = 7/12.
    # v2 (no human filter, no previous frame): DDC = TLC = LK = HC = 1,
    #     EPDMS = (5*1 + 5*0 + 2*1 + 2*1) / 14 = 9/14.
    sc = _same_reference(straight_road(ego_speed=5.0, agents=[AgentSpec("car", -20.0, 0.0, speed=15.0)]))
    v1 = score_scene(sc, sc.human_future, "v1")
    assert (v1["nc"], v1["dac"], v1["ttc"], v1["ep"], v1["c"]) == (1.0, 1.0, 0.0, 1.0, 1.0)
    assert v1["pdms"] == pytest.approx(7 / 12, abs=1e-12)
    v2 = score_scene(sc, sc.human_future, "v2", human_filter=False)
    assert (v2["nc"], v2["ttc"], v2["ep"], v2["lk"], v2["hc"]) == (1.0, 0.0, 1.0, 1.0, 1.0)
    assert v2["epdms"] == pytest.approx(9 / 14, abs=1e-12)


# --------------------------------------------------------------------------- rule 2


def _pulling_away_from_rest(x0: float = -8.0, accel: float = 6.0) -> Agents:
    """A car at rest behind the ego at t0 that pulls away at `accel` m/s^2 along +x."""
    t = np.arange(SIM_STEPS) * 0.1
    poses = np.stack([x0 + 0.5 * accel * t**2, np.zeros_like(t), np.zeros_like(t)], -1)[None]
    vel = np.stack([accel * t, np.zeros_like(t)], -1)[None]
    return Agents(("car",), ("vehicle",), np.array([[4.5, 2.0, 1.6]]), poses, vel, np.ones((1, SIM_STEPS), bool))


def test_stopped_track_uses_first_observed_velocity():
    # Ego at 5 m/s on y = 0. A car at rest at t0 (centre x = -8) pulls away at 6 m/s^2
    # and runs into the ego's rear: its front -5.75 + 3 t^2 reaches the ego's rear
    # -1.127 + 5 t when 3 t^2 - 5 t - 4.623 >= 0, t >= 2.33 s: first contact at step 24,
    # the car then at 14.4 m/s, its centroid 2.7 m behind the rear axle.
    #
    # NAVSIM classifies with `observation.unique_objects[token]`, the track as FIRST
    # seen (t0, speed 0): ego moving (5 > 0.05), `is_track_stopped` (0 <= 0.05) ->
    # STOPPED_TRACK_COLLISION, at fault, a vehicle: NC = 0. (With the per-step speed,
    # 14.4 m/s, it would be ACTIVE_REAR and not at fault: NC = 1.)
    # v1: m = 0 -> EP = 0, PDMS = 0. v2 (no human filter; the human drives the same
    # plan and would lift NC): EPDMS = 0.
    sc = _same_reference(replace(straight_road(ego_speed=5.0), agents=_pulling_away_from_rest()))
    v1 = score_scene(sc, sc.human_future, "v1")
    assert (v1["nc"], v1["ep"], v1["pdms"]) == (0.0, 0.0, 0.0)
    v2 = score_scene(sc, sc.human_future, "v2", human_filter=False)
    assert (v2["nc"], v2["epdms"]) == (0.0, 0.0)


def test_track_moving_when_first_seen_is_not_stopped():
    # The converse: the same car already at 15 m/s at t0 (x0 = -20, as in rule 1) is
    # not a stopped track: ACTIVE_REAR, not at fault, NC = 1.
    sc = _same_reference(straight_road(ego_speed=5.0, agents=[AgentSpec("car", -20.0, 0.0, speed=15.0)]))
    assert score_scene(sc, sc.human_future, "v1")["nc"] == 1.0


# --------------------------------------------------------------------------- rule 3


@pytest.mark.parametrize(
    "junction_x, ttc, pdms",
    [
        ((-30.0, 0.5), 0.0, 7 / 12),  # rear axle (x = 0) inside, centre (x = 1.461) outside
        ((1.0, 40.0), 1.0, 1.0),  # centre inside, rear axle outside
    ],
)
def test_ttc_intersection_test_uses_rear_axle(junction_x, ttc, pdms):
    # Ego at 10 m/s on y = 0 in the single lane `east` (no lane split, so never
    # MULTIPLE_LANES), fully on the road. An intersection polygon x in `junction_x`,
    # y in [-1.75, 5.25] is laid over the road. A car alongside at the same speed,
    # centre (1.461, 2.0): its box y in [1.0, 3.0] overlaps the ego's side (up to 1.1485)
    # at every step.
    #
    # NC: lateral contact (not behind: 53.85 deg; the front bumper at x = 4.049 misses the
    # car's x in [-0.789, 3.711]); the ego is in one lane and drivable: not at fault, NC = 1.
    #
    # TTC (ignore list empty, rule 1): first hit n = 0, k = 0. Relative angle from the
    # rear axle (0, 0) to the car centroid (1.461, 2.0) = atan2(2.0, 1.461) = 53.85 deg:
    # not ahead (< 30), not behind (> 150). So TTC = 0 iff the ego is in MULTIPLE_LANES,
    # NON_DRIVABLE or, per `is_in_layer(ego_rear_axle.point, INTERSECTION)`, has its REAR
    # AXLE in an intersection; otherwise the car is ignored from then on (TTC = 1).
    #   junction (-30, 0.5): rear axle inside -> TTC = 0, PDMS = (0 + 5 + 2)/12 = 7/12.
    #   junction (1.0, 40): rear axle outside (the centre is inside) -> TTC = 1, PDMS = 1.
    sc = _same_reference(straight_road(agents=[AgentSpec("car", 1.461, 2.0, speed=10.0)]))
    sc = _with_map(sc, intersections=Polygons(("junction",), (_rect(*junction_x, -LANE_WIDTH / 2, 1.5 * LANE_WIDTH),)))
    r = score_scene(sc, sc.human_future, "v1")
    assert (r["nc"], r["dac"], r["ttc"], r["ep"], r["c"]) == (1.0, 1.0, ttc, 1.0, 1.0)
    assert r["pdms"] == pytest.approx(pdms, abs=1e-12)


# --------------------------------------------------------------------------- rule 4


@pytest.mark.parametrize(
    "span_s, expected",
    [
        (1.5, 14),  # arange(-1.5e6, 0, 1e5 us) has 15 entries; [:-1] -> 14
        (1.500012, 15),  # 16 entries (the last at -0.100012 s); [:-1] -> 15
        (1.45, 14),  # 15 entries; [:-1] -> 14
        (1.4999, 14),  # 15 entries; [:-1] -> 14
    ],
)
def test_history_comfort_past_states_follow_arange(span_s, expected):
    # NAVSIM `_calculate_history_comfort`: times = arange(start_us, end_us, 100000)[:-1]
    # over the logged past, i.e. ceil(span / 0.1 s) - 1 states from the first logged time,
    # interpolated linearly. With x = 10 t, the states' x are 10 * (start + 0.1 i).
    times = np.array([-span_s, -1.0, -0.5, 0.0])
    st = np.zeros((4, 11))
    st[:, 0] = 10.0 * times
    st[:, 3] = 10.0
    hist = history_states(EgoHistory(times, st))
    assert hist.shape == (expected, 11)
    np.testing.assert_allclose(hist[:, 0], 10.0 * (-span_s + 0.1 * np.arange(expected)), rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- rule 5


def test_corner_on_drivable_edge_is_outside():
    # The drivable area `road` is moved so that its right edge is y = -1.1485, exactly
    # where the ego's right corners run (ego on y = 0, heading 0). NAVSIM tests corners
    # with `shapely.vectorized.contains`, false on the boundary: 2 of 4 corners drivable
    # at every step -> NON_DRIVABLE -> DAC = 0 (v1 PDMS = 0).
    sc = straight_road()
    road = _rect(-60.0, 200.0, -HALF_WIDTH, 1.5 * LANE_WIDTH)
    sc = _with_map(sc, drivable_areas=Polygons(("road",), (road,)))
    r = score_scene(_same_reference(sc), sc.human_future, "v1")
    assert (r["dac"], r["pdms"]) == (0.0, 0.0)
    # 1 cm wider: all corners strictly inside, DAC = 1.
    wider = _with_map(sc, drivable_areas=Polygons(("road",), (_rect(-60.0, 200.0, -HALF_WIDTH - 0.01, 5.25),)))
    assert score_scene(_same_reference(wider), wider.human_future, "v1")["dac"] == 1.0


def test_centre_on_lane_edge_is_in_no_lane():
    # Ego at 10 m/s with its rear axle, hence its centre, on y = 1.75: the edge shared by
    # the on-route lane `east` and the oncoming lane `west`. NAVSIM's ONCOMING test uses
    # `contains` on the centre: in no on-route lane at any step, so every step's 1.0 m
    # counts; the 1 s window holds 10 of them = 10 m >= 6 m -> DDC = 0 (v1 and v2; no
    # intersection here).
    sc = straight_road(ego_y=LANE_WIDTH / 2)
    assert score_scene(sc, sc.human_future, "v1")["ddc"] == 0.0
    assert score_scene(sc, sc.human_future, "v2", human_filter=False)["ddc"] == 0.0
    # 1 cm to the right of the edge: strictly inside `east`, DDC = 1.
    inside = straight_road(ego_y=LANE_WIDTH / 2 - 0.01)
    assert score_scene(inside, inside.human_future, "v2", human_filter=False)["ddc"] == 1.0


def test_boundary_predicates_per_call_site():
    # Points (footprint corners, centre, rear axle) vs map polygons: NAVSIM uses
    # `contains` / `within`, so a point on an edge is outside. Boxes (ego vs agents, ego
    # vs red connectors, front bumper vs agent) use `intersects`: touching counts.
    sc = straight_road(agents=[AgentSpec("car", 10.0, 0.0)])
    geo = SceneGeometry.build(sc)
    lane_col = np.flatnonzero(geo.is_lane)[list(sc.map.lanes.ids).index("east")]  # lanes precede connectors
    inside = geo.points_in_map(np.array([[0.0, 0.0], [0.0, LANE_WIDTH / 2], [0.0, -LANE_WIDTH / 2]]))
    assert list(inside[:, lane_col]) == [True, False, False]
    touching = shapely.box(5.75, -1.0, 7.75, 1.0)  # the car's rear edge is x = 10 - 2.25 = 7.75
    assert geo.agent_hits(np.array([touching]), np.array([0])).tolist() == [[0, 0]]


# --------------------------------------------------------------------------- rule 6


@pytest.mark.parametrize("kind, dac", [("roadblock", 1.0), ("car_park", 1.0), ("generic", 0.0)])
def test_dac_drivable_set_is_roadblocks_car_parks_and_intersections(kind, dac):
    # NAVSIM's `PDMDrivableMap.from_simulation` holds ROADBLOCK, INTERSECTION and
    # CARPARK_AREA polygons (plus lanes and connectors, which are not drivable for DAC);
    # generic drivable areas and roadblock connectors are never added. The ego drives
    # 40 m along the road `road`: typed roadblock or car park, every corner is drivable
    # (DAC = 1); typed generic, no corner is (DAC = 0).
    sc = straight_road()
    sc = _with_map(sc, drivable_area_types=(kind,))
    r = score_scene(_same_reference(sc), sc.human_future, "v1")
    assert r["dac"] == dac


def test_intersections_are_drivable_without_a_drivable_area():
    # Only an intersection polygon under the ego's whole path (the generic road area
    # counts for nothing): all corners are in an INTERSECTION polygon, DAC = 1.
    sc = straight_road()
    sc = _with_map(
        sc,
        drivable_area_types=("generic",),
        intersections=Polygons(("junction",), (_rect(-60.0, 200.0, -LANE_WIDTH / 2, 1.5 * LANE_WIDTH),)),
    )
    assert score_scene(_same_reference(sc), sc.human_future, "v1")["dac"] == 1.0


def test_drivable_area_types_are_checked_and_stored():
    sc = straight_road()
    assert sc.map.drivable_area_types == ("roadblock",)
    typed = _with_map(sc, drivable_area_types=("car_park",))
    back = SceneInputs.from_arrays(*typed.to_arrays())
    assert back.map.drivable_area_types == ("car_park",)
    with pytest.raises(SceneInputError, match="drivable_area_types"):
        _with_map(sc, drivable_area_types=("parking",))
    with pytest.raises(SceneInputError, match="drivable_area_types"):
        _with_map(sc, drivable_area_types=("roadblock", "roadblock"))
    # Untyped (None): every drivable area given counts, as the caller chose them.
    untyped = MapData(sc.map.drivable_areas, sc.map.lanes, sc.map.lane_connectors, sc.map.intersections)
    assert untyped.drivable_area_types is None
    assert SceneInputs.from_arrays(*replace(sc, map=untyped).to_arrays()).map.drivable_area_types is None


@pytest.mark.parametrize("layout", ["straight", "curve", "intersection", "t_junction"])
def test_synthetic_world_types_its_road_areas_as_roadblocks(layout):
    # The world generator's map message carries each road surface as its two directions'
    # roadblocks (NAVSIM's lane groups, typed `roadblock`, in the road's place); the
    # junction box, which is also its intersection polygon, stays `generic`. So NAVSIM's
    # set (roadblocks + intersections) covers exactly the world's drivable surface.
    from drive.world.layout import make_layout

    m = make_layout(layout, np.random.default_rng(0), 120.0)
    areas = {a["id"]: a.get("type", "generic") for a in m.to_json()["drivable_areas"]}
    expected = {}
    for k in m.drivable_areas:
        if k in m.intersections:
            expected[k] = "generic"
        else:
            expected.update({r: "roadblock" for r in m.roadblocks_of_area[k]})
    assert areas == expected
    assert {lane.roadblock for lane in m.lanes.values() if lane.kind == "lane"} == set(m.roadblocks)
    navsim_set = shapely.unary_union(
        [shapely.Polygon(m.roadblocks[k]) for k, t in areas.items() if t == "roadblock"]
        + [shapely.Polygon(p) for p in m.intersections.values()]
    )
    everything = shapely.unary_union([shapely.Polygon(p) for p in m.drivable_areas.values()])
    assert navsim_set.symmetric_difference(everything).area < 1e-6
