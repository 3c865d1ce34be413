"""Comfort bounds, filters and the history used by HC."""

import numpy as np
import pytest
from scipy.signal import savgol_filter

from drive.pdm import EgoHistory
from drive.pdm.comfort import _smooth, comfort_v1, history_comfort, history_states


@pytest.mark.parametrize("window,poly,deriv", [(41, 2, 0), (8, 2, 0), (15, 2, 1), (5, 3, 2), (5, 2, 1)])
def test_smoothing_equals_scipy_savgol(window, poly, deriv):
    x = np.random.default_rng(1).normal(size=(3, 41))
    expect = savgol_filter(x, window, poly, deriv=deriv, delta=0.1, mode="interp", axis=-1)
    np.testing.assert_allclose(_smooth(x, window, poly, deriv, 0.1), expect, atol=1e-10)


def _const_accel(ax, n=41):
    s = np.zeros((1, n, 11))
    s[..., 5] = ax
    return s


@pytest.mark.parametrize("ax,ok", [(-4.0, 1.0), (-4.05, 0.0), (2.39, 1.0), (2.40, 0.0), (0.0, 1.0)])
def test_longitudinal_bounds_are_strict(ax, ok):
    assert comfort_v1(_const_accel(ax))[0] == ok


def test_yaw_rate_bound():
    s = np.zeros((2, 41, 11))
    t = np.arange(41) * 0.1
    s[0, :, 2] = 0.9 * t  # 0.9 rad/s: inside 0.95
    s[1, :, 2] = 1.0 * t
    assert list(comfort_v1(s)) == [1.0, 0.0]


def test_history_resampling_and_hc():
    times = np.array([-1.5, -1.0, -0.5, 0.0])
    st = np.zeros((4, 11))
    st[:, 0] = 10.0 * times
    st[:, 3] = 10.0
    hist = history_states(EgoHistory(times, st))
    assert hist.shape == (14, 11)
    np.testing.assert_allclose(hist[:, 0], 10.0 * (-1.5 + 0.1 * np.arange(14)), atol=1e-9)
    sim = _const_accel(0.0)
    assert history_comfort(sim, EgoHistory(times, st), 1.461)[0] == 1.0
    harsh = st.copy()
    harsh[:, 6] = 5.0  # logged lateral acceleration above 4.89: only the history can break it
    assert history_comfort(sim, EgoHistory(times, harsh), 1.461)[0] == 0.0
    assert history_comfort(sim, None, 1.461)[0] == 1.0


def test_the_reports_ec_signals_are_the_bounds_extended_comfort_checks():
    from dataclasses import fields

    from drive.pdm.comfort import ExtendedComfortBounds, extended_comfort
    from drive.report.metrics import EC_SIGNALS

    states = np.zeros((41, 11))
    _, rms = extended_comfort(states, states, 0.5)
    assert tuple(rms) == EC_SIGNALS == tuple(f.name for f in fields(ExtendedComfortBounds))
