"""Crafted scenes: each sub-metric fires on the situation it exists for."""

import numpy as np
import pytest

from drive.pdm import aggregate, constant_velocity, score_scene
from drive.pdm.crafted import AgentSpec, straight_road

T = 0.5 * np.arange(1, 9)


def plan(x, y=0.0, h=0.0):
    return np.stack([np.broadcast_to(x, (8,)), np.broadcast_to(y, (8,)), np.broadcast_to(h, (8,))], 1).astype(float)


@pytest.fixture(scope="module")
def clean():
    return straight_road()


def test_human_on_clean_scene_scores_one(clean):
    v1 = score_scene(clean, clean.human_future, "v1")
    assert v1["pdms"] == pytest.approx(1.0, abs=1e-6)
    assert v1["progress_m"] == pytest.approx(40.0, abs=1e-6)
    prev = straight_road(timestamp_s=-0.5)
    v2 = score_scene(clean, clean.human_future, "v2", previous=(prev, prev.human_future))
    assert v2["ec"] == 1.0 and v2["hc"] == 1.0
    assert v2["epdms"] == pytest.approx(1.0, abs=1e-6)


def test_collision_ahead_nc_zero():
    sc = straight_road(agents=[AgentSpec("car", 25.0, 0.0)])
    r = score_scene(sc, constant_velocity(sc), "v1")
    assert r["nc"] == 0.0 and r["ttc"] == 0.0 and r["ep"] == 0.0 and r["pdms"] == 0.0
    r2 = score_scene(sc, constant_velocity(sc), "v2", human_filter=False)
    assert r2["nc"] == 0.0 and r2["epdms"] == 0.0


def test_static_object_costs_half():
    sc = straight_road(agents=[AgentSpec("cone", 25.0, 0.0, category="traffic_cone", length=0.5, width=0.5)])
    r = score_scene(sc, constant_velocity(sc), "v1")
    assert r["nc"] == 0.5
    assert r["pdms"] == pytest.approx(0.5 * (5 * r["ttc"] + 5 * r["ep"] + 2 * r["c"]) / 12)


def test_rear_ended_and_stopped_ego_not_at_fault():
    sc = straight_road(ego_speed=5.0, agents=[AgentSpec("car", -20.0, 0.0, speed=15.0)])
    r = score_scene(sc, constant_velocity(sc), "v1")
    # Not at fault for NC; TTC keeps its own ignore list and sees the car ahead of the
    # rear axle 0.9 s later (test_navsim_rules.py, rule 1).
    assert r["nc"] == 1.0 and r["ttc"] == 0.0
    sc = straight_road(ego_speed=0.0, agents=[AgentSpec("car", -10.0, 0.0, speed=10.0)])
    assert score_scene(sc, np.zeros((8, 3)), "v1")["nc"] == 1.0


def test_lateral_contact_at_fault_only_across_lanes():
    side = straight_road(agents=[AgentSpec("car", 1.461, 2.2, speed=10.0)])  # grazes the ego's side
    assert score_scene(side, constant_velocity(side), "v1")["nc"] == 1.0
    sc = straight_road(agents=[AgentSpec("car", 1.461, 2.9, speed=10.0)])
    assert score_scene(sc, constant_velocity(sc), "v1")["nc"] == 1.0  # no contact
    drift = score_scene(sc, plan(10 * T, 0.8), "v1")  # straddles both lanes into its side
    assert drift["nc"] == 0.0


def test_late_braking_ttc_zero_without_collision():
    sc = straight_road(agents=[AgentSpec("car", 33.0, 0.0)])
    tb = np.minimum(np.maximum(T - 2.0, 0.0), 1.25)
    x = np.minimum(T, 2.0) * 10.0 + 10.0 * tb - 4.0 * tb**2
    r = score_scene(sc, plan(x), "v1")
    assert r["nc"] == 1.0 and r["ttc"] == 0.0
    far = straight_road(agents=[AgentSpec("car", 36.0, 0.0)])
    assert score_scene(far, plan(x), "v1")["ttc"] == 1.0


def test_leaving_the_road_dac_zero(clean):
    r = score_scene(clean, plan(10 * T, -1.5 * T, -0.3), "v2", human_filter=False)
    assert r["dac"] == 0.0 and r["epdms"] == 0.0
    assert score_scene(clean, plan(10 * T, -1.5 * T, -0.3), "v1")["pdms"] == 0.0


