"""PDM-Closed's lead search as NAVSIM's `pdm_generator._update_leading_agents` does it.

At an even step t, for the proposals of one path (policies 0.2 .. 1.0 in order):
- candidates: the forecast boxes and red on-route connectors (polygons) meeting the path's
  corridor (the path from the ego's progress over top target speed x 5 s, buffered by
  half the ego's width, square caps), their centroid's progress along the path;
- per proposal, those ahead of its progress at t - 1; the nearest by distance from its
  footprint at t - 1 (nuPlan's box) to the polygon; lead progress = progress + distance,
  lead speed = the object's speed x cos(heading difference) (0 for a static object,
  left as it is for a red light); nothing ahead: the path's end, rear 2.588 m;
- one lead buffer serves the whole path: a field a proposal does not write keeps the
  value the proposal before it wrote.

`straight_road(intersection_x=40)`: connector `east_conn` x in [40, 60] on the route,
path progress = x + 60. Boxes from `AgentSpec` are 4.5 x 2.0 m; the ego's front bumper
is 4.049 m ahead of its rear axle.
"""

import numpy as np
import pytest

from drive.pdm.closed import PDMClosedConfig, _Generator, _paths, starting_lane
from drive.pdm.crafted import AgentSpec, straight_road
from drive.pdm.forecast import forecast


def _ready(sc):
    """A generator after step 0, with proposals placed at chosen progress at step 1."""
    cfg = PDMClosedConfig()
    _, limit = starting_lane(sc)
    g = _Generator(sc, forecast(sc), _paths(sc, cfg), limit, cfg)
    path = g.paths[0]
    g.idm[0:5, 0] = (60.0, sc.ego.vx)
    g.poses[0:5, 0] = path.interpolate(np.array([60.0]))[0]
    return g, path


def _place(g, path, progress):
    g.idm[0:5, 1, 0] = progress
    g.poses[0:5, 1] = path.interpolate(np.asarray(progress, float))


def test_nearest_by_footprint_distance_and_the_lead_buffer():
    # A car at x = 20 moving at 5 m/s, heading east; the step-2 forecast shows it at
    # 20 + 0.2 * 5 = 21 (centroid progress 81, rear 18.75). The red connector's centroid
    # is at x = 50 (progress 110).
    car = AgentSpec("car", 20.0, 0.0, speed=5.0)
    sc = straight_road(intersection_x=40.0, red_from_step=0, agents=[car])
    g, path = _ready(sc)
    # Policies 0-3 at x = 0 (behind the car): the car is nearest, 18.75 - 4.049 = 14.701
    # from the front bumper: lead (74.701, 5, 0). Policy 4 at x = 25 (past the car's
    # centroid, before the light): only the red connector is ahead, 40 - 29.049 = 10.951
    # away: progress 85 + 10.951; a red light writes no speed, so policy 4 keeps the car's
    # 5 m/s that policy 3 left in the buffer.
    _place(g, path, [60.0, 60.0, 60.0, 60.0, 85.0])
    g._leads(list(range(5)), 2)
    np.testing.assert_allclose(g.lead[0:4, 2], [[74.701, 5.0, 0.0]] * 4, rtol=0, atol=1e-9)
    np.testing.assert_allclose(g.lead[4, 2], [95.951, 5.0, 0.0], rtol=0, atol=1e-9)


def test_nothing_ahead_leaves_the_speed_in_the_buffer():
    # Policy 4 beyond the connector's centroid too (x = 70): nothing ahead, the path's
    # end (260, rear 2.588), and again the 5 m/s of policy 3.
    car = AgentSpec("car", 20.0, 0.0, speed=5.0)
    sc = straight_road(intersection_x=40.0, red_from_step=0, agents=[car])
    g, path = _ready(sc)
    _place(g, path, [60.0, 60.0, 60.0, 60.0, 130.0])
    g._leads(list(range(5)), 2)
    np.testing.assert_allclose(g.lead[4, 2], [260.0, 5.0, 2.588], rtol=0, atol=1e-12)


def test_lead_speed_is_projected_on_the_ego_heading():
    # The car heads 60 degrees off the ego's heading at 4 m/s (the velocity vector points
    # that way too): lead speed 4 cos(60 deg) = 2.
    car = AgentSpec("car", 20.0, 0.0, heading=np.pi / 3, speed=4.0)
    sc = straight_road(agents=[car])
    g, path = _ready(sc)
    _place(g, path, [60.0] * 5)
    g._leads(list(range(5)), 2)
    assert g.lead[0, 2, 1] == pytest.approx(2.0, abs=1e-12)


def test_objects_outside_the_corridor_are_not_leads():
    # The corridor of the centreline path is y in [-1.1485, 1.1485]; a car centred at
    # y = 2.2 (its edge at 1.2) stays out, one at y = 2.1 (edge 1.1) is in.
    for y, inside in ((2.2, False), (2.1, True)):
        g, path = _ready(straight_road(agents=[AgentSpec("car", 20.0, y)]))
        _place(g, path, [60.0] * 5)
        g._leads(list(range(5)), 2)
        assert (g.lead[0, 2, 0] < 260.0) == inside


def test_red_light_the_ego_stands_in_is_no_lead():
    # The ego inside the red connector at t0 (NAVSIM puts it on collided_track_ids): the
    # IDM ignores it; with the light 10 m ahead it is the lead.
    sc = straight_road(intersection_x=-2.0, red_from_step=0)  # connector x in [-2, 18]
    fc = forecast(sc)
    assert fc.ignored_red == frozenset({"east_conn"})
    g, path = _ready(sc)
    _place(g, path, [60.0] * 5)
    g._leads(list(range(5)), 2)
    assert g.lead[0, 2, 0] == 260.0
    sc = straight_road(intersection_x=14.049, red_from_step=0)
    assert forecast(sc).ignored_red == frozenset()
    g, path = _ready(sc)
    _place(g, path, [60.0] * 5)
    g._leads(list(range(5)), 2)
    assert g.lead[0, 2, 0] == pytest.approx(70.0, abs=1e-9)
