"""Action experts: L action tokens (plus, where the geometry says so, one leading
ego-state token E) with their own weights.

Each expert layer has its own AdaLN-6 modulation from the action timestep, its own
q/k/v/o projecting into the backbone's head geometry (so it can share the backbone's
self-attention), its own q/k norms and its own FFN. The branch joins the backbone's
keys and positions to the suffix's (`ExpertStream`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F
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
    qk_norm: str  # "across" (Wan: one RMSNorm over all heads) or "per_head" (Qwen3)
    bias: bool
    horizon: int
    pose_dim: int
    ego_dim: int
    freq_dim: int
    eps: float = 1e-6
    ego_token: bool = True  # a leading ego-state token E before the L action tokens


# Fuse an expert layer's q/k/v projections (planning only) up to this many weights in all:
# where a matmul is small enough that launching it costs more than computing it.  Larger
# layers keep their three matmuls and no second copy of the weights.
FUSE_MAX_NUMEL = 1 << 20


def _plain_linear(m: nn.Module) -> bool:
    """An `nn.Linear` itself (not a subclass, e.g. FSDP2's), without module hooks, whose
    weight is an ordinary tensor (not a DTensor shard): its forward is just F.linear."""
    return (
        type(m) is nn.Linear
        and not m._forward_pre_hooks
        and not m._forward_hooks
        and not hasattr(m.weight, "placements")
        and not nn.modules.module._global_forward_pre_hooks
        and not nn.modules.module._global_forward_hooks
    )


class TimeEmbedding(nn.Module):
    """Sinusoid of t * 1000 (Wan's 0..1000 scale) followed by an MLP."""

    def __init__(self, freq_dim: int, width: int) -> None:
        super().__init__()
        self.proj = Timesteps(num_channels=freq_dim, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.mlp = TimestepEmbedding(in_channels=freq_dim, time_embed_dim=width)
        self._freqs: dict = {}  # device -> the sinusoid's frequencies (constants)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        e = self.sinusoid(t.float() * 1000.0)
        return self.mlp(e.to(self.mlp.linear_1.weight.dtype))

    def sinusoid(self, t: torch.Tensor) -> torch.Tensor:
        """`self.proj(t)` (diffusers' get_timestep_embedding, cos then sin) bit for bit, with
        its frequencies computed once per device instead of in five ops on every call."""
        p = self.proj
        n = p.num_channels
        if n % 2 or not p.flip_sin_to_cos or p.scale != 1:
            return p(t)
        freqs = self._freqs.get(t.device)
        if freqs is None:
            half = n // 2
            with torch.inference_mode(False), torch.no_grad():  # an ordinary tensor, usable in training
                exponent = -math.log(10000) * torch.arange(start=0, end=half, dtype=torch.float32, device=t.device)
                freqs = torch.exp(exponent / (half - p.downscale_freq_shift))
            self._freqs[t.device] = freqs
        emb = t[:, None].float() * freqs[None, :]
        return torch.cat([torch.cos(emb), torch.sin(emb)], dim=-1)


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
        self._fused = None  # (weights' identity and versions, W_qkv, b_qkv): see `project_qkv`

    def project_qkv(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """to_q(x), to_k(x), to_v(x).  Without autograd (planning) and for small layers, one
        matmul against the three weights concatenated: the same products (bit for bit on
        MKL), one operator instead of three — at this size the per-operator overhead, not
        the arithmetic, is the cost.  The concatenation is rebuilt whenever a weight is
        replaced or updated in place (its tensor version moves).  Only plain `nn.Linear`s
        with plain weights and no hooks are fused: a wrapper that works through the module
        call (FSDP2 gathers a sharded weight in its pre-forward hook) keeps its three calls."""
        mods = (self.to_q, self.to_k, self.to_v)
        if (
            torch.is_grad_enabled()
            or sum(m.weight.numel() for m in mods) > FUSE_MAX_NUMEL
            or not all(_plain_linear(m) for m in mods)
        ):
            return self.to_q(x), self.to_k(x), self.to_v(x)
        params = [m.weight for m in mods] + ([m.bias for m in mods] if self.g.bias else [])
        key = tuple((t.data_ptr(), t._version, t.device) for t in params)
        if self._fused is None or self._fused[0] != key:
            with torch.inference_mode(False), torch.no_grad():
                w = torch.cat([m.weight for m in mods])
                b = torch.cat([m.bias for m in mods]) if self.g.bias else None
            self._fused = (key, w, b, [m.out_features for m in mods])
        _, w, b, sizes = self._fused
        return F.linear(x, w, b).split(sizes, dim=-1)

    def _heads(self, x: torch.Tensor, norm: nn.Module) -> torch.Tensor:
        hd = self.g.head_dim
        if self.g.qk_norm == "across":
            return norm(x).unflatten(-1, (-1, hd)).transpose(1, 2)
        return norm(x.unflatten(-1, (-1, hd))).transpose(1, 2)

    def qkv(self, a: torch.Tensor, mods: torch.Tensor):
        """a [B, S, W], mods [B, 6, W] -> q [B, Hq, S, D], k, v [B, Hk, S, D], saved modulation."""
        shift, scale, gate, c_shift, c_scale, c_gate = (self.scale_shift_table + mods).chunk(6, dim=1)
        x = self.norm1(a) * (1 + scale) + shift
        q, k, v = self.project_qkv(x)
        q = self._heads(q, self.norm_q)
        k = self._heads(k, self.norm_k)
        v = v.unflatten(-1, (-1, self.g.head_dim)).transpose(1, 2)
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
        return self.head(self.norm_out(a[:, self.lead :]) * (1 + scale) + shift)


class ExpertStream:
    """The action expert's side of one layer-by-layer pass (beside the Wan DiT, Qwen3-VL, or
    both in tri-MoT): the suffix tokens `a` and their time modulation.  Each layer is split
    in two around the backbone's own attention: `project` (the suffix's queries, keys and
    values, which a bidirectional mask lets the backbone read) and `attend` (attention over
    the keys the caller joins — the backbone's and the suffix's own — then the update)."""

    def __init__(
        self,
        expert: ActionExpert,
        a: torch.Tensor,
        temb: torch.Tensor,
        mods: torch.Tensor,
        rope: Callable[[torch.Tensor, torch.Tensor], tuple[torch.Tensor, torch.Tensor]] | None = None,
    ) -> None:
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

    def attend(
        self,
        keys: torch.Tensor,
        values: torch.Tensor,
        allowed: torch.Tensor | None = None,
        scale: float | None = None,
        keep_weights: list | None = None,
    ) -> None:
        layer, q, saved = self._pending
        self._pending = None
        if keep_weights is not None:
            out, w = attend_with_weights(q, keys, values, allowed, scale)
            keep_weights.append(w.detach())
        else:
            out = attend(q, keys, values, allowed, scale)
        self.a = layer.post(self.a, out, saved)

    def drop(self) -> None:
        """End the stream after `project`: the last layer's keys were all that was needed
        (nothing reads this stream's actions), so its update is not computed."""
        self._pending = None
        self.a = None

    def velocity(self) -> torch.Tensor:
        if self.a is None:
            raise RuntimeError("ExpertStream: dropped before its last update, it has no velocity")
        return self.expert.readout(self.a, self.temb)
