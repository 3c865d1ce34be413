"""The paths PDM-Closed drives along, as NAVSIM's `PDMPath` (pdm_planner/utils/pdm_path.py).

A path is the route centreline's vertices with a heading each. NAVSIM builds the
centreline by concatenating the baseline paths of the lanes on its route, each vertex
carrying nuPlan's heading (`compute_linestring_heading`: towards the next vertex of the
same lane, the last vertex repeating the one before), so a lane's last vertex and the
next lane's first (the same point) have different headings. Here a repeated vertex in
`Route.centerline` marks that boundary: headings are computed per run of distinct
vertices. A pose at arc length s interpolates x, y and the unwrapped heading linearly
between vertices (scipy's `interp1d`, as NAVSIM), s clipped to [1e-5, length]; the
lateral proposals follow copies shifted sideways at every vertex
(`parallel_discrete_path`).
"""

from __future__ import annotations

import numpy as np
import shapely
from scipy.interpolate import interp1d

from drive.logs.route import normalize_angle, vertex_headings

# NAVSIM clips arc lengths to at least this before interpolating (PDMPath.interpolate).
MIN_PROGRESS_M = 1e-5


class RoutePath:
    """Vertices (x, y) with headings; arc length, projection and interpolation as PDMPath."""

    def __init__(self, xy: np.ndarray, headings: np.ndarray) -> None:
        self.xy = np.asarray(xy, dtype=np.float64)
        self.headings = np.asarray(headings, dtype=np.float64)
        states = np.column_stack([self.xy, self.headings])
        states[:, 2] = np.unwrap(states[:, 2], axis=0)
        self._states = states
        # calculate_progress: the norm of the stacked differences, cumulated from 0.
        diff = np.concatenate(([np.diff(self.xy[:, 0])], [np.diff(self.xy[:, 1])]), axis=0, dtype=np.float64)
        self.progress = np.cumsum(np.append(0.0, np.linalg.norm(diff, axis=0)), dtype=np.float64)
        self.line = shapely.linestrings(states[:, :2])
        self._interpolator = interp1d(self.progress, states, axis=0)

    @classmethod
    def from_centerline(cls, xy: np.ndarray) -> RoutePath:
        return cls(xy, vertex_headings(xy))

    @property
    def length(self) -> float:
        return float(self.progress[-1])

    def project(self, points: np.ndarray) -> np.ndarray:
        """Arc length of the nearest point on the path of each (..., 2) point."""
        return shapely.line_locate_point(self.line, shapely.points(np.asarray(points, dtype=np.float64)))

    def interpolate(self, distances: np.ndarray) -> np.ndarray:
        """(N,) arc lengths -> (N, 3) poses, the heading in (-pi, pi]."""
        out = self._interpolator(np.clip(distances, MIN_PROGRESS_M, self.length))
        out[..., 2] = normalize_angle(out[..., 2])
        out[np.isnan(out)] = 0.0
        return out

    def substring(self, start: float, end: float) -> shapely.LineString:
        """The vertices with arc length in [start, end] (shapely's substring if fewer than 2)."""
        start = float(np.clip(start, 0.0, self.length))
        end = float(np.clip(end, 0.0, self.length))
        inside = (start <= self.progress) & (self.progress <= end)
        if inside.sum() > 1:
            return shapely.LineString(self._states[inside, :2])
        from shapely.ops import substring

        return substring(self.line, start, end)

    def offset(self, lateral: float) -> RoutePath:
        """The path shifted `lateral` metres to the left of every vertex's heading."""
        theta = self.headings + np.pi / 2
        xy = np.column_stack([self.xy[:, 0] + np.cos(theta) * lateral, self.xy[:, 1] + np.sin(theta) * lateral])
        return RoutePath(xy, self.headings)
