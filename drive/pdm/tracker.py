"""Batched LQR trajectory tracker (the PDM tracker's formulation).

Velocity and curvature profiles are fitted to the reference poses by regularised least
squares (jerk and curvature-rate penalties). Each step then solves two one-step LQR
problems over a 10-step horizon: longitudinal (state: speed; input: acceleration) and
lateral (state: lateral error, heading error, steering angle; input: steering rate).
Below 0.2 m/s a proportional controller brings the vehicle to rest.

Two fits of the profiles (`TrackerConfig.fit`):
- "navsim" (the default): NAVSIM's least squares as its `batch_lqr_utils` computes them.
  Its jerk regulariser is not a difference matrix: NAVSIM fills the banded matrix with
  +1 above the diagonal and then writes -1 on the diagonal block `[:, :-1]`, which also
  zeroes those +1 entries, so only the last row keeps its +1. It penalises the squared
  accelerations a_1 .. a_{M-2} rather than their differences (and (a_{M-1} - a_{M-2})
  once). The systems are solved with a pseudo-inverse.
- "nuplan": nuPlan's tracker as meant, true first differences of the accelerations,
  solved with `np.linalg.solve`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from drive.pdm.geometry import principal_value


@dataclass(frozen=True)
class TrackerConfig:
    fit: str = "navsim"  # "navsim" | "nuplan": see the module docstring
    q_longitudinal: float = 10.0
    r_longitudinal: float = 1.0
    q_lateral: tuple[float, float, float] = (1.0, 10.0, 0.0)
    r_lateral: float = 1.0
    dt: float = 0.1
    horizon: int = 10
    jerk_penalty: float = 1e-4
    curvature_rate_penalty: float = 1e-2
    initial_curvature_penalty: float = 1e-10
    stopping_gain: float = 0.5
    stopping_velocity: float = 0.2


def _profile(initial: np.ndarray, rates: np.ndarray, dt: float) -> np.ndarray:
    """initial (B,) and rates (B, K) -> (B, K+1) integrated profile."""
    return initial[:, None] + np.concatenate([np.zeros((len(initial), 1)), np.cumsum(rates * dt, axis=1)], axis=1)


@lru_cache(maxsize=16)
def _lower_ones(m: int) -> np.ndarray:
    # L[k, j] = 1 for j < k: displacement k depends on rates 0..k-1.
    return _frozen(np.tril(np.ones((m, m - 1)), k=-1))


@lru_cache(maxsize=16)
def _velocity_regulariser(m: int, jerk_penalty: float) -> np.ndarray:
    diff = np.eye(m - 1, k=1)[: m - 2] - np.eye(m - 1)[: m - 2]  # (M-2, M-1) first differences
    reg = np.zeros((m, m))
    reg[1:, 1:] = jerk_penalty * diff.T @ diff
    return _frozen(reg)


@lru_cache(maxsize=16)
def _curvature_regulariser(m: int, initial_penalty: float, rate_penalty: float) -> np.ndarray:
    return _frozen(np.diag(np.concatenate([[initial_penalty], np.full(m - 1, rate_penalty)])))


def _frozen(a: np.ndarray) -> np.ndarray:
    # The constant matrices are built once per size (and shared): read-only.
    a.flags.writeable = False
    return a


@lru_cache(maxsize=16)
def _navsim_jerk_matrix(m: int) -> np.ndarray:
    """NAVSIM's jerk regulariser R for M displacements, (M-2, M): a zero column for v0,
    then its (M-2, M-1) banded matrix, which after its two assignments is -1 on the
    diagonal and +1 only at the last row's last column."""
    n = m - 2
    banded = np.zeros((n, n + 1))
    banded[np.arange(n), np.arange(n)] = -1.0
    if n:
        banded[n - 1, n] = 1.0
    return _frozen(np.concatenate([np.zeros((n, 1)), banded], axis=1))


def _batch_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.einsum("bij, bjk -> bik", a, b)


def _navsim_least_squares(a: np.ndarray, reg: np.ndarray, y: np.ndarray) -> np.ndarray:
    """argmin |y - A x|^2 + x' reg x as NAVSIM evaluates it: pinv(A'A + reg) A' y, in
    its order of operations (the fits are ill-conditioned at rest; a different order
    moves the states by more than rounding)."""
    a_t = np.transpose(a, (0, 2, 1))
    return np.einsum("bij, bj -> bi", _batch_matmul(np.linalg.pinv(_batch_matmul(a_t, a) + reg), a_t), y)


