"""Masked multi-head attention over concatenated token groups (GQA aware)."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def expand_kv(k: torch.Tensor, heads: int) -> torch.Tensor:
    """Repeat key/value heads so that query head h uses kv head h // (heads / kv_heads)."""
    kv = k.shape[1]
    if kv == heads:
        return k
    return k.repeat_interleave(heads // kv, dim=1)


def attend(
    q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, allowed: torch.Tensor | None = None, scale: float | None = None
) -> torch.Tensor:
    """q [B, H, S, D], k/v [B, Hk, T, D], allowed bool broadcastable to [B, H, S, T]."""
    k = expand_kv(k, q.shape[1])
    v = expand_kv(v, q.shape[1])
    return F.scaled_dot_product_attention(q, k, v, attn_mask=allowed, scale=scale)


def attend_with_weights(q, k, v, allowed=None, scale=None):
    """Same as `attend`, also returning the softmax weights [B, H, S, T] (for analysis)."""
    k = expand_kv(k, q.shape[1])
    v = expand_kv(v, q.shape[1])
    scale = q.shape[-1] ** -0.5 if scale is None else scale
    logits = (q @ k.transpose(-1, -2)) * scale
    if allowed is not None:
        logits = logits.masked_fill(~allowed, float("-inf"))
    w = logits.softmax(-1)
    return w @ v, w


def key_mask(valid: torch.Tensor) -> torch.Tensor:
    """[B, T] bool of valid keys -> [B, 1, 1, T]."""
    return valid[:, None, None, :]
