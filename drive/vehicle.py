"""Ego vehicle geometry (rear-axle reference), as NAVSIM's scorer assumes it."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np


@dataclass(frozen=True)
class VehicleParams:
    length: float = 5.176
    width: float = 2.297
    height: float = 1.777
    wheelbase: float = 3.089
    rear_axle_to_front: float = 4.049
    rear_axle_to_rear: float = 1.127

    @property
    def rear_axle_to_center(self) -> float:
        # Centre of the box ahead of the rear axle.
        return (self.rear_axle_to_front - self.rear_axle_to_rear) / 2.0

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> "VehicleParams":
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
