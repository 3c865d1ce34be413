"""Plan preparation, LQR tracking and the bicycle model."""

import numpy as np
import pytest

from base.errors import UserError
from drive.pdm import EgoState, VehicleParams
from drive.pdm.motion import propagate
from drive.pdm.simulate import simulate
from drive.pdm.tracker import TrackerConfig, fit_curvature_profile, fit_velocity_profile
from drive.pdm.trajectory import reference_states

T = 0.5 * np.arange(1, 9)


def test_reference_is_global_and_interpolated():
    ego = EgoState(10.0, 5.0, np.pi / 2, 4.0)
    plan = np.stack([4.0 * T, np.zeros(8), np.zeros(8)], 1)  # straight ahead = +y globally
    ref = reference_states(plan, 0.5, ego)
    assert ref.shape == (41, 11)
    np.testing.assert_allclose(ref[:, 0], 10.0, atol=1e-12)
    np.testing.assert_allclose(ref[:, 1], 5.0 + 0.4 * np.arange(41), atol=1e-12)
    np.testing.assert_allclose(ref[:, 2], np.pi / 2, atol=1e-12)


def test_short_plan_holds_last_pose():
    ego = EgoState(0.0, 0.0, 0.0, 2.0)
    ref = reference_states(np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]]), 0.5, ego)
    assert ref[10, 0] == pytest.approx(2.0) and ref[40, 0] == pytest.approx(2.0)
    assert ref[5, 0] == pytest.approx(1.0)


def test_heading_interpolates_across_pi():
    ego = EgoState(0.0, 0.0, np.pi - 0.05, 0.0)
    ref = reference_states(np.array([[0.0, 0.0, 0.1]]), 0.5, ego)  # +0.1 rad: wraps past pi
    np.testing.assert_allclose(np.unwrap(ref[:6, 2]), np.pi - 0.05 + 0.02 * np.arange(6), atol=1e-9)
    assert ref[5, 2] == pytest.approx(-np.pi + 0.05)


@pytest.mark.parametrize("bad", [np.zeros((8, 2)), np.full((8, 3), np.nan), np.zeros((0, 3))])
def test_bad_trajectory(bad):
    with pytest.raises(UserError, match="trajectory"):
        reference_states(bad, 0.5, EgoState(0, 0, 0, 1.0))


def test_tracks_straight_constant_speed_exactly():
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    ref = reference_states(np.stack([10.0 * T, np.zeros(8), np.zeros(8)], 1), 0.5, ego)
    sim = simulate(ref[None], ego, VehicleParams())[0]
    np.testing.assert_allclose(sim[:, 0], ref[:, 0], atol=1e-6)
    np.testing.assert_allclose(sim[:, 1:3], 0.0, atol=1e-9)
    np.testing.assert_allclose(sim[:, 3], 10.0, atol=1e-6)


def test_profiles_of_a_circle():
    r, v = 30.0, 10.0
    th = v * np.arange(41) * 0.1 / r
    poses = np.stack([r * np.sin(th), r * (1 - np.cos(th)), th], -1)[None]
    cfg = TrackerConfig()
    vel = fit_velocity_profile(poses, cfg)
    kap = fit_curvature_profile(poses, vel, cfg)
    np.testing.assert_allclose(vel, v, rtol=5e-3)
    np.testing.assert_allclose(kap, 1 / r, rtol=5e-3)


def test_follows_a_curve_and_brakes_to_rest():
    ego = EgoState(0.0, 0.0, 0.0, 10.0)
    r = 40.0
    th = 10.0 * T / r
    plan = np.stack([r * np.sin(th), r * (1 - np.cos(th)), th], 1)
    stop = np.stack([np.minimum(10.0 * T, 12.0), np.zeros(8), np.zeros(8)], 1)
    refs = np.stack([reference_states(plan, 0.5, ego), reference_states(stop, 0.5, ego)])
    sim = simulate(refs, ego, VehicleParams())
    end_err = np.hypot(*(sim[0, -1, :2] - refs[0, -1, :2]))
    assert end_err < 1.5  # the tracker starts with a straight wheel and converges
    assert abs(sim[0, -1, 2] - th[-1]) < 0.05
    assert sim[1, -1, 3] < 0.5 and abs(sim[1, -1, 0] - 12.0) < 1.5
    # Deterministic: same inputs, bit-identical outputs.
    np.testing.assert_array_equal(sim, simulate(refs, ego, VehicleParams()))


def test_bicycle_lags_and_clips():
    s = np.zeros((1, 11))
    s[0, 3] = 5.0
    out = propagate(s, np.array([3.0]), np.array([100.0]), 0.1, 3.089)
    assert out[0, 5] == pytest.approx(3.0 * 0.1 / 0.3)  # first-order lag, 0.2 s
    assert out[0, 7] == pytest.approx(np.pi / 3)  # steering clipped
    assert out[0, 0] == pytest.approx(0.5) and out[0, 4] == 0.0 and out[0, 6] == 0.0
    assert out[0, 9] == pytest.approx(out[0, 3] * np.tan(np.pi / 3) / 3.089)


def _lateral_by_matrices(x0, v_prof, kappa, wheelbase, cfg):
    """The lateral LQR written with explicit 3x3 products, one proposal at a time."""
    out = []
    for i in range(len(x0)):
        a_h, b_h, g_h = np.eye(3), np.zeros(3), np.zeros(3)
        for v, k in zip(v_prof[i], kappa[i]):
            a_k = np.array([[1.0, v * cfg.dt, 0.0], [0.0, 1.0, v * cfg.dt / wheelbase], [0.0, 0.0, 1.0]])
            a_h = a_k @ a_h
            b_h = a_k @ b_h + np.array([0.0, 0.0, cfg.dt])
            g_h = a_k @ g_h + np.array([0.0, -v * k * cfg.dt, 0.0])
        err = a_h @ x0[i] + g_h
        q, r = np.diag(cfg.q_lateral), cfg.r_lateral
        out.append(float(-(b_h @ q @ err) / (b_h @ q @ b_h + r)))
    return np.array(out)


def test_lateral_lqr_matches_matrix_form():
    from drive.pdm.tracker import BatchLQRTracker

    rng = np.random.default_rng(3)
    ref = np.zeros((4, 41, 11))
    ref[..., 0] = np.arange(41) * 0.5
    tracker = BatchLQRTracker(ref, 3.089)
    x0 = rng.normal(scale=[0.5, 0.1, 0.05], size=(4, 3))
    v_prof = rng.uniform(0, 15, size=(4, 10))
    kappa = rng.normal(scale=0.02, size=(4, 10))
    np.testing.assert_allclose(
        tracker._lateral(x0, v_prof, kappa),
        _lateral_by_matrices(x0, v_prof, kappa, 3.089, tracker.cfg),
        rtol=1e-10,
        atol=1e-12,
    )
