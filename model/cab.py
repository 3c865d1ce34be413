"""Callosal Action Bridge: the two action-token streams read each other.

Two parallel multi-head cross-attentions (no bias in q/k/v/o, separate LayerNorms for
the query and the context stream), each added through a gated residual tanh(g) * x with
g zero-initialised, so a fresh CAB is the identity.
"""

from __future__ import annotations

import torch
import torch.nn as nn

from .attention import attend


class CrossAttention(nn.Module):
    def __init__(self, query_dim: int, context_dim: int, heads: int, head_dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        inner = heads * head_dim
        self.heads = heads
        self.norm_query = nn.LayerNorm(query_dim, eps=eps)
        self.norm_context = nn.LayerNorm(context_dim, eps=eps)
        self.to_q = nn.Linear(query_dim, inner, bias=False)
        self.to_k = nn.Linear(context_dim, inner, bias=False)
        self.to_v = nn.Linear(context_dim, inner, bias=False)
        self.to_out = nn.Linear(inner, query_dim, bias=False)

    def forward(self, x: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        xn, cn = self.norm_query(x), self.norm_context(ctx)
        split = lambda t: t.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # noqa: E731
        out = attend(split(self.to_q(xn)), split(self.to_k(cn)), split(self.to_v(cn)))
        return self.to_out(out.transpose(1, 2).flatten(2))


class CAB(nn.Module):
    def __init__(self, wam_dim: int, vla_dim: int, heads: int, head_dim: int) -> None:
        super().__init__()
        self.wam_reads_vla = CrossAttention(wam_dim, vla_dim, heads, head_dim)
        self.vla_reads_wam = CrossAttention(vla_dim, wam_dim, heads, head_dim)
        self.gate_wam = nn.Parameter(torch.zeros(wam_dim))
        self.gate_vla = nn.Parameter(torch.zeros(vla_dim))

    def forward(self, a_wam: torch.Tensor, a_vla: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Action tokens [B, L, W] of both experts; both directions read the pre-CAB states."""
        d_wam = self.wam_reads_vla(a_wam, a_vla)
        d_vla = self.vla_reads_wam(a_vla, a_wam)
        return a_wam + torch.tanh(self.gate_wam) * d_wam, a_vla + torch.tanh(self.gate_vla) * d_vla
