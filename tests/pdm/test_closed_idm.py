"""PDM-Closed's IDM as NAVSIM steps it (NAVSIM `main` 0a380a9 and v1.1 alike:
`proposal/batch_idm_policy.py` `propagate`, `proposal/pdm_generator.py`
`_update_leading_agents`, `_update_idm_states`).

NAVSIM's step, for progress x, speed v and the lead row (x_lead, v_lead, rear) of step t:

    s* = 1 + 1.5 v + v (v - v_lead) / (2 sqrt(1.5 * 3.0))
    s  = max(x_lead - x - rear, 1)                      # the 1 m minimum gap clamps
    a  = clip(1.5 (1 - (v / target)^10 - (s* / s)^2), -3, 1.5)
    x' = x + 0.1 v,   v' = v + 0.1 a                    # old speed; v' is not clamped

The lead row is searched at even steps only; odd steps copy the row before, and the row
of step 0 is never written, so step 1 reads zeros: a stopped lead at arc length 0 and
s = max(-x, 1) = 1 m. With nothing ahead, the lead is the path's end, `rear` half the
ego's length (5.176 / 2 = 2.588 m).

Scenes are `straight_road`: the path is the route centreline x in [-60, 200] (length
260 m), the ego at x = 0, i.e. progress 60 m.
"""

import math

import numpy as np
import pytest

from drive.pdm.closed import PDMClosedConfig, _Generator, _paths, starting_lane
from drive.pdm.crafted import AgentSpec, straight_road
from drive.pdm.forecast import forecast

ROOT = 2 * math.sqrt(1.5 * 3.0)  # 4.242640687...


def _generator(sc, cfg=PDMClosedConfig()):
    _, limit = starting_lane(sc)
    return _Generator(sc, forecast(sc), _paths(sc, cfg), limit, cfg)


def test_first_step_reads_the_all_zero_lead_row():
    # 10 m/s, limit 10: step 1 has s = max(0 - 60 - 0, 1) = 1, s* = 1 + 15 + 100 / 4.243
    # = 39.57, a = 1.5 (1 - 1 - 1565.8) -> clipped to -3: every policy brakes, 10 -> 9.7.
    g = _generator(straight_road())
    g.run()
    np.testing.assert_array_equal(g.lead[:, 1], 0.0)
    np.testing.assert_array_equal(g.idm[:, 0], [[60.0, 10.0]] * 15)
    np.testing.assert_array_equal(g.idm[:, 1, 0], 61.0)  # 60 + 0.1 * 10: the old speed
    np.testing.assert_array_equal(g.idm[:, 1, 1], 10.0 + 0.1 * -3.0)  # 9.7


def test_exponent_ten_and_the_stopped_lead_at_the_end_of_the_path():
    # Step 2, fastest policy (target 10): the lead is the path's end, (260, 0, 2.588);
    # s = 260 - 61 - 2.588 = 196.412, s* = 1 + 14.55 + 94.09 / 4.243 = 37.7274,
    # a = 1.5 (1 - 0.97^10 - (37.7274 / 196.412)^2) = 1.5 (1 - 0.737424 - 0.036896)
    # = 0.338521, v = 9.7 + 0.0338521 = 9.7338521 (exponent 4 would give 9.7117).
    g = _generator(straight_road())
    g.run()
    np.testing.assert_array_equal(g.lead[:, 2], [[260.0, 0.0, 5.176 / 2]] * 15)
    np.testing.assert_array_equal(g.lead[:, 3], g.lead[:, 2])  # odd steps repeat the lead
    v, x = 10.0 + 0.1 * -3.0, 61.0
    s_star = 1.0 + v * 1.5 + (v * (v - 0.0)) / ROOT
    a = 1.5 * (1 - (v / 10.0) ** 10 - (s_star / (260.0 - x - 2.588)) ** 2)
    assert a == pytest.approx(0.338521, abs=1e-6)
    assert g.idm[4, 2, 0] == x + 0.1 * v
    assert g.idm[4, 2, 1] == pytest.approx(v + 0.1 * a, rel=1e-15)
    assert g.idm[4, 2, 1] == pytest.approx(9.7338521, abs=1e-7)


def test_proposals_stop_before_the_end_of_the_path():
    # Route centreline x in [-60, 30]: the path ends 30 m ahead, a stopped lead 2.588 m
    # behind its end; from 10 m/s every proposal stops short of it.
    g = _generator(straight_road(x_max=30.0))
    g.run()
    np.testing.assert_array_equal(g.lead[:, 2], [[90.0, 0.0, 2.588]] * 15)
    assert g.idm[:, 40, 0].max() < 90.0 - 2.588


def test_minimum_gap_clamps_the_gap():
    # Ego at rest, a stopped car 0.5 m ahead of its front bumper (centre x = 4.049 + 0.5
    # + 2.25). From step 2 the lead is the car at footprint distance 0.5:
    # s = max(60.5 - 60 - 0, 1) = 1, s* = 1 + 0 + 0 = 1, a = 1.5 (1 - 0 - 1) = 0 (with
    # the gap itself, 0.5 m, a would be -3). Step 1 (zero row): s = 1 too. Nothing moves.
    car = AgentSpec("car", 4.049 + 0.5 + 2.25, 0.0)
    g = _generator(straight_road(ego_speed=0.0, speed_limit=10.0, agents=[car]))
    g.run()
    assert g.lead[4, 2, 0] == pytest.approx(60.5, abs=1e-9)
    np.testing.assert_array_equal(g.idm[:, :41, 1], 0.0)
    np.testing.assert_array_equal(g.idm[:, :41, 0], g.idm[:, :1, 0].repeat(41, axis=1))


def test_speed_is_not_clamped_at_zero():
    # 0.2 m/s, limit 0.2 (target 0.2 for the fastest policy), step 1 (zero row):
    # s* = 1 + 0.3 + 0.04 / 4.243 = 1.309428, a = 1.5 (1 - 1 - 1.309428^2) = -2.571903,
    # v = 0.2 - 0.2571903 = -0.0571903: the ego reverses, and step 2 moves it back
    # (x = 60.02 - 0.00571903).
    g = _generator(straight_road(ego_speed=0.2))
    g.run()
    v0 = 0.2
    s_star = 1.0 + v0 * 1.5 + (v0 * (v0 - 0.0)) / ROOT
    a = 1.5 * (1 - (v0 / 0.2) ** 10 - (s_star / 1.0) ** 2)
    assert g.idm[4, 1, 1] == v0 + 0.1 * a
    assert g.idm[4, 1, 1] == pytest.approx(-0.0571903, abs=1e-7)
    assert g.idm[4, 1, 0] == 60.0 + 0.1 * v0
    assert g.idm[4, 2, 0] == g.idm[4, 1, 0] + 0.1 * g.idm[4, 1, 1]
    assert g.idm[4, 2, 0] < g.idm[4, 1, 0]
