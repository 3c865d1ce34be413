"""Batched kinematic bicycle model about the rear axle, Euler-integrated.

Commands pass through first-order lags (0.2 s on acceleration, 0.05 s on steering);
the steering angle is clipped at pi/3. Lateral velocity and acceleration stay zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drive.pdm.geometry import principal_value

X, Y, H, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACC = range(11)


@dataclass(frozen=True)
class BicycleConfig:
    accel_time_constant: float = 0.2
    steering_time_constant: float = 0.05
    max_steering_angle: float = np.pi / 3


def propagate(
    states: np.ndarray,
    accel_cmd: np.ndarray,
    steer_rate_cmd: np.ndarray,
    dt: float,
    wheelbase: float,
    cfg: BicycleConfig = BicycleConfig(),
) -> np.ndarray:
    """One step: states (B, 11), commands (B,) -> next states (B, 11)."""
    accel = states[:, AX] + dt / (dt + cfg.accel_time_constant) * (accel_cmd - states[:, AX])
    ideal_steer = states[:, STEER] + dt * steer_rate_cmd
    steer = states[:, STEER] + dt / (dt + cfg.steering_time_constant) * (ideal_steer - states[:, STEER])
    steer_rate = (steer - states[:, STEER]) / dt

    v = states[:, VX]
    out = states.copy()
    out[:, X] = states[:, X] + dt * v * np.cos(states[:, H])
    out[:, Y] = states[:, Y] + dt * v * np.sin(states[:, H])
    out[:, H] = principal_value(states[:, H] + dt * v * np.tan(states[:, STEER]) / wheelbase)
    out[:, VX] = v + dt * accel
    out[:, VY] = 0.0
    out[:, STEER] = np.clip(states[:, STEER] + dt * steer_rate, -cfg.max_steering_angle, cfg.max_steering_angle)
    out[:, YAW_RATE] = out[:, VX] * np.tan(out[:, STEER]) / wheelbase
    out[:, YAW_ACC] = (out[:, YAW_RATE] - states[:, YAW_RATE]) / dt
    out[:, STEER_RATE] = steer_rate
    out[:, AX] = accel
    out[:, AY] = 0.0
    return out