def fit_velocity_profile(poses: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    """(B, N, 3) poses -> (B, N-1) speeds, one per displacement."""
    if cfg.fit == "navsim":
        return _navsim_velocity_profile(poses, cfg)
    dt = cfg.dt
    disp = np.diff(poses[..., :2], axis=1)  # (B, M, 2)
    b, m, _ = disp.shape
    hv = np.stack([np.cos(poses[:, :-1, 2]), np.sin(poses[:, :-1, 2])], -1)  # (B, M, 2)
    low = _lower_ones(m)
    # A: (B, M, 2, M) then flattened to (B, 2M, M)
    a = np.empty((b, m, 2, m))
    a[..., 0] = hv * dt
    a[..., 1:] = hv[..., None] * (dt * dt) * low[None, :, None, :]
    a = a.reshape(b, 2 * m, m)
    y = disp.reshape(b, 2 * m)
    ata = np.einsum("bki,bkj->bij", a, a) + _velocity_regulariser(m, cfg.jerk_penalty)
    aty = np.einsum("bki,bk->bi", a, y)
    x = np.linalg.solve(ata, aty[..., None])[..., 0]
    return _profile(x[:, 0], x[:, 1:], dt)


def _navsim_velocity_profile(poses: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    dt = cfg.dt
    disp = np.diff(poses, axis=1)[..., :2]
    b, m, _ = disp.shape
    y = disp.reshape(b, -1)
    column = np.empty(y.shape)
    column[:, 0::2] = np.cos(poses[:, :-1, 2])
    column[:, 1::2] = np.sin(poses[:, :-1, 2])
    a = np.repeat(column[..., None] * dt**2, m, axis=2)
    a[..., 0] = column * dt
    # Displacement k depends on the accelerations before it only.
    a[:, np.repeat(np.triu(np.ones((m, m), dtype=bool), k=1), 2, axis=0)] = 0.0
    r = np.repeat(_navsim_jerk_matrix(m)[None], b, axis=0)
    reg = cfg.jerk_penalty * _batch_matmul(np.transpose(r, (0, 2, 1)), r)
    x = _navsim_least_squares(a, reg, y)
    return _profile(x[:, 0], x[:, 1:], dt)


def _navsim_curvature_profile(poses: np.ndarray, velocity: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    dt = cfg.dt
    dh = _wrap(np.diff(poses, axis=1)[..., 2])
    b, m = dh.shape
    a = np.repeat(np.tri(m)[None], b, axis=0)
    a[:, :, 0] = velocity * dt
    a[:, 1:, 1:] *= (velocity * dt**2)[:, 1:, None]
    reg = cfg.curvature_rate_penalty * np.eye(m)
    reg[0, 0] = cfg.initial_curvature_penalty
    x = _navsim_least_squares(a, reg, dh)
    return _profile(x[:, 0], x[:, 1:], dt)


def _wrap(angle: np.ndarray) -> np.ndarray:
    # NAVSIM's normalize_angle.
    return np.arctan2(np.sin(angle), np.cos(angle))


def fit_curvature_profile(poses: np.ndarray, velocity: np.ndarray, cfg: TrackerConfig) -> np.ndarray:
    """(B, N, 3) poses and (B, N-1) speeds -> (B, N-1) curvatures."""
    if cfg.fit == "navsim":
        return _navsim_curvature_profile(poses, velocity, cfg)
    dt = cfg.dt
    dh = principal_value(np.diff(poses[..., 2], axis=1))  # (B, M)
    b, m = dh.shape
    a = np.empty((b, m, m))
    a[..., 0] = velocity * dt
    a[..., 1:] = velocity[..., None] * (dt * dt) * _lower_ones(m)[None]
    reg = _curvature_regulariser(m, cfg.initial_curvature_penalty, cfg.curvature_rate_penalty)
    ata = np.einsum("bki,bkj->bij", a, a) + reg
    aty = np.einsum("bki,bk->bi", a, dh)
    x = np.linalg.solve(ata, aty[..., None])[..., 0]
    return _profile(x[:, 0], x[:, 1:], dt)


class BatchLQRTracker:
    """Tracks a batch of (B, T, >=3) reference pose sequences, one step at a time."""

    def __init__(self, reference: np.ndarray, wheelbase: float, cfg: TrackerConfig = TrackerConfig()) -> None:
        self.cfg = cfg
        self.wheelbase = wheelbase
        self.poses = np.asarray(reference[..., :3], dtype=np.float64)
        self.velocity = fit_velocity_profile(self.poses, cfg)
        self.curvature = fit_curvature_profile(self.poses, self.velocity, cfg)

    def schedule(self) -> list[tuple]:
        """Per rollout, what `command` needs at steps 0 .. T-2 that does not depend on the
        state, computed for every rollout and step at once: reference x, y, heading, its
        sine and cosine, the target speed, the curvature window over the horizon and the
        stop test on the target speed (lists, for the step loop of drive/pdm/simulate.py)."""
        cfg = self.cfg
        steps = self.poses.shape[1] - 1
        last = self.velocity.shape[1] - 1
        k = np.arange(steps)
        poses = self.poses[:, :steps]
        v_ref = self.velocity[:, np.minimum(k + cfg.horizon, last)]
        kappa = self.curvature[:, np.minimum(k[:, None] + np.arange(cfg.horizon)[None], last)]
        sin, cos = np.sin(poses[..., 2]), np.cos(poses[..., 2])
        stops = v_ref <= cfg.stopping_velocity
        return list(
            zip(
                poses[..., 0].tolist(),
                poses[..., 1].tolist(),
                poses[..., 2].tolist(),
                sin.tolist(),
                cos.tolist(),
                v_ref.tolist(),
                kappa.tolist(),
                stops.tolist(),
            )
        )

    def command(self, step: int, states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Acceleration and steering-rate commands (B,) for states (B, 11) at `step`.

        The batched numpy form of one step; drive/pdm/simulate.py runs the same operations
        per rollout on floats (bit-identical, tests/pdm/test_exactness.py)."""
        cfg = self.cfg
        last = self.velocity.shape[1] - 1
        ref = self.poses[:, step]
        dx, dy = states[:, 0] - ref[:, 0], states[:, 1] - ref[:, 1]
        lat_err = -dx * np.sin(ref[:, 2]) + dy * np.cos(ref[:, 2])
        head_err = principal_value(states[:, 2] - ref[:, 2])
        v0 = states[:, 3]
        v_ref = self.velocity[:, min(step + cfg.horizon, last)]
        idx = np.minimum(np.arange(step, step + cfg.horizon), last)
        kappa = self.curvature[:, idx]

        # Longitudinal: reach v_ref at the end of the horizon with one constant acceleration.
        b_lon = cfg.horizon * cfg.dt
        accel = -(b_lon * cfg.q_longitudinal) / (b_lon * cfg.q_longitudinal * b_lon + cfg.r_longitudinal) * (v0 - v_ref)
        v_prof = v0[:, None] + accel[:, None] * cfg.dt * np.arange(cfg.horizon)[None]
        steer_rate = self._lateral(np.stack([lat_err, head_err, states[:, 7]], -1), v_prof, kappa)

        stop = (v_ref <= cfg.stopping_velocity) & (v0 <= cfg.stopping_velocity)
        accel = np.where(stop, -cfg.stopping_gain * (v0 - v_ref), accel)
        steer_rate = np.where(stop, 0.0, steer_rate)
        return accel, steer_rate

    def _lateral(self, x0: np.ndarray, v_prof: np.ndarray, kappa: np.ndarray) -> np.ndarray:
        """Steering rate from a one-step LQR on the lateral error dynamics over the horizon.

        Each step's state matrix is [[1, v dt, 0], [0, 1, v dt / L], [0, 0, 1]]; their
        product stays unit upper triangular, so composing them over the horizon reduces
        to (exclusive) cumulative sums instead of 3x3 matrix products.
        """
        cfg = self.cfg
        dt = cfg.dt
        a = v_prof * dt  # (B, H)
        c = a / self.wheelbase
        g = -v_prof * kappa * dt

        def excl(x: np.ndarray) -> np.ndarray:  # sums over the steps before each step
            return np.cumsum(x, axis=1) - x

        m01 = a.sum(1)
        m12 = c.sum(1)
        m02 = (a * excl(c)).sum(1)
        b2_before = dt * np.arange(cfg.horizon)[None]
        b1_terms = c * b2_before
        b1 = b1_terms.sum(1)
        b0 = (a * excl(b1_terms)).sum(1)
        b2 = np.full(len(x0), dt * cfg.horizon)
        g1 = g.sum(1)
        g0 = (a * excl(g)).sum(1)
        e0 = x0[:, 0] + m01 * x0[:, 1] + m02 * x0[:, 2] + g0
        e1 = principal_value(x0[:, 1] + m12 * x0[:, 2] + g1)
        e2 = principal_value(x0[:, 2])
        q0, q1, q2 = cfg.q_lateral
        num = b0 * q0 * e0 + b1 * q1 * e1 + b2 * q2 * e2
        den = b0 * q0 * b0 + b1 * q1 * b1 + b2 * q2 * b2 + cfg.r_lateral
        return -num / den
