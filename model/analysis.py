"""Tri-MoT attention analysis: where the action tokens look, per layer (paper Fig. 2)."""

from __future__ import annotations

import torch

from base.errors import UserError

from .flow import interpolate
from .trimot import attention_shares


def trimot_attention_shares(
    model, batch: dict, t: float = 0.5, generator: torch.Generator | None = None
) -> dict[str, list[float]]:
    """Shares of action-token attention on VLM / video / action keys for one noisy pass at time t."""
    if model.cfg.variant != "tri-mot":
        raise UserError(f"attention analysis needs the tri-mot variant, the model is {model.variant}")
    g = generator if generator is not None else torch.Generator().manual_seed(model.seed)
    enc = model.encode(batch, need_target=False)
    b = enc.size
    tt = torch.full((b,), float(t))
    x_a = torch.randn(b, model.cfg.horizon, model.cfg.data.pose_dim, generator=g)
    if enc.target is not None:
        x_a = interpolate(enc.target, x_a, tt)
    eps = torch.randn(enc.x0_video.shape, generator=g)
    x_v = torch.cat([enc.x0_video[:, :, :1], interpolate(enc.x0_video, eps, tt)[:, :, 1:]], dim=2)
    with torch.no_grad():
        out = model.forward_pass(enc, x_a, tt, x_v=x_v, t_v=tt, keep_weights=True)
    run = out["run"]
    return attention_shares(run.weights, run.sizes)
