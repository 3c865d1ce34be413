"""Roll the ego forward from its true state, tracking each reference (PDM simulator)."""

from __future__ import annotations

import numpy as np

from drive.pdm.inputs import SIM_DT_S, EgoState, VehicleParams
from drive.pdm.motion import BicycleConfig, propagate
from drive.pdm.tracker import BatchLQRTracker, TrackerConfig


def simulate(reference: np.ndarray, ego: EgoState, vehicle: VehicleParams,
             tracker: TrackerConfig = TrackerConfig(), bicycle: BicycleConfig = BicycleConfig()) -> np.ndarray:
    """reference (B, T, 11) global reference states -> (B, T, 11) simulated states."""
    reference = np.asarray(reference, dtype=np.float64)
    b, t, _ = reference.shape
    lqr = BatchLQRTracker(reference, vehicle.wheelbase, tracker)
    out = np.empty_like(reference)
    out[:, 0] = ego.to_array()
    for step in range(1, t):
        accel, steer_rate = lqr.command(step - 1, out[:, step - 1])
        out[:, step] = propagate(out[:, step - 1], accel, steer_rate, SIM_DT_S, vehicle.wheelbase, bicycle)
    return out
