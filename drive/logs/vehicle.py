"""Ego vehicle geometry about the rear axle (defaults: the nuPlan Chrysler Pacifica), as
NAVSIM's scorer assumes it. One class for the world, the logs, the scenes and the scorer."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from base.errors import UserError


@dataclass(frozen=True)
class VehicleParams:
    wheelbase: float = 3.089
    rear_axle_to_front: float = 4.049
    rear_axle_to_rear: float = 1.127
    width: float = 2.297
    height: float = 1.777

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            v = float(value)
            if not (math.isfinite(v) and v > 0):
                raise UserError(f"vehicle.{name}: must be a positive number, got {value}")

    @property
    def length(self) -> float:
        return self.rear_axle_to_front + self.rear_axle_to_rear

    @property
    def rear_axle_to_center(self) -> float:
        # Box centre ahead of the rear axle, as nuPlan computes it (half_length - rear_length):
        # 1.461 for the Pacifica, where (front - rear) / 2 gives 1.4610000000000003, which
        # flips DDC and DAC on boundary scenes.
        return self.length / 2.0 - self.rear_axle_to_rear

    def to_json(self) -> dict:
        return {**asdict(self), "length": self.length}

    @classmethod
    def from_json(cls, data: dict) -> VehicleParams:
        """From a log's or a cache's JSON; `length` (derived) and unknown keys are ignored."""
        return cls(**{k: float(data[k]) for k in asdict(cls()) if k in data})

    def footprint(self, pose: np.ndarray) -> np.ndarray:
        """Corners [4, 2] (front-left, front-right, rear-right, rear-left) of the box for a
        rear-axle pose (x, y, heading)."""
        x, y, h = float(pose[0]), float(pose[1]), float(pose[2])
        c, s = np.cos(h), np.sin(h)
        local = np.array(
            [
                [self.rear_axle_to_front, self.width / 2],
                [self.rear_axle_to_front, -self.width / 2],
                [-self.rear_axle_to_rear, -self.width / 2],
                [-self.rear_axle_to_rear, self.width / 2],
            ]
        )
        return np.stack([x + c * local[:, 0] - s * local[:, 1], y + s * local[:, 0] + c * local[:, 1]], 1)


EGO = VehicleParams()
