"""The simulator is NAVSIM's: its tracker's fit, its time points, its bicycle step.

tests/pdm/data/navsim_simulation.json holds NAVSIM's simulated states for crafted plans,
computed by NAVSIM's own code (`python -m ops.navsim_check.simulation --write-golden`,
which also compares 1,000 random plans); the other tests work NAVSIM's rules out by hand.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from drive.logs.vehicle import VehicleParams
from drive.pdm.inputs import EgoState
from drive.pdm.simulate import BICYCLE_STEP_S, simulate, tracker_config
from drive.pdm.tracker import _navsim_jerk_matrix, _velocity_regulariser, fit_velocity_profile
from drive.pdm.trajectory import reference_states

GOLDEN = json.loads((Path(__file__).parent / "data" / "navsim_simulation.json").read_text())


@pytest.mark.parametrize("name", sorted(GOLDEN))
def test_states_equal_navsims(name):
    case = GOLDEN[name]
    ego = EgoState.from_array(case["ego"])
    ref = reference_states(np.array(case["plan"]), case["interval_s"], ego, case["t0_us"])
    ours = simulate(ref[None], ego, VehicleParams())[0]
    np.testing.assert_allclose(ours, np.array(case["navsim_states"]), rtol=0, atol=1e-9)


def test_nuplan_fit_is_a_named_option_that_moves_the_states():
    case = GOLDEN["s_curve"]
    ego = EgoState.from_array(case["ego"])
    ref = reference_states(np.array(case["plan"]), case["interval_s"], ego, case["t0_us"])
    nuplan = simulate(ref[None], ego, VehicleParams(), simulation="nuplan_lqr")[0]
    assert np.abs(nuplan[:, :2] - np.array(case["navsim_states"])[:, :2]).max() > 1e-3
    with pytest.raises(Exception, match="simulation: 'exact' is not one of navsim, nuplan_lqr"):
        tracker_config("exact")


def test_navsims_jerk_matrix_keeps_one_plus_one():
    # NAVSIM writes +1 above the diagonal, then -1 over the block [:, :-1], which erases
    # every +1 but the last row's: R penalises a_1 .. a_3 themselves and a_4 - a_3 once.
    expected = np.array(
        [
            [0, -1, 0, 0, 0, 0],
            [0, 0, -1, 0, 0, 0],
            [0, 0, 0, -1, 0, 0],
            [0, 0, 0, 0, -1, 1],
        ],
        dtype=float,
    )
    np.testing.assert_array_equal(_navsim_jerk_matrix(6), expected)
    # nuPlan's: true first differences of the accelerations.
    diff = np.array([[0, -1, 1, 0, 0, 0], [0, 0, -1, 1, 0, 0], [0, 0, 0, -1, 1, 0], [0, 0, 0, 0, -1, 1]], float)
    np.testing.assert_allclose(_velocity_regulariser(6, 1.0), diff.T @ diff)


def test_navsim_fit_lets_a_constant_acceleration_shrink():
    # Speeds 5, 6, ..., 10 m/s (a constant 10 m/s^2): true differences cost nothing, so
    # nuPlan's fit recovers the profile; NAVSIM's penalises the accelerations themselves.
    t = 0.1 * np.arange(12)
    x = 5 * t + 5 * t**2
    poses = np.stack([x, 0 * t, 0 * t], 1)[None]
    nuplan = fit_velocity_profile(poses, tracker_config("nuplan_lqr"))[0]
    navsim = fit_velocity_profile(poses, tracker_config("navsim"))[0]
    np.testing.assert_allclose(nuplan, 5.5 + np.arange(11), atol=2e-3)
    assert np.abs(navsim - nuplan).max() > 1e-2


def test_bicycle_integrates_over_a_microsecond_difference():
    # NAVSIM: (TimePoint(t + 100000) - TimePoint(t)).time_s = 100000 * 1e-6.
    assert BICYCLE_STEP_S == 0.09999999999999999 and BICYCLE_STEP_S != 0.1
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    ref = reference_states(np.stack([10 * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1), 0.5, ego)
    states = simulate(ref[None], ego, VehicleParams())[0]
    assert states[1, 0] == 10.0 * BICYCLE_STEP_S  # one step at 10 m/s, heading 0


def test_time_points_are_truncated_microseconds():
    # At t0 = 1700000000050000 us, t0_s + 0.1 is 1700000000.1499999 s: NAVSIM's
    # int(t * 1e6) samples the plan at 99999 us, a microsecond early, and the reference
    # of a 10 m/s plan is 10 um short of 1 m.
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    plan = np.stack([10 * 0.5 * np.arange(1, 9), np.zeros(8), np.zeros(8)], 1)
    late = reference_states(plan, 0.5, ego, t0_us=1700000000050000)
    on_time = reference_states(plan, 0.5, ego, t0_us=0)
    assert on_time[1, 0] == pytest.approx(1.0, abs=1e-12)
    assert late[1, 0] == pytest.approx(0.99999, abs=1e-9)
    assert late[2, 0] == pytest.approx(2.0, abs=1e-9)


def test_footprint_rounds_as_nuplan():
    from drive.pdm.geometry import ego_points

    vehicle = VehicleParams()
    # nuPlan: half_length - rear_length; (front - rear) / 2 is 1.4610000000000003.
    assert vehicle.rear_axle_to_center == 1.461
    rng = np.random.default_rng(3)
    states = np.zeros((200, 11))
    states[:, :3] = rng.uniform([-300, -300, -np.pi], [300, 300, np.pi], (200, 3))
    pts = ego_points(states, vehicle)
    h = states[:, 2]
    center = states[:, :2] + np.stack([1.461 * np.cos(h), 1.461 * np.sin(h)], -1)
    hl, hw = 5.176 / 2.0, 2.297 / 2.0
    for k, (lon, lat) in enumerate([(hl, hw), (-hl, hw), (-hl, -hw), (hl, -hw)]):
        navsim = center + np.stack(
            [lat * np.cos(h + np.pi / 2) + lon * np.cos(h), lat * np.sin(h + np.pi / 2) + lon * np.sin(h)], -1
        )
        np.testing.assert_array_equal(pts[:, k], navsim)
    # The plain rotation rounds differently for some of these poses: the test can tell.
    fwd_left = center + hl * np.stack([np.cos(h), np.sin(h)], -1) + hw * np.stack([-np.sin(h), np.cos(h)], -1)
    assert (fwd_left != pts[:, 0]).any()


def test_interpolation_is_scipys_to_the_bit():
    from scipy.interpolate import interp1d

    from drive.pdm.trajectory import _linear

    rng = np.random.default_rng(4)
    for _ in range(50):
        knots = np.concatenate([[0.0], np.cumsum(rng.integers(1, 600_000, 8))]).astype(float) + 1.7e15
        y = rng.normal(0, 50, (9, 3))
        query = np.clip(np.sort(rng.uniform(knots[0], knots[-1], 41)).round(), knots[0], knots[-1])
        query[0], query[-1] = knots[0], knots[-1]
        np.testing.assert_array_equal(_linear(knots, y, query), interp1d(knots, y, axis=0)(query))
        ints = knots.astype(np.int64)
        np.testing.assert_array_equal(_linear(knots, y, query), interp1d(ints, y, axis=0)(query.astype(np.int64)))
