"""The world PDM-Closed plans and scores in: NAVSIM's constant-velocity forecast of the
t0 detections (`observation/pdm_observation.py` `update`, `pdm_object_manager.py`).

NAVSIM moves each t0 box along its heading (turned by pi if the velocity points more
than 90 degrees away from it) at its speed, in 0.2 s samples (`observation_sample_res`
2: 10 Hz steps 2k and 2k + 1 both show the boxes at 0.2 k s); it keeps objects whose
centre is within 100 m of the ego's centre, the nearest 50 vehicles, 25 pedestrians, 10
bicycles and 50 static objects; what touches the ego's footprint at t0 is ignored; the
red lights are t0's, on route, held.
"""

from dataclasses import replace

import numpy as np
import pytest

from drive.pdm.closed import plan_pdm_closed
from drive.pdm.crafted import AgentSpec, agents_from_specs, straight_road
from drive.pdm.forecast import forecast
from drive.pdm.inputs import Agents


def _one(fc, track_id):
    ids = fc.inputs.agents.track_ids
    return fc.inputs.agents.poses[ids.index(track_id)]


def test_boxes_move_along_their_heading_at_0_2_s_resolution():
    # Heading east, velocity 3 m/s pointing 40 degrees north of it: NAVSIM moves the box
    # east at 3 m/s, x = 20 + 3 * 0.2 k at steps 2k, 2k + 1; y and heading stay.
    sc = straight_road(agents=[AgentSpec("car", 20.0, 0.0, speed=3.0)])
    v = 3.0 * np.array([np.cos(0.7), np.sin(0.7)])
    ag = sc.agents
    vel = np.broadcast_to(v, ag.velocities.shape).copy()
    sc = replace(sc, agents=Agents(ag.track_ids, ag.categories, ag.sizes, ag.poses, vel, ag.valid))
    poses = _one(forecast(sc), "car")
    assert poses.shape == (52, 3)
    t = np.arange(52)
    np.testing.assert_allclose(poses[:, 0], 20.0 + 3.0 * 0.2 * (t // 2), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(poses[:, 1:], 0.0)


def test_a_box_moving_backwards_is_moved_backwards():
    # Heading east, velocity 2 m/s west (more than 90 degrees off): the heading is turned.
    specs = [AgentSpec("rev", 20.0, 0.0, heading=0.0, speed=2.0)]
    ag = agents_from_specs(specs)
    ag = Agents(ag.track_ids, ag.categories, ag.sizes, ag.poses[:, :1].repeat(41, 1), -ag.velocities, ag.valid)
    sc = replace(straight_road(), agents=ag)
    poses = _one(forecast(sc), "rev")
    assert poses[2, 0] == pytest.approx(20.0 - 0.4, abs=1e-12)
    assert poses[2, 2] == 0.0


def test_only_t0_detections_count_and_the_logged_future_does_not():
    # A car that appears at step 5 in the log is not in the forecast; a car that brakes
    # in the log keeps its t0 speed in the forecast.
    sc = straight_road(agents=[AgentSpec("late", 30.0, 0.0), AgentSpec("car", 50.0, 0.0, speed=8.0)])
    ag = sc.agents
    valid = ag.valid.copy()
    valid[0, :5] = False
    braking = ag.poses.copy()
    braking[1, :, 0] = 50.0  # the log has it standing from t0 on
    sc = replace(sc, agents=Agents(ag.track_ids, ag.categories, ag.sizes, braking, ag.velocities, valid))
    fc = forecast(sc)
    assert fc.inputs.agents.track_ids == ("car",)
    assert _one(fc, "car")[40, 0] == pytest.approx(50.0 + 8.0 * 4.0, abs=1e-12)


def test_radius_and_caps():
    # 55 vehicles ahead 1 m apart from x = 10 (the 50 nearest kept), one at 101 m from the
    # ego's centre (x = 1.461 + 101) dropped, one at 99 m kept; 12 bicycles (10 kept).
    specs = [AgentSpec(f"v{i}", 10.0 + 1.0 * i, 30.0) for i in range(55)]
    specs += [AgentSpec("far", 1.461 + 101.0, 0.0), AgentSpec("near", 1.461 + 99.0, 0.0)]
    specs += [AgentSpec(f"b{i}", 10.0 + i, -30.0, category="bicycle", length=1.8, width=0.6) for i in range(12)]
    fc = forecast(straight_road(agents=specs))
    kept = set(fc.inputs.agents.track_ids)
    assert {f"v{i}" for i in range(50)} <= kept and not {f"v{i}" for i in range(50, 55)} & kept
    assert "far" not in kept and "near" not in kept  # "near" is the 51st nearest vehicle
    assert sum(k.startswith("b") for k in kept) == 10
    fc = forecast(straight_road(agents=specs[55:57]))
    assert fc.inputs.agents.track_ids == ("near",)


def test_statics_come_first_in_the_occupancy_order():
    specs = [AgentSpec("car", 20.0, 0.0), AgentSpec("cone", 30.0, 0.0, category="traffic_cone", length=0.4, width=0.4)]
    fc = forecast(straight_road(agents=specs))
    assert fc.inputs.agents.track_ids == ("cone", "car")
    np.testing.assert_array_equal(fc.dxy[0], 0.0)


def test_objects_touching_the_ego_at_t0_are_ignored():
    # A car overlapping the ego's footprint at t0 is left out: it neither stops the IDM
    # nor costs NC/TTC, however it moves.
    sc = straight_road(agents=[AgentSpec("stuck", 3.0, 0.0), AgentSpec("clear", 30.0, 20.0)])
    fc = forecast(sc)
    assert fc.inputs.agents.track_ids == ("clear",)
    plan = plan_pdm_closed(sc)
    assert plan.scores.max() > 0.9 and plan.reference[-1, 0] > 35.0


def test_red_lights_are_t0s_on_route_connectors_held():
    sc = straight_road(intersection_x=30.0, red_from_step=0)
    fc = forecast(sc)
    assert [fc.inputs.traffic_lights.red_at(t) for t in (0, 25, 51)] == [("east_conn",)] * 3
    later = forecast(straight_road(intersection_x=30.0, red_from_step=1))
    assert later.red_ids == () and later.inputs.traffic_lights.red_at(30) == ()
