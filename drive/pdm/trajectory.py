"""A planned trajectory -> the 41 global reference states the tracker follows.

As NAVSIM (`transform_trajectory`, `get_trajectory_as_array`), on microsecond time
points: the rear-axle-frame poses are made global and stamped
`int((t0_s + interval + k * interval) * 1e6)` with t0_s = t0_us * 1e-6, the true current
state is prepended at t0_us, and the states are interpolated linearly (heading
unwrapped, then wrapped) at `int((t0_s + k * 0.1) * 1e6)`, clipped to the plan's span
(the last pose is held if the plan is shorter than 4 s). The float arithmetic on
absolute seconds and the truncation move a time point by a microsecond now and then, as
they do in NAVSIM.
"""

from __future__ import annotations

import numpy as np

from drive.pdm.geometry import local_to_global, principal_value
from drive.pdm.inputs import N_STATE, SIM_DT_S, SIM_STEPS, EgoState, SceneInputError


def reference_states(
    plan: np.ndarray, interval_s: float, ego: EgoState, t0_us: int = 0, steps: int = SIM_STEPS
) -> np.ndarray:
    """(N, 3) rear-axle-frame poses at interval_s, 2 interval_s, ... -> (steps, 11)."""
    plan = np.asarray(plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 3 or len(plan) < 1:
        raise SceneInputError(f"trajectory: expected an (N, 3) array of (x, y, heading), got shape {plan.shape}")
    if not np.isfinite(plan).all():
        raise SceneInputError("trajectory: contains NaN or infinite values")
    start = ego.to_array()
    interval_s = float(interval_s)
    t0_s = t0_us * 1e-6
    stamps = np.arange(0.0, len(plan) * interval_s, interval_s) + interval_s + t0_s
    knots_us = np.concatenate([[t0_us], _truncated_us(stamps)[: len(plan)]]).astype(np.float64)
    poses = np.concatenate([start[None, :3], local_to_global(plan, start[:3])], axis=0)[: len(knots_us)]
    poses[:, 2] = np.unwrap(poses[:, 2])
    query_s = np.arange(0.0, (steps - 1) * SIM_DT_S + SIM_DT_S, SIM_DT_S)[:steps] + t0_s
    query_us = np.clip(_truncated_us(query_s), knots_us[0], knots_us[-1])
    out = np.zeros((steps, N_STATE))
    out[:, :3] = _linear(knots_us, poses, query_us)
    out[:, 2] = principal_value(out[:, 2])
    # The t0 row holds the current dynamics; the tracker reads only the poses of the rest.
    out[0, 3:] = start[3:]
    return out


def _truncated_us(times_s: np.ndarray) -> np.ndarray:
    """`int(t * 1e6)` of each time (truncation toward zero), as float64 microseconds."""
    return np.trunc(times_s * 1e6)


def _linear(x: np.ndarray, y: np.ndarray, x_new: np.ndarray) -> np.ndarray:
    """scipy's `interp1d(x, y, axis=0)(x_new)` (linear), operation for operation: the
    segment from a left-sided search, slope (y_hi - y_lo) / (x_hi - x_lo) times
    (x_new - x_lo) plus y_lo (tests/pdm/test_navsim_simulation.py checks the bits)."""
    hi = np.clip(np.searchsorted(x, x_new), 1, len(x) - 1)
    lo = hi - 1
    slope = (y[hi] - y[lo]) / (x[hi] - x[lo])[:, None]
    return slope * (x_new - x[lo])[:, None] + y[lo]
