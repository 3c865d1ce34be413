"""A planned trajectory -> the 41 global reference states the tracker follows.

As NAVSIM: the rear-axle-frame poses are made global at t0 + k*interval, the true
current state is prepended, and the result is sampled every 0.1 s over 0..4 s by linear
interpolation (heading unwrapped), holding the last pose if the plan is shorter.
"""

from __future__ import annotations

import numpy as np

from drive.pdm.geometry import local_to_global, principal_value
from drive.pdm.inputs import N_STATE, SIM_DT_S, SIM_STEPS, EgoState, SceneInputError


def reference_states(plan: np.ndarray, interval_s: float, ego: EgoState, steps: int = SIM_STEPS) -> np.ndarray:
    plan = np.asarray(plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[1] != 3 or len(plan) < 1:
        raise SceneInputError(f"trajectory: expected an (N, 3) array of (x, y, heading), got shape {plan.shape}")
    if not np.isfinite(plan).all():
        raise SceneInputError("trajectory: contains NaN or infinite values")
    start = ego.to_array()
    poses = np.concatenate([start[None, :3], local_to_global(plan, start[:3])], axis=0)
    knots = np.arange(len(poses)) * float(interval_s)
    times = np.minimum(np.arange(steps) * SIM_DT_S, knots[-1])
    heading = np.unwrap(poses[:, 2])
    out = np.zeros((steps, N_STATE))
    out[:, 0] = np.interp(times, knots, poses[:, 0])
    out[:, 1] = np.interp(times, knots, poses[:, 1])
    out[:, 2] = principal_value(np.interp(times, knots, heading))
    # Dynamics of the reference are not used: the tracker fits them from the poses.
    out[0] = start
    return out
