"""Frame changes, footprints and polylines, vectorised over leading axes."""

from __future__ import annotations

import numpy as np
import shapely

from drive.pdm.inputs import VehicleParams

# Footprint point order (as nuPlan's box corners): front-left, rear-left, rear-right,
# front-right, then the centre. Indices 0 and 3 span the front bumper.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT, CENTER = range(5)


def principal_value(angle: np.ndarray | float) -> np.ndarray:
    """Wrap to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def local_to_global(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(..., 3) poses in the frame `origin` = (x, y, heading) -> global poses."""
    poses = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    x = origin[0] + c * poses[..., 0] - s * poses[..., 1]
    y = origin[1] + s * poses[..., 0] + c * poses[..., 1]
    return np.stack([x, y, principal_value(poses[..., 2] + origin[2])], axis=-1)


def global_to_local(poses: np.ndarray, origin: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[..., 0] - origin[0], poses[..., 1] - origin[1]
    return np.stack([c * dx + s * dy, -s * dx + c * dy, principal_value(poses[..., 2] - origin[2])], axis=-1)


def box_points(center: np.ndarray, length: np.ndarray | float, width: np.ndarray | float) -> np.ndarray:
    """(..., 3) centre poses -> (..., 5, 2): four corners (FL, RL, RR, FR) and the centre.

    Each corner is nuPlan's `translate_longitudinally_and_laterally` (NAVSIM's
    `translate_lon_and_lat`): xy + (lat cos(h + pi/2) + lon cos h, lat sin(h + pi/2) +
    lon sin h), which rounds differently from xy + lon fwd + lat left; on boundary scenes
    the last bit decides DAC and DDC."""
    h = center[..., 2]
    cos, sin = np.cos(h), np.sin(h)
    cos_left, sin_left = np.cos(h + np.pi / 2.0), np.sin(h + np.pi / 2.0)
    hl = np.broadcast_to(np.asarray(length) / 2.0, h.shape)
    hw = np.broadcast_to(np.asarray(width) / 2.0, h.shape)
    xy = center[..., :2]

    def corner(lon: np.ndarray, lat: np.ndarray) -> np.ndarray:
        return xy + np.stack([lat * cos_left + lon * cos, lat * sin_left + lon * sin], -1)

    return np.stack([corner(hl, hw), corner(-hl, hw), corner(-hl, -hw), corner(hl, -hw), xy], axis=-2)


def ego_points(states: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """(..., 11) rear-axle states -> (..., 5, 2) footprint corners and centre."""
    h = states[..., 2]
    off = vehicle.rear_axle_to_center
    center = np.stack([states[..., 0] + off * np.cos(h), states[..., 1] + off * np.sin(h), h], -1)
    return box_points(center, vehicle.length, vehicle.width)


def polygons_from_points(points: np.ndarray) -> np.ndarray:
    """(..., 5, 2) footprint points -> array of shapely Polygons from the four corners."""
    return shapely.polygons(points[..., :4, :])


def dedupe_polyline(xy: np.ndarray) -> np.ndarray:
    """Drop consecutive repeated vertices (they have no heading)."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-9])
    return xy[keep]


def cumulative_length(xy: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])


def interpolate_polyline(xy: np.ndarray, s: np.ndarray) -> np.ndarray:
    """Poses (x, y, heading) at arc lengths `s`, held at the ends."""
    cum = cumulative_length(xy)
    s = np.clip(s, 0.0, cum[-1])
    x = np.interp(s, cum, xy[:, 0])
    y = np.interp(s, cum, xy[:, 1])
    seg = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(xy) - 2)
    d = xy[seg + 1] - xy[seg]
    return np.stack([x, y, np.arctan2(d[..., 1], d[..., 0])], axis=-1)
