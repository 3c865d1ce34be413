"""Cerebellar Intent Fusion, its ablation alternatives, and the fused-velocity decoder.

CIF layout (paper config, 49,308,672 parameters = the paper's 49.3M): per-stream input
projections to the shared width D (with bias), a learnable source embedding per stream,
an action-timestep embedding (a D-wide sinusoid and one Linear D -> D; `time="mlp"` is
the older freq_dim sinusoid + 2-layer MLP), `fusion_layers` Transformer layers each with
an AdaLN-6 projection (SiLU, Linear D -> 6D) of the time embedding, biased q/k/v/o
self-attention and a SwiGLU FFN (no bias), then a parameter-free final LayerNorm; the 2L
tokens are split back per stream and averaged. docs/model.md says why this layout.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F
from diffusers.models.embeddings import Timesteps

from .attention import attend
from .expert import TimeEmbedding


class WidthTimeEmbedding(nn.Module):
    """Sinusoid of t * 1000 at the full width D (as pi0 embeds its action time), then one
    Linear D -> D; each AdaLN's SiLU + Linear makes the second layer of the time MLP."""

    def __init__(self, width: int) -> None:
        super().__init__()
        self.proj = Timesteps(num_channels=width, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.linear = nn.Linear(width, width)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        e = self.proj(t.float() * 1000.0)
        return self.linear(e.to(self.linear.weight.dtype))


class AdaLNBlock(nn.Module):
    def __init__(self, dim: int, heads: int, ffn: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.heads = heads
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))
        self.norm1 = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim, eps=eps, elementwise_affine=False)
        self.gate_proj = nn.Linear(dim, ffn, bias=False)
        self.up_proj = nn.Linear(dim, ffn, bias=False)
        self.down_proj = nn.Linear(ffn, dim, bias=False)

    def forward(self, x: torch.Tensor, temb: torch.Tensor) -> torch.Tensor:
        shift, scale, gate, c_shift, c_scale, c_gate = self.ada(temb)[:, None].chunk(6, dim=-1)
        h = self.norm1(x) * (1 + scale) + shift
        q, k, v = (t.unflatten(-1, (self.heads, -1)).transpose(1, 2) for t in self.qkv(h).chunk(3, dim=-1))
        x = x + gate * self.out(attend(q, k, v).transpose(1, 2).flatten(2))
        h = self.norm2(x) * (1 + c_scale) + c_shift
        return x + c_gate * self.down_proj(F.silu(self.gate_proj(h)) * self.up_proj(h))


class CIF(nn.Module):
    def __init__(
        self,
        wam_dim: int,
        vla_dim: int,
        dim: int,
        layers: int,
        heads: int,
        ffn: int,
        freq_dim: int,
        time: str = "linear",
    ) -> None:
        super().__init__()
        if time not in ("linear", "mlp"):
            raise ValueError(f"CIF time embedding {time!r} unknown (use linear, mlp)")
        self.proj_wam = nn.Linear(wam_dim, dim)
        self.proj_vla = nn.Linear(vla_dim, dim)
        self.source = nn.Parameter(torch.randn(2, dim) * 0.02)
        self.time = WidthTimeEmbedding(dim) if time == "linear" else TimeEmbedding(freq_dim, dim)
        self.blocks = nn.ModuleList(AdaLNBlock(dim, heads, ffn) for _ in range(layers))
        self.norm = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)

    def forward(self, a_wam: torch.Tensor, a_vla: torch.Tensor, t_a: torch.Tensor) -> torch.Tensor:
        n = a_wam.shape[1]
        x = torch.cat([self.proj_wam(a_wam) + self.source[0], self.proj_vla(a_vla) + self.source[1]], dim=1)
        temb = self.time(t_a)
        for blk in self.blocks:
            x = blk(x, temb)
        x = self.norm(x)
        return 0.5 * (x[:, :n] + x[:, n:])


class MLPFusion(nn.Module):
    """Ablation: an MLP over the channel-concatenated tokens (`layers` hidden layers)."""

    def __init__(self, wam_dim: int, vla_dim: int, dim: int, layers: int) -> None:
        super().__init__()
        mods: list[nn.Module] = [nn.Linear(wam_dim + vla_dim, dim)]
        for _ in range(max(layers, 1) - 1):
            mods += [nn.GELU(approximate="tanh"), nn.Linear(dim, dim)]
        self.mlp = nn.Sequential(*mods)

    def forward(self, a_wam, a_vla, t_a):
        return self.mlp(torch.cat([a_wam, a_vla], dim=-1))


class GatedFusion(nn.Module):
    """Ablation: Z = g * P_w a_w + (1 - g) * P_v a_v with a per-channel sigmoid gate."""

    def __init__(self, wam_dim: int, vla_dim: int, dim: int) -> None:
        super().__init__()
        self.proj_wam = nn.Linear(wam_dim, dim)
        self.proj_vla = nn.Linear(vla_dim, dim)
        self.gate = nn.Linear(2 * dim, dim)

    def forward(self, a_wam, a_vla, t_a):
        pw, pv = self.proj_wam(a_wam), self.proj_vla(a_vla)
        g = torch.sigmoid(self.gate(torch.cat([pw, pv], dim=-1)))
        return g * pw + (1 - g) * pv


class MeanFusion(nn.Module):
    """CAB-only row: no fusion network, Z is the mean of the two streams."""

    def forward(self, a_wam, a_vla, t_a):
        return 0.5 * (a_wam + a_vla)


class FuseDecoder(nn.Module):
    """D_fuse(Z, t_a): AdaLN on the action time, then a 2-layer MLP to the pose velocity."""

    def __init__(self, dim: int, pose_dim: int, freq_dim: int) -> None:
        super().__init__()
        self.time = TimeEmbedding(freq_dim, dim)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))
        self.norm = nn.LayerNorm(dim, eps=1e-6, elementwise_affine=False)
        self.fc1 = nn.Linear(dim, dim)
        self.fc2 = nn.Linear(dim, pose_dim)

    def forward(self, z: torch.Tensor, t_a: torch.Tensor) -> torch.Tensor:
        shift, scale = self.ada(self.time(t_a))[:, None].chunk(2, dim=-1)
        h = self.norm(z) * (1 + scale) + shift
        return self.fc2(F.gelu(self.fc1(h), approximate="tanh"))


def build_fusion(
    kind: str,
    wam_dim: int,
    vla_dim: int,
    dim: int,
    layers: int,
    heads: int,
    ffn: int,
    freq_dim: int,
    cif_time: str = "linear",
) -> tuple[nn.Module, int]:
    """-> (fusion module, width of Z). `cif_time` is CIF's time embedding (`CIF(time=...)`)."""
    if kind == "cif":
        return CIF(wam_dim, vla_dim, dim, layers, heads, ffn, freq_dim, cif_time), dim
    if kind == "mlp":
        return MLPFusion(wam_dim, vla_dim, dim, layers), dim
    if kind == "gated":
        return GatedFusion(wam_dim, vla_dim, dim), dim
    if wam_dim != vla_dim:
        raise ValueError("mean fusion needs experts of equal width")
    return MeanFusion(), wam_dim
