"""Roll the ego forward from its true state, tracking each reference (PDM simulator).

The loop is closed: each step's command needs the state the previous step produced, so
the 40 steps run in order. What does not depend on the state (the fitted velocity and
curvature profiles, the reference poses with their sines and cosines, the per-step
target speed and curvature window, the stop test on the reference) is computed once,
for every rollout and step together (`BatchLQRTracker.schedule`). Each step is then a
few hundred float operations on one rollout: done as numpy calls on (B,) arrays it cost
~130 calls of ~1 us each per step whatever B is, so the step runs on Python floats.

The step is `BatchLQRTracker.command` followed by `motion.propagate` operation for
operation, in the same order, so every state is bit-identical to the batched numpy form
(tests/pdm/test_exactness.py): IEEE +, -, *, / and `%` give the same double in Python
and numpy; sin, cos and tan are numpy's own (called on the float); the horizon sums use
numpy's pairwise summation order (`_hsum`) and its cumulative sums.

As NAVSIM's PDM simulator: the tracker's discretisation is the 0.1 s of the sampling,
while the bicycle integrates over the difference of two microsecond time points in
seconds, `TimePoint(100000).time_s` = 0.09999999999999999 s (`BICYCLE_STEP_S`).
"""

from __future__ import annotations

import math

import numpy as np

from base.errors import UserError
from drive.pdm.inputs import SIM_DT_S, SIMULATIONS, EgoState, VehicleParams
from drive.pdm.motion import BicycleConfig
from drive.pdm.tracker import BatchLQRTracker, TrackerConfig

_PI = math.pi
_TWO_PI = 2 * math.pi

BICYCLE_STEP_S = int(SIM_DT_S * 1e6) * 1e-6


def tracker_config(simulation: str) -> TrackerConfig:
    """SIMULATIONS (drive/pdm/inputs.py): "navsim", NAVSIM's simulation with its tracker's
    least-squares fit (the default: scores comparable with NAVSIM's leaderboards), or
    "nuplan_lqr", the same with the fit as nuPlan meant it (drive/pdm/tracker.py)."""
    if simulation not in SIMULATIONS:
        raise UserError(f"simulation: {simulation!r} is not one of {', '.join(SIMULATIONS)}")
    return TrackerConfig(fit="navsim" if simulation == "navsim" else "nuplan")


def simulate(
    reference: np.ndarray,
    ego: EgoState,
    vehicle: VehicleParams,
    tracker: TrackerConfig | None = None,
    bicycle: BicycleConfig = BicycleConfig(),
    *,
    simulation: str = "navsim",
    step_s: float = BICYCLE_STEP_S,
) -> np.ndarray:
    """reference (B, T, 11) global reference states -> (B, T, 11) simulated states, with
    the tracker of `simulation` unless `tracker` is given.

    Rollouts are independent: a row's states do not depend on the other rows.
    """
    reference = np.asarray(reference, dtype=np.float64)
    b, t, _ = reference.shape
    out = np.empty_like(reference)
    out[:, 0] = ego.to_array()
    if t < 2 or b == 0:
        return out
    tracker = tracker or tracker_config(simulation)
    lqr = BatchLQRTracker(reference, vehicle.wheelbase, tracker)
    start = out[0, 0].tolist()
    for i, schedule in enumerate(lqr.schedule()):
        out[i] = _rollout(start, schedule, tracker, bicycle, vehicle.wheelbase, step_s)
    return out


def _pv(x: float) -> float:
    """drive.pdm.geometry.principal_value on a float (Python's float % is numpy's remainder)."""
    return (x + _PI) % _TWO_PI - _PI


def _pairwise(a: list[float], lo: int, n: int) -> float:
    """numpy's pairwise sum of a[lo:lo + n] (loops_utils.h: 8 accumulators up to 128)."""
    if n < 8:
        res = 0.0
        for i in range(lo, lo + n):
            res += a[i]
        return res
    if n <= 128:
        r0, r1, r2, r3, r4, r5, r6, r7 = a[lo : lo + 8]
        i, stop = lo + 8, lo + n - n % 8
        while i < stop:
            r0 += a[i]
            r1 += a[i + 1]
            r2 += a[i + 2]
            r3 += a[i + 3]
            r4 += a[i + 4]
            r5 += a[i + 5]
            r6 += a[i + 6]
            r7 += a[i + 7]
            i += 8
        res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
        while i < lo + n:
            res += a[i]
            i += 1
        return res
    n2 = n // 2
    n2 -= n2 % 8
    return _pairwise(a, lo, n2) + _pairwise(a, lo + n2, n - n2)


