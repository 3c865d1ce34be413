"""PDM-Closed (IDM proposals, simulated and scored) and the constant-velocity planner."""

import numpy as np
import pytest

from drive.pdm import constant_velocity, pdm_closed, score_scene
from drive.pdm.closed import idm_proposals
from drive.pdm.crafted import AgentSpec, straight_road
from drive.pdm.scene_geometry import SceneGeometry


def test_cruises_at_the_speed_limit():
    p = pdm_closed(straight_road())  # limit = ego speed = 10 m/s
    assert p.shape == (8, 3)
    np.testing.assert_allclose(p[:, 0], 5.0 * np.arange(1, 9), atol=1e-6)
    np.testing.assert_allclose(p[:, 1:], 0.0, atol=1e-9)


def test_accelerates_towards_a_higher_limit_within_bounds():
    p = pdm_closed(straight_road(speed_limit=15.0))
    assert 40.5 < p[-1, 0] < 60.0
    assert np.all(np.diff(p[:, 0]) > 0)
    assert np.abs(p[:, 1]).max() < 1e-6  # the centred proposal wins; +-1 m leave the lane


def test_fifteen_proposals_with_offsets():
    sc = straight_road()
    poses, combos = idm_proposals(sc, SceneGeometry.build(sc))
    assert poses.shape == (15, 40, 3) and len(combos) == 15
    assert sorted({d for _, d in combos}) == [-1.0, 0.0, 1.0]
    np.testing.assert_allclose(np.unique(np.round(poses[:, -1, 1], 9)), [-1.0, 0.0, 1.0])
    slow = [i for i, (v, _) in enumerate(combos) if v == pytest.approx(2.0)]
    assert poses[slow, -1, 0].max() < poses[:, -1, 0].max()


def test_stops_behind_a_stopped_car():
    sc = straight_road(agents=[AgentSpec("car", 40.0, 0.0)])
    p = pdm_closed(sc)
    assert p[-1, 0] + sc.vehicle.rear_axle_to_front < 40.0 - 2.25
    r = score_scene(sc, p, "v1")
    assert r["nc"] == 1.0 and r["ttc"] == 1.0


def test_stops_for_a_red_light_on_route():
    sc = straight_road(intersection_x=30.0, red_from_step=0)
    p = pdm_closed(sc)
    assert p[-1, 0] + sc.vehicle.rear_axle_to_front < 30.0
    assert score_scene(sc, p, "v2", human_filter=False)["tlc"] == 1.0
    go = pdm_closed(straight_road(intersection_x=30.0))
    assert go[-1, 0] > 35.0


def test_cached_reference_normalises_progress():
    sc = straight_road()
    human = sc.human_future  # 40 m
    half = sc.with_pdm_closed(np.stack([2.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1))  # 20 m
    double = sc.with_pdm_closed(np.stack([10.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1))  # 80 m
    assert score_scene(half, human, "v2")["ep"] == 1.0
    ep = score_scene(double, human, "v2")["ep"]
    assert 0.5 < ep < 0.65  # the 80 m reference is simulated too, so it lands short of 80 m


def test_constant_velocity():
    sc = straight_road(ego_speed=6.0)
    cv = constant_velocity(sc)
    np.testing.assert_allclose(cv, np.stack([3.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1))
    assert score_scene(sc, cv, "v1")["pdms"] == pytest.approx(1.0, abs=1e-6)
