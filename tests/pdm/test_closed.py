"""PDM-Closed (NAVSIM's IDM proposals, simulated and scored) and the constant-velocity planner.

The focused NAVSIM rules are pinned in test_closed_*.py; here: the planner as a whole on
`straight_road` (route centreline x in [-60, 200] on y = 0, ego at the origin heading
+x; the eastbound lane y in [-1.75, 1.75], the carriageway y in [-1.75, 5.25]).
"""

from dataclasses import replace

import numpy as np
import pytest

from drive.pdm import SceneInputs, constant_velocity, pdm_closed, score_scene, with_reference_states
from drive.pdm.closed import plan_pdm_closed, plan_pdm_closed_versions
from drive.pdm.crafted import AgentSpec, straight_road
from drive.pdm.scorer import SceneScorer


def test_fifteen_proposals_in_navsims_order():
    # Paths [centreline, 1 m right, 1 m left], 5 speeds each (0.2 .. 1.0 x the limit);
    # every proposal starts at the ego projected onto its path.
    plan = plan_pdm_closed(straight_road())
    assert plan.proposals.shape == (15, 41, 3) and plan.simulated.shape == (15, 41, 11)
    np.testing.assert_array_equal(plan.proposals[0:5, :, 1], 0.0)
    np.testing.assert_array_equal(plan.proposals[5:10, :, 1], -1.0)
    np.testing.assert_array_equal(plan.proposals[10:15, :, 1], 1.0)
    np.testing.assert_array_equal(plan.proposals[:, 0, 0], 0.0)
    # faster policy, further along: 0.2 x 10 m/s is the slowest
    assert np.all(np.diff(plan.proposals[0:5, -1, 0]) > 0)


def test_cruises_near_the_speed_limit_after_the_first_step_brake():
    plan = plan_pdm_closed(straight_road())  # limit = ego speed = 10 m/s
    assert plan.best == 4 and plan.speed_limit == 10.0 and plan.starting_lane == "east"
    assert plan.trajectory.shape == (8, 3)
    np.testing.assert_array_equal(plan.trajectory[:, 1:], 0.0)
    # NAVSIM's first IDM step reads an all-zero lead row and brakes at 3 m/s^2 (10 ->
    # 9.7 m/s), then accelerates back (exponent 10): below 5 m per 0.5 s, never 10 m/s.
    steps = np.diff(np.concatenate([[0.0], plan.trajectory[:, 0]]))
    assert np.all(steps < 5.0) and np.all(steps > 4.85)


def test_stops_behind_a_stopped_car():
    sc = straight_road(agents=[AgentSpec("car", 40.0, 0.0)])
    plan = plan_pdm_closed(sc)
    assert plan.reference[-1, 0] + sc.vehicle.rear_axle_to_front < 40.0 - 2.25
    r = score_scene(sc, plan.trajectory, "v1")
    assert r["nc"] == 1.0 and r["ttc"] == 1.0


def test_stops_for_a_red_light_on_route():
    sc = straight_road(intersection_x=30.0, red_from_step=0)
    plan = plan_pdm_closed(sc)
    assert plan.reference[-1, 0] + sc.vehicle.rear_axle_to_front < 30.0
    assert score_scene(sc, plan.trajectory, "v2", human_filter=False)["tlc"] == 1.0
    go = pdm_closed(straight_road(intersection_x=30.0))
    assert go[-1, 0] > 35.0


def test_versions_share_the_proposals_and_differ_in_the_rules():
    sc = straight_road(agents=[AgentSpec("car", 25.0, 0.0, speed=3.0)])
    both = plan_pdm_closed_versions(sc)
    for v in ("v1", "v2"):
        one = plan_pdm_closed(sc, v)
        assert one.best == both[v].best
        np.testing.assert_array_equal(one.reference, both[v].reference)
        np.testing.assert_array_equal(one.scores, both[v].scores)
    np.testing.assert_array_equal(both["v1"].proposals, both["v2"].proposals)
    assert not np.array_equal(both["v1"].scores, both["v2"].scores)


def test_metric_cache_keeps_each_versions_reference(tmp_path):
    sc = straight_road(agents=[AgentSpec("car", 25.0, 0.0, speed=3.0)])
    cached = with_reference_states(sc)
    planned = plan_pdm_closed_versions(sc)
    assert sorted(cached.pdm_closed_reference_states) == ["v1", "v2"]
    for v in ("v1", "v2"):
        np.testing.assert_array_equal(cached.pdm_closed_reference_states[v], planned[v].states)
    np.testing.assert_array_equal(cached.pdm_closed_trajectory, planned["v2"].trajectory)
    cached.save(tmp_path / "s.safetensors")
    back = SceneInputs.load(tmp_path / "s.safetensors")
    for v in ("v1", "v2"):
        np.testing.assert_array_equal(back.pdm_closed_reference_states[v], cached.pdm_closed_reference_states[v])
    # EP is normalised with the version's reference, cached or planned alike
    plan = constant_velocity(sc)
    for v in ("v1", "v2"):
        np.testing.assert_equal(
            score_scene(back, plan, v, human_filter=False), score_scene(sc, plan, v, human_filter=False)
        )
        scorer = SceneScorer(back)
        np.testing.assert_array_equal(scorer.normaliser_states(v), planned[v].states)


def test_reference_states_are_checked():
    sc = with_reference_states(straight_road())
    bad = dict(sc.pdm_closed_reference_states)
    bad["v1"] = bad["v1"].copy()
    bad["v1"][0, 0] += 1.0
    with pytest.raises(Exception, match="pdm_closed_reference_states.v1: the first state is not the ego state"):
        replace(sc, pdm_closed_reference_states=bad)
    with pytest.raises(Exception, match="pdm_closed_reference_states.v3: not a scoring version"):
        replace(sc, pdm_closed_reference_states={"v3": bad["v2"]})


def test_cached_reference_normalises_progress():
    sc = straight_road()
    human = sc.human_future  # 40 m
    half = sc.with_pdm_closed(np.stack([2.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1))  # 20 m
    double = sc.with_pdm_closed(np.stack([10.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1))  # 80 m
    assert score_scene(half, human, "v2")["ep"] == 1.0
    ep = score_scene(double, human, "v2")["ep"]
    assert 0.5 < ep < 0.65  # the 80 m reference is simulated too, so it lands short of 80 m
    # a plan set on a cached scene replaces NAVSIM's references
    assert with_reference_states(sc).with_pdm_closed(double.pdm_closed_trajectory).pdm_closed_reference_states is None


def test_constant_velocity():
    sc = straight_road(ego_speed=6.0)
    cv = constant_velocity(sc)
    np.testing.assert_allclose(cv, np.stack([3.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1))
    assert score_scene(sc, cv, "v1")["pdms"] == pytest.approx(1.0, abs=1e-6)
