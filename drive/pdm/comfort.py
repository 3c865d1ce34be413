"""Comfort: C (v1), history comfort HC (v2) and two-frame extended comfort EC (v2).

Signals are Savitzky-Golay smoothed (scipy, mode "interp") and rounded to 8 decimals;
C and HC require every sample strictly inside the bounds.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.signal import savgol_filter

from drive.pdm.inputs import EgoHistory, SceneInputError
from drive.pdm.motion import AX, AY, YAW_ACC, YAW_RATE, H

DECIMALS = 8


@dataclass(frozen=True)
class ComfortBounds:
    min_lon_accel: float = -4.05
    max_lon_accel: float = 2.40
    max_abs_lat_accel: float = 4.89
    max_abs_jerk: float = 8.37
    max_abs_lon_jerk: float = 4.13
    max_abs_yaw_accel: float = 1.93
    max_abs_yaw_rate: float = 0.95


@dataclass(frozen=True)
class ExtendedComfortBounds:
    acceleration: float = 0.7
    jerk: float = 0.5
    yaw_rate: float = 0.1
    yaw_accel: float = 0.1


@lru_cache(maxsize=64)
def _savgol_operator(n: int, window: int, poly: int, deriv: int, delta: float) -> np.ndarray:
    # The filter (edges included) is linear in its input: apply it to the identity once.
    op = savgol_filter(np.eye(n), window_length=window, polyorder=poly, deriv=deriv, delta=delta, axis=0, mode="interp")
    return np.ascontiguousarray(op.T)  # row signals: y = x @ op.T


def _smooth(x: np.ndarray, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> np.ndarray:
    n = x.shape[-1]
    window = min(window, n)
    poly = min(poly, window - 1)
    return x @ _savgol_operator(n, window, poly, deriv, float(delta))


def _acceleration(a: np.ndarray, window: int) -> np.ndarray:
    return np.round(_smooth(a, window, 2), DECIMALS)


def _jerk(a: np.ndarray, window: int, dt: float) -> np.ndarray:
    # The acceleration is first smoothed with window 8, then differentiated.
    return np.round(_smooth(_acceleration(a, 8), window, 2, deriv=1, delta=dt), DECIMALS)


def _yaw_rate(heading: np.ndarray, dt: float) -> np.ndarray:
    return np.round(_smooth(np.unwrap(heading, axis=-1), 5, 2, deriv=1, delta=dt), DECIMALS)


def _yaw_accel(heading: np.ndarray, dt: float, poly: int = 3) -> np.ndarray:
    return np.round(_smooth(np.unwrap(heading, axis=-1), 5, poly, deriv=2, delta=dt), DECIMALS)


def _within(lon_acc, lat_acc, jerk, lon_jerk, yaw_acc, yaw_rate, b: ComfortBounds) -> np.ndarray:
    ok = (lon_acc > b.min_lon_accel) & (lon_acc < b.max_lon_accel)
    ok &= np.abs(lat_acc) < b.max_abs_lat_accel
    ok &= np.abs(jerk) < b.max_abs_jerk
    ok &= np.abs(lon_jerk) < b.max_abs_lon_jerk
    ok &= np.abs(yaw_acc) < b.max_abs_yaw_accel
    ok &= np.abs(yaw_rate) < b.max_abs_yaw_rate
    return ok.all(axis=-1).astype(np.float64)


def comfort_v1(states: np.ndarray, dt: float = 0.1, bounds: ComfortBounds = ComfortBounds()) -> np.ndarray:
    """C per proposal on (..., P, T, 11) simulated states: accelerations smoothed over the horizon.

    The filters are matrix products over the P rows scored together; a single row takes
    another BLAS path (a vector product) whose last bits can differ, so a plan scored
    with PDM-Closed is filtered as the pair (2, T), as NAVSIM scores them.
    """
    t = states.shape[-2]
    ax, ay, h = states[..., AX], states[..., AY], states[..., H]
    mag = np.hypot(ax, ay)
    return _within(
        _acceleration(ax, t),
        _acceleration(ay, t),
        _jerk(mag, t, dt),
        _jerk(ax, t, dt),
        _yaw_accel(h, dt),
        _yaw_rate(h, dt),
        bounds,
    )


def history_states(past: EgoHistory, dt: float = 0.1) -> np.ndarray:
    """Logged past resampled every dt from its first time, last sample dropped.

    As NAVSIM's `_calculate_history_comfort`: `arange(start_us, end_us, dt_us)[:-1]` in
    integer microseconds, i.e. ceil(span / dt) - 1 states: 14 for -1.5..0 s, but 15 for a
    span of 1.500012 s.
    """
    start_us, end_us = (int(round(float(t) * 1e6)) for t in (past.times_s[0], past.times_s[-1]))
    times = np.arange(start_us, end_us, int(round(dt * 1e6)), dtype=np.int64)[:-1] / 1e6
    out = np.empty((len(times), past.states.shape[1]))
    for j in range(past.states.shape[1]):
        col = np.unwrap(past.states[:, j]) if j == H else past.states[:, j]
        out[:, j] = np.interp(times, past.times_s, col)
    return out


def history_comfort(
    states: np.ndarray,
    past: EgoHistory | None,
    rear_axle_to_center: float,
    dt: float = 0.1,
    bounds: ComfortBounds = ComfortBounds(),
) -> np.ndarray:
    """HC per proposal of (..., P, T, 11) states: comfort over the logged past followed by
    the simulated states."""
    if past is None:
        return np.ones(states.shape[:-2])
    hist = history_states(past, dt)
    full = np.concatenate([np.broadcast_to(hist, states.shape[:-2] + hist.shape), states], axis=-2)
    ax, ay, h = full[..., AX], full[..., AY], full[..., H]
    # Longitudinal acceleration moved from the rear axle to the vehicle centre.
    ax_c = ax + rear_axle_to_center * (full[..., YAW_RATE] ** 2 + full[..., YAW_ACC])
    mag = np.hypot(ax, ay)
    return _within(
        _acceleration(ax_c, 8),
        _acceleration(ay, 8),
        _jerk(mag, 15, dt),
        _jerk(ax_c, 15, dt),
        _yaw_accel(h, dt),
        _yaw_rate(h, dt),
        bounds,
    )


def _ec_signals(states: np.ndarray, dt: float) -> tuple[np.ndarray, ...]:
    mag = np.hypot(states[..., AX], states[..., AY])
    h = states[..., H]
    return _acceleration(mag, 8), _jerk(mag, 15, dt), _yaw_rate(h, dt), _yaw_accel(h, dt, poly=2)


def extended_comfort(
    current: np.ndarray,
    previous: np.ndarray,
    frame_dt_s: float,
    dt: float = 0.1,
    bounds: ExtendedComfortBounds = ExtendedComfortBounds(),
) -> tuple[float, dict[str, float]]:
    """EC between the simulated plan now (T, 11) and the one made frame_dt_s earlier.

    The overlap is `current[:-k]` against `previous[k:]`, k = round(frame_dt_s / dt).
    Returns the score (0 or 1) and the RMS difference of each signal.
    """
    if not 0.0 < frame_dt_s < 0.55:
        raise SceneInputError(f"extended comfort: frames {frame_dt_s:.3f} s apart, need 0 < dt < 0.55 s")
    k = int(round(frame_dt_s / dt))
    if k < 1 or k >= len(current):
        raise SceneInputError(f"extended comfort: frames {frame_dt_s:.3f} s apart give no overlap")
    cur, prev = _ec_signals(current[:-k], dt), _ec_signals(previous[k:], dt)
    names = ("acceleration", "jerk", "yaw_rate", "yaw_accel")
    rms = {n: float(np.sqrt(np.mean((c - p) ** 2))) for n, c, p in zip(names, cur, prev)}
    ok = all(rms[n] <= getattr(bounds, n) for n in names)
    return (1.0 if ok else 0.0), rms
