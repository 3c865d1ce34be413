"""Rectified flow with noise at t = 1 (the pi0 and Wan convention).

x_t = (1 - t) * x0 + t * eps, the network predicts the velocity u = eps - x0, and the
Euler sampler walks t from 1 down to 0.

The video times can be warped by Wan's flow shift s (diffusers' `flow_shift` /
`shift`): t' = s t / (1 + (s - 1) t), which keeps 0 and 1 fixed and moves every time
in between towards the noisy end (s > 1). s = 1 is the identity.
"""

from __future__ import annotations

import math

import torch

from base.errors import UserError


def interpolate(x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    t = t.reshape(t.shape + (1,) * (x0.ndim - t.ndim)).to(x0.dtype)
    return (1.0 - t) * x0 + t * noise


def velocity_target(x0: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
    return noise - x0


def euler_step(x: torch.Tensor, v: torch.Tensor, t: float, t_next: float) -> torch.Tensor:
    return x + (t_next - t) * v


def shift_times(t, shift: float):
    """Wan's flow shift t' = s t / (1 + (s - 1) t) of a float or tensor; s = 1 returns t itself."""
    if shift == 1.0:
        return t
    return shift * t / (1.0 + (shift - 1.0) * t)


def time_grid(steps: int, shift: float = 1.0) -> list[float]:
    """Descending times 1 = t_0 > t_1 > ... > t_steps = 0: 1 - s / steps, flow-shifted by `shift`."""
    if steps < 1:
        raise UserError(f"sampler steps must be >= 1, got {steps}")
    return [shift_times(1.0 - i / steps, shift) for i in range(steps + 1)]


def _standard_gamma(shape: float, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """Marsaglia-Tsang gamma sampling driven by an explicit generator."""
    boost = None
    if shape < 1.0:  # G(a) = G(a + 1) * U^(1/a)
        boost = torch.rand(n, generator=generator, dtype=torch.float64) ** (1.0 / shape)
        shape += 1.0
    d = shape - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    out = torch.empty(n, dtype=torch.float64)
    todo = torch.arange(n)
    while todo.numel():
        m = todo.numel()
        z = torch.randn(m, generator=generator, dtype=torch.float64)
        u = torch.rand(m, generator=generator, dtype=torch.float64)
        v = (1.0 + c * z) ** 3
        ok = (v > 0) & (torch.log(u.clamp_min(1e-300)) < 0.5 * z * z + d - d * v + d * torch.log(v.clamp_min(1e-300)))
        out[todo[ok]] = d * v[ok]
        todo = todo[~ok]
    if boost is not None:
        out = out * boost
    return out


def sample_beta(alpha: float, beta: float, n: int, generator: torch.Generator | None) -> torch.Tensor:
    a = _standard_gamma(alpha, n, generator)
    b = _standard_gamma(beta, n, generator)
    return (a / (a + b)).float()


def sample_timesteps(
    kind: str,
    n: int,
    generator: torch.Generator | None,
    *,
    t_min: float = 0.001,
    beta_alpha: float = 1.5,
    beta_beta: float = 1.0,
    logit_mean: float = 0.0,
    logit_std: float = 1.0,
    shift: float = 1.0,
) -> torch.Tensor:
    """Training times in [t_min, 1]. `beta` is pi0's Beta(1.5, 1), which favours the noisy end.

    `shift` warps the drawn time by the flow shift (`shift_times`) before it is mapped to
    [t_min, 1], as Wan's training draws from its shifted schedule; 1 leaves it as drawn."""
    if kind == "uniform":
        t = torch.rand(n, generator=generator)
    elif kind == "logit_normal":
        t = torch.sigmoid(logit_mean + logit_std * torch.randn(n, generator=generator))
    elif kind == "beta":
        t = sample_beta(beta_alpha, beta_beta, n, generator)
    else:
        raise UserError(f"timestep sampler {kind!r} unknown (use uniform, logit_normal, beta)")
    return shift_times(t, shift) * (1.0 - t_min) + t_min


def flow_sampler(cfg, stream: str):
    """The configured sampler for `stream` ('video' or 'action') as n, generator -> t.

    Video times are flow-shifted by `cfg.video_shift`; action times are not."""
    kind = cfg.video_sampler if stream == "video" else cfg.action_sampler
    shift = cfg.video_shift if stream == "video" else 1.0

    def draw(n: int, generator: torch.Generator | None) -> torch.Tensor:
        return sample_timesteps(
            kind,
            n,
            generator,
            t_min=cfg.t_min,
            beta_alpha=cfg.beta_alpha,
            beta_beta=cfg.beta_beta,
            logit_mean=cfg.logit_mean,
            logit_std=cfg.logit_std,
            shift=shift,
        )

    return draw