def _hsum(a: list[float]) -> float:
    """`x.sum(axis=-1)` of one row: the reduction starts from the identity 0.0."""
    if 8 <= len(a) < 16:  # the 10-step horizon: one block of 8, then the rest in turn
        res = ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]))
        for i in range(8, len(a)):
            res += a[i]
        return 0.0 + res
    return 0.0 + _pairwise(a, 0, len(a))


def _rollout(
    start: list[float], schedule: tuple, cfg: TrackerConfig, bicycle: BicycleConfig, wheelbase: float, dt: float
) -> list[list[float]]:
    """One rollout: the states at every step, as lists of the 11 state fields."""
    ref_x, ref_y, ref_h, ref_sin, ref_cos, v_ref, kappa, ref_stops = schedule
    dt_t, horizon = cfg.dt, cfg.horizon
    b_lon = horizon * dt_t
    k_lon = -(b_lon * cfg.q_longitudinal) / (b_lon * cfg.q_longitudinal * b_lon + cfg.r_longitudinal)
    steps_f = [float(j) for j in range(horizon)]
    b2_before = [dt_t * j for j in steps_f]
    q0, q1, q2 = cfg.q_lateral
    b2 = dt_t * horizon
    b2q2 = b2 * q2
    b2q2b2 = b2q2 * b2
    r_lat = cfg.r_lateral
    stop_v, stop_gain = cfg.stopping_velocity, -cfg.stopping_gain
    k_acc = dt / (dt + bicycle.accel_time_constant)
    k_steer = dt / (dt + bicycle.steering_time_constant)
    s_max = bicycle.max_steering_angle
    s_min = -s_max
    cos, sin, tan = np.cos, np.sin, np.tan

    x, y, h, v, _, ax, _, steer, _, yaw_rate, _ = start
    rows = [start]
    tan_steer = float(tan(steer))
    for s in range(len(ref_x)):
        # ---- tracker (BatchLQRTracker.command)
        dx, dy = x - ref_x[s], y - ref_y[s]
        lat_err = -dx * ref_sin[s] + dy * ref_cos[s]
        head_err = _pv(h - ref_h[s])
        dv_ref = v - v_ref[s]
        accel_cmd = k_lon * dv_ref
        acc_dt = accel_cmd * dt_t
        # Lateral LQR over the horizon (BatchLQRTracker._lateral): the terms of each step
        # j, their running sums (np.cumsum) and the products with the sums before j.
        k_s = kappa[s]
        a, c, b, g, ac, ab, ag = [], [], [], [], [], [], []
        run_c = run_b = run_g = 0.0
        for j in range(horizon):
            vp = v + acc_dt * steps_f[j]
            aj = vp * dt_t
            cj = aj / wheelbase
            gj = (-vp * k_s[j]) * dt_t
            bj = cj * b2_before[j]
            if j:
                run_c, run_b, run_g = run_c + cj, run_b + bj, run_g + gj
            else:
                run_c, run_b, run_g = cj, bj, gj
            a.append(aj)
            c.append(cj)
            b.append(bj)
            g.append(gj)
            ac.append(aj * (run_c - cj))
            ab.append(aj * (run_b - bj))
            ag.append(aj * (run_g - gj))
        m01, m12, b1, g1 = _hsum(a), _hsum(c), _hsum(b), _hsum(g)
        m02, b0, g0 = _hsum(ac), _hsum(ab), _hsum(ag)
        e0 = lat_err + m01 * head_err + m02 * steer + g0
        e1 = _pv(head_err + m12 * steer + g1)
        e2 = _pv(steer)
        b0q0, b1q1 = b0 * q0, b1 * q1
        num = b0q0 * e0 + b1q1 * e1 + b2q2 * e2
        den = b0q0 * b0 + b1q1 * b1 + b2q2b2 + r_lat
        steer_rate_cmd = -num / den
        if ref_stops[s] and v <= stop_v:
            accel_cmd = stop_gain * dv_ref
            steer_rate_cmd = 0.0
        # ---- kinematic bicycle (motion.propagate)
        accel = ax + k_acc * (accel_cmd - ax)
        ideal_steer = steer + dt * steer_rate_cmd
        new_steer = steer + k_steer * (ideal_steer - steer)
        steer_rate = (new_steer - steer) / dt
        dist = dt * v
        x, y, h = x + dist * float(cos(h)), y + dist * float(sin(h)), _pv(h + dist * tan_steer / wheelbase)
        v = v + dt * accel
        steer = steer + dt * steer_rate
        steer = s_min if steer < s_min else (s_max if steer > s_max else steer)
        tan_steer = float(tan(steer))
        new_yaw_rate = v * tan_steer / wheelbase
        yaw_acc = (new_yaw_rate - yaw_rate) / dt
        yaw_rate, ax = new_yaw_rate, accel
        rows.append([x, y, h, v, 0.0, ax, 0.0, steer, steer_rate, yaw_rate, yaw_acc])
    return rows
