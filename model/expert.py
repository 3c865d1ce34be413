"""Action experts: L action tokens (plus, where the geometry says so, one leading
ego-state token E) with their own weights.

Each expert layer has its own AdaLN-6 modulation from the action timestep, its own
q/k/v/o projecting into the backbone's head geometry (so it can share the backbone's
self-attention), its own q/k norms and its own FFN. The branch joins the backbone's
keys and positions to the suffix's (`ExpertStream`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn as nn
from diffusers.models.embeddings import TimestepEmbedding, Timesteps

from model.attention import attend, attend_with_weights


@dataclass(frozen=True)
class ExpertGeometry:
    width: int
    depth: int
    ffn_dim: int
    q_heads: int
    kv_heads: int
    head_dim: int
    qk_norm: str        # "across" (Wan: one RMSNorm over all heads) or "per_head" (Qwen3)
    bias: bool
    horizon: int
    pose_dim: int
    ego_dim: int
    freq_dim: int
    eps: float = 1e-6
    ego_token: bool = True  # a leading ego-state token E before the L action tokens


class TimeEmbedding(nn.Module):
    """Sinusoid of t * 1000 (Wan's 0..1000 scale) followed by an MLP."""

    def __init__(self, freq_dim: int, width: int) -> None:
        super().__init__()
        self.proj = Timesteps(num_channels=freq_dim, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.mlp = TimestepEmbedding(in_channels=freq_dim, time_embed_dim=width)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        e = self.proj(t.float() * 1000.0)
        return self.mlp(e.to(self.mlp.linear_1.weight.dtype))


class ExpertLayer(nn.Module):
    def __init__(self, g: ExpertGeometry) -> None:
        super().__init__()
        self.g = g
        w, hd = g.width, g.head_dim
        self.norm1 = nn.LayerNorm(w, eps=g.eps, elementwise_affine=False)
        self.to_q = nn.Linear(w, g.q_heads * hd, bias=g.bias)
        self.to_k = nn.Linear(w, g.kv_heads * hd, bias=g.bias)
        self.to_v = nn.Linear(w, g.kv_heads * hd, bias=g.bias)
        self.to_out = nn.Linear(g.q_heads * hd, w, bias=g.bias)
        qn = g.q_heads * hd if g.qk_norm == "across" else hd
        kn = g.kv_heads * hd if g.qk_norm == "across" else hd
        self.norm_q = nn.RMSNorm(qn, eps=g.eps)
        self.norm_k = nn.RMSNorm(kn, eps=g.eps)
        self.norm2 = nn.LayerNorm(w, eps=g.eps, elementwise_affine=False)
        self.ffn = nn.Sequential(nn.Linear(w, g.ffn_dim), nn.GELU(approximate="tanh"), nn.Linear(g.ffn_dim, w))
        self.scale_shift_table = nn.Parameter(torch.randn(1, 6, w) / w**0.5)

    def _heads(self, x: torch.Tensor, norm: nn.Module) -> torch.Tensor:
        hd = self.g.head_dim
        if self.g.qk_norm == "across":
            return norm(x).unflatten(-1, (-1, hd)).transpose(1, 2)
        return norm(x.unflatten(-1, (-1, hd))).transpose(1, 2)

    def qkv(self, a: torch.Tensor, mods: torch.Tensor):
        """a [B, S, W], mods [B, 6, W] -> q [B, Hq, S, D], k, v [B, Hk, S, D], saved modulation."""
        shift, scale, gate, c_shift, c_scale, c_gate = (self.scale_shift_table + mods).chunk(6, dim=1)
        x = self.norm1(a) * (1 + scale) + shift
        q = self._heads(self.to_q(x), self.norm_q)
        k = self._heads(self.to_k(x), self.norm_k)
        v = self.to_v(x).unflatten(-1, (-1, self.g.head_dim)).transpose(1, 2)
        return q, k, v, (gate, c_shift, c_scale, c_gate)

    def post(self, a: torch.Tensor, attn: torch.Tensor, saved) -> torch.Tensor:
        gate, c_shift, c_scale, c_gate = saved
        a = a + self.to_out(attn.transpose(1, 2).flatten(2)) * gate
        x = self.norm2(a) * (1 + c_scale) + c_shift
        return a + self.ffn(x) * c_gate


class ActionExpert(nn.Module):
    """Suffix tokens [E, a_1 .. a_L] (or [a_1 .. a_L] without the ego token) of width W,
    one layer per backbone layer."""

    def __init__(self, g: ExpertGeometry) -> None:
        super().__init__()
        self.g = g
        w = g.width
        self.action_in = nn.Linear(g.pose_dim, w)
        self.ego_in = nn.Linear(g.ego_dim, w) if g.ego_token else None
        self.pos_embed = nn.Parameter(torch.randn(1, self.lead + g.horizon, w) * 0.02)
        self.time = TimeEmbedding(g.freq_dim, w)
        self.time_mod = nn.Sequential(nn.SiLU(), nn.Linear(w, 6 * w))
        self.layers = nn.ModuleList(ExpertLayer(g) for _ in range(g.depth))
        self.norm_out = nn.LayerNorm(w, eps=g.eps, elementwise_affine=False)
        self.out_table = nn.Parameter(torch.randn(1, 2, w) / w**0.5)
        self.head = nn.Linear(w, g.pose_dim)

    @property
    def lead(self) -> int:
        """Suffix tokens before the action tokens: 1 with the ego token, else 0."""
        return int(self.g.ego_token)

    @property
    def suffix_len(self) -> int:
        return self.lead + self.g.horizon

    def embed(self, x_a: torch.Tensor, ego: torch.Tensor, t_a: torch.Tensor):
        """-> suffix [B, lead+L, W], temb [B, W], per-layer modulation [B, 6, W].

        `ego` is read only by an expert with the ego token."""
        a = self.action_in(x_a)
        if self.ego_in is not None:
            a = torch.cat([self.ego_in(ego)[:, None], a], dim=1)
        a = a + self.pos_embed
        temb = self.time(t_a)
        return a, temb, self.time_mod(temb).unflatten(1, (6, -1))

    def readout(self, a: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        """Velocity of the L action tokens from the final suffix states."""
        shift, scale = (self.out_table + temb[:, None]).chunk(2, dim=1)
        return self.head(self.norm_out(a[:, self.lead:]) * (1 + scale) + shift)


class ExpertStream:
    """The action expert's side of one layer-by-layer pass (beside the Wan DiT, Qwen3-VL, or
    both in tri-MoT): the suffix tokens `a` and their time modulation.  Each layer is split
    in two around the backbone's own attention: `project` (the suffix's queries, keys and
    values, which a bidirectional mask lets the backbone read) and `attend` (attention over
    the keys the caller joins — the backbone's and the suffix's own — then the update)."""

    def __init__(self, expert: ActionExpert, a: torch.Tensor, temb: torch.Tensor, mods: torch.Tensor,
                 rope: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None) -> None:
        self.expert, self.a, self.temb, self.mods, self.rope = expert, a, temb, mods, rope
        self._pending = None

    def project(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Layer i's suffix keys and values (queries kept for `attend`)."""
        layer = self.expert.layers[i]
        q, k, v, saved = layer.qkv(self.a, self.mods)
        if self.rope is not None:
            q, k = self.rope(q, k)
        self._pending = (layer, q, saved)
        return k, v

    def attend(self, keys: torch.Tensor, values: torch.Tensor, allowed: torch.Tensor | None = None,
               scale: float | None = None, keep_weights: list | None = None) -> None:
        layer, q, saved = self._pending
        self._pending = None
        if keep_weights is not None:
            out, w = attend_with_weights(q, keys, values, allowed, scale)
            keep_weights.append(w.detach())
        else:
            out = attend(q, keys, values, allowed, scale)
        self.a = layer.post(self.a, out, saved)

    def velocity(self) -> torch.Tensor:
        return self.expert.readout(self.a, self.temb)