def test_red_light_tlc_zero():
    red = straight_road(intersection_x=20.0, red_from_step=0)
    r = score_scene(red, constant_velocity(red), "v2", human_filter=False)
    assert r["tlc"] == 0.0 and r["epdms"] == 0.0
    green = straight_road(intersection_x=20.0)
    assert score_scene(green, constant_velocity(green), "v2")["tlc"] == 1.0
    late = straight_road(intersection_x=60.0, red_from_step=0)  # the ego never reaches it
    assert score_scene(late, constant_velocity(late), "v2", human_filter=False)["tlc"] == 1.0


@pytest.mark.parametrize("speed,expected", [(8.0, 0.0), (3.0, 0.5), (1.0, 1.0)])
def test_oncoming_lane_ddc(speed, expected):
    sc = straight_road(ego_speed=speed, ego_y=3.5)
    r = score_scene(sc, constant_velocity(sc), "v2", human_filter=False)
    assert r["ddc"] == expected
    assert r["epdms"] <= expected + 1e-9


def test_ddc_intersection_exclusion_is_v2_only():
    sc = straight_road(ego_speed=2.0, ego_y=3.5, intersection_x=-10.0)  # oncoming, inside a junction
    assert score_scene(sc, constant_velocity(sc), "v1")["ddc"] == 0.5
    assert score_scene(sc, constant_velocity(sc), "v2", human_filter=False)["ddc"] == 1.0


def test_jerky_plan_comfort_zero(clean):
    stop_go = plan(np.array([5, 5, 15, 15, 25, 25, 35, 35.0]))
    assert score_scene(clean, stop_go, "v1")["c"] == 0.0
    assert score_scene(clean, stop_go, "v2")["hc"] == 0.0
    assert score_scene(clean, clean.human_future, "v1")["c"] == 1.0


def test_drifting_off_centreline_lk_zero(clean):
    r = score_scene(clean, plan(10 * T, 0.8), "v2")
    assert r["lk"] == 0.0 and r["dac"] == 1.0
    # EC is NaN without a previous frame: LK's 2 of the remaining 14 weight units are lost.
    assert r["epdms"] == pytest.approx((5 * r["ep"] + 5 * r["ttc"] + 2 * r["hc"]) / 14, abs=1e-9)
    assert score_scene(clean, plan(10 * T, 0.3), "v2")["lk"] == 1.0


def test_extended_comfort_against_previous_frame(clean):
    prev = straight_road(timestamp_s=-0.5)
    smooth = score_scene(clean, clean.human_future, "v2", previous=(prev, prev.human_future))
    jerky = score_scene(
        clean, plan(np.array([5, 5, 15, 15, 25, 25, 35, 35.0])), "v2", previous=(prev, prev.human_future)
    )
    assert smooth["ec"] == 1.0 and jerky["ec"] == 0.0
    assert jerky["epdms"] < smooth["epdms"]


def test_human_filter_lifts_only_zeros():
    # The logged human drives into the stopped car too: the agent is not blamed for NC/TTC.
    car = straight_road(agents=[AgentSpec("car", 25.0, 0.0)])
    filtered = score_scene(car, constant_velocity(car), "v2")
    raw = score_scene(car, constant_velocity(car), "v2", human_filter=False)
    assert raw["nc"] == 0.0 and filtered["nc"] == 1.0 and filtered["ttc"] == 1.0
    assert filtered["epdms"] > raw["epdms"]
    # A cone costs the human 0.5, which is never filtered.
    cone = straight_road(agents=[AgentSpec("cone", 25.0, 0.0, category="traffic_cone", length=0.5, width=0.5)])
    assert score_scene(cone, constant_velocity(cone), "v2")["nc"] == 0.5
    # v1 has no filter.
    assert score_scene(car, constant_velocity(car), "v1")["nc"] == 0.0


def test_aggregate_scene_rows(clean):
    rows = [score_scene(clean, clean.human_future, "v1"), score_scene(clean, plan(10 * T, -1.5 * T, -0.3), "v1")]
    out = aggregate(rows)
    assert out["pdms"] == pytest.approx(0.5, abs=1e-6) and out["dac"] == 0.5


def test_v1_ttc_looks_past_four_seconds_when_observed():
    # A stopped car 5 m beyond the ego's 4 s front: only v1.1's 5 s observation reaches it.
    car = [AgentSpec("car", 44.049 + 5.0 + 2.25, 0.0)]
    long_obs = straight_road(agents=car, agent_steps=51)
    assert score_scene(long_obs, long_obs.human_future, "v1")["ttc"] == 0.0
    assert score_scene(long_obs, long_obs.human_future, "v2", human_filter=False)["ttc"] == 1.0
    short_obs = straight_road(agents=car)
    assert score_scene(short_obs, short_obs.human_future, "v1")["ttc"] == 1.0
