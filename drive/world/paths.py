"""Planar paths sampled by arc length: the geometry every lane, route and agent uses."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


@dataclass(frozen=True)
class Path:
    xy: np.ndarray  # [N, 2]
    heading: np.ndarray  # [N]
    kappa: np.ndarray  # [N] signed curvature (left positive)
    s: np.ndarray  # [N] arc length from the first point

    def __post_init__(self) -> None:
        object.__setattr__(self, "_uheading", np.unwrap(self.heading))

    @classmethod
    def from_arrays(cls, xy: np.ndarray, heading: np.ndarray, kappa: np.ndarray) -> Path:
        d = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        return cls(xy, heading, kappa, np.concatenate([[0.0], np.cumsum(d)]))

    @property
    def length(self) -> float:
        return float(self.s[-1])

    def at(self, s) -> np.ndarray:
        """Poses [.., 3] (x, y, heading) at arc lengths `s` (clamped to the path)."""
        s = np.clip(np.asarray(s, dtype=np.float64), 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        h = np.interp(s, self.s, self._uheading)
        return np.stack([x, y, wrap(h)], axis=-1)

    def kappa_at(self, s) -> np.ndarray:
        return np.interp(s, self.s, self.kappa)

    def project(
        self, pts: np.ndarray, s_lo: float | None = None, s_hi: float | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left positive) of points [M, 2], searched
        over the part of the path between s_lo and s_hi when given."""
        if len(pts) == 0:
            return np.zeros(0), np.zeros(0)
        i0 = 0 if s_lo is None else max(0, int(np.searchsorted(self.s, s_lo)) - 1)
        i1 = len(self.s) if s_hi is None else min(len(self.s), int(np.searchsorted(self.s, s_hi)) + 1)
        i1 = max(i1, i0 + 2)
        xy, sv = self.xy[i0:i1], self.s[i0:i1]
        a, b = xy[:-1], xy[1:]
        ab = b - a
        L2 = np.maximum((ab**2).sum(1), 1e-12)
        ap = pts[:, None, :] - a[None]
        u = np.clip((ap * ab[None]).sum(2) / L2[None], 0.0, 1.0)
        proj = a[None] + u[..., None] * ab[None]
        d2 = ((pts[:, None, :] - proj) ** 2).sum(2)
        k = np.argmin(d2, axis=1)
        idx = np.arange(len(pts))
        seg = np.sqrt(L2[k])
        s = sv[k] + u[idx, k] * seg
        cross = ab[k, 0] * ap[idx, k, 1] - ab[k, 1] * ap[idx, k, 0]
        lat = np.sign(cross) * np.sqrt(d2[idx, k])
        return s, lat

    def offset(self, o: float) -> Path:
        """The parallel path `o` metres to the left."""
        n = np.stack([-np.sin(self.heading), np.cos(self.heading)], axis=1)
        kappa = self.kappa / np.maximum(1.0 - o * self.kappa, 1e-6)
        return Path.from_arrays(self.xy + o * n, self.heading.copy(), kappa)

    def reversed(self) -> Path:
        return Path.from_arrays(self.xy[::-1].copy(), wrap(self.heading[::-1] + np.pi), -self.kappa[::-1])


def concat(paths: list[Path]) -> Path:
    """Join paths end to start (each starts where the previous ends)."""
    xy, h, k = [paths[0].xy], [paths[0].heading], [paths[0].kappa]
    for p in paths[1:]:
        xy.append(p.xy[1:])
        h.append(p.heading[1:])
        k.append(p.kappa[1:])
    return Path.from_arrays(np.concatenate(xy), np.concatenate(h), np.concatenate(k))


def build(
    start: tuple[float, float], heading: float, segments: list[tuple], ds: float = 0.5, ds_straight: float = 1.0
) -> Path:
    """Integrate a path from segments: ("straight", length) or ("turn", angle, length).

    A turn's heading follows a smoothstep in arc length, so curvature rises from 0 and
    falls back to 0: no curvature jump, hence bounded yaw acceleration for a follower.
    """
    xy = [np.array(start, dtype=np.float64)]
    hs = [heading]
    ks = [0.0]
    h = heading
    for seg in segments:
        if seg[0] == "straight":
            n = max(1, int(np.ceil(seg[1] / ds_straight)))
            step = seg[1] / n
            for _ in range(n):
                xy.append(xy[-1] + step * np.array([np.cos(h), np.sin(h)]))
                hs.append(h)
                ks.append(0.0)
        else:
            _, angle, length = seg
            n = max(4, int(np.ceil(length / ds)))
            step = length / n
            h0 = h
            for i in range(n):
                u0, u1 = i / n, (i + 1) / n
                um = 0.5 * (u0 + u1)
                hm = h0 + angle * (3 * um**2 - 2 * um**3)
                xy.append(xy[-1] + step * np.array([np.cos(hm), np.sin(hm)]))
                h = h0 + angle * (3 * u1**2 - 2 * u1**3)
                hs.append(h)
                ks.append(angle * 6 * u1 * (1 - u1) / length)
    return Path.from_arrays(np.array(xy), wrap(np.array(hs)), np.array(ks))


def _turn_leg(angle: float) -> float:
    """Distance from a unit-length smoothstep turn's start to the corner of its tangents."""
    p = build((0.0, 0.0), 0.0, [("turn", angle, 1.0)], ds=0.002)
    end, h = p.xy[-1], p.heading[-1]
    # Solve start + t*(1,0) = end + u*(cos h, sin h) for t.
    A = np.array([[1.0, -np.cos(h)], [0.0, -np.sin(h)]])
    t, _ = np.linalg.solve(A, end)
    return float(t)


def turn_between(a: np.ndarray, b: np.ndarray, ds: float = 0.5) -> Path:
    """A smoothstep turn from pose a to pose b (x, y, heading), whose tangent legs are equal;
    a straight segment when headings match."""
    dh = float(wrap(b[2] - a[2]))
    if abs(dh) < 1e-6:
        n = max(2, int(np.ceil(np.hypot(*(b[:2] - a[:2])) / ds)) + 1)
        xy = np.linspace(a[:2], b[:2], n)
        return Path.from_arrays(xy, np.full(n, a[2]), np.zeros(n))
    d = np.array([np.cos(a[2]), np.sin(a[2])])
    e = np.array([np.cos(b[2]), np.sin(b[2])])
    A = np.stack([d, -e], axis=1)
    t, u = np.linalg.solve(A, b[:2] - a[:2])
    u = -u
    if abs(t - u) > 1e-3 * max(abs(t), 1.0):
        raise ValueError(f"asymmetric turn legs {t:.3f} vs {u:.3f}")
    length = t / _turn_leg(dh)
    p = build((a[0], a[1]), a[2], [("turn", dh, length)], ds=ds)
    xy = p.xy.copy()
    xy[-1] = b[:2]  # remove integration drift at the joint
    return Path.from_arrays(xy, p.heading, p.kappa)
