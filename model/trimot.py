"""Tri-MoT baseline: one action expert in a single shared attention over VLM tokens,
video tokens and action tokens, plus the analysis of where its attention goes.

Expert layer i pairs with video layer i and VLM layer round(i * (Lq - 1) / (Lv - 1)).
Its queries use the video head geometry (Hv heads with the across-heads RMSNorm); the
VLM's key/value heads are shared GQA-style (query head h reads VLM kv head h * Hk // Hv).
The two backbones use different RoPE systems, so the action tokens carry learned
positions only and their q/k are not rotated. The backbones keep their own attention
(prefix mask): neither attends to the action tokens nor to each other.
"""

from __future__ import annotations

from pathlib import Path

import torch

from .attention import key_mask
from .expert import ExpertStream
from .qwen_branch import PrefixInputs, PrefixKV, QwenBranch, QwenRun
from .wan_branch import VideoKV, VideoTokens, WanBranch, WanRun


def vlm_layer_for(i: int, video_depth: int, vlm_depth: int) -> int:
    if video_depth == 1:
        return vlm_depth - 1
    return round(i * (vlm_depth - 1) / (video_depth - 1))


class TriRun:
    def __init__(
        self,
        video: WanBranch,
        vlm: QwenBranch,
        expert,
        video_tokens: VideoTokens | None,
        video_cache: VideoKV | None,
        prefix: PrefixInputs | None,
        prefix_cache: PrefixKV | None,
        suffix: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
        record_video: VideoKV | None = None,
        record_prefix: PrefixKV | None = None,
        keep_weights: bool = False,
    ) -> None:
        self.video, self.vlm, self.expert = video, vlm, expert
        if prefix is not None:
            rec = record_prefix if record_prefix is not None else PrefixKV()
            q = QwenRun(vlm, prefix, None, None, record=rec)
            for j in range(q.depth):
                q.layer(j)
            self.pkv = rec
        else:
            self.pkv = prefix_cache
        self.vkv = video_cache if video_tokens is None else (record_video if record_video is not None else VideoKV())
        self.vrun = WanRun(video, video_tokens, video_cache, None, record=None if video_tokens is None else self.vkv)
        self.stream = ExpertStream(expert, *suffix)
        b, s = suffix[0].shape[:2]
        n = self.vkv.keys[0].shape[2] if video_tokens is None else video_tokens.h.shape[1]
        self.sizes = (self.pkv.valid.shape[1], n, s)
        ones = torch.ones(b, 1, 1, n + s, dtype=torch.bool, device=suffix[0].device)
        self.allowed = torch.cat([key_mask(self.pkv.valid), ones], dim=-1)
        hv = video.heads
        hk = self.pkv.keys[0].shape[1]
        self.head_map = (torch.arange(hv, device=suffix[0].device) * hk) // hv
        self.keep_weights = keep_weights
        self.weights: list[torch.Tensor] = []

    @property
    def depth(self) -> int:
        return self.video.depth

    def layer(self, i: int) -> None:
        self.vrun.layer(i)
        vk, vv = self.vkv.keys[i], self.vkv.values[i]
        j = vlm_layer_for(i, self.video.depth, self.vlm.depth)
        pk, pv = self.pkv.keys[j][:, self.head_map], self.pkv.values[j][:, self.head_map]
        ka, va = self.stream.project(i)
        self.stream.attend(
            torch.cat([pk, vk, ka], 2),
            torch.cat([pv, vv, va], 2),
            self.allowed,
            keep_weights=self.weights if self.keep_weights else None,
        )
        self.video.counter["trimot_expert_layer"] += 1

    def video_velocity(self):
        return self.vrun.video_velocity()

    def action_velocity(self) -> torch.Tensor:
        return self.stream.velocity()


def attention_shares(weights: list[torch.Tensor], sizes: tuple[int, int, int]) -> dict[str, list[float]]:
    """Per layer, the share of the action tokens' attention on VLM, video and action keys.

    weights: per layer [B, H, S, P + N + S]; only the L action-token queries count (the
    ego token, which the Tri-MoT expert has whatever `ego_token` says, is skipped),
    averaged over batch, heads and queries.
    """
    p, n, s = sizes
    out = {"vlm": [], "video": [], "action": []}
    for w in weights:
        w = w[:, :, 1:]
        out["vlm"].append(w[..., :p].sum(-1).mean().item())
        out["video"].append(w[..., p : p + n].sum(-1).mean().item())
        out["action"].append(w[..., p + n :].sum(-1).mean().item())
    return out


def plot_attention_shares(shares: dict[str, list[float]], path: str | Path) -> Path:
    """Stacked bars per layer (the paper's Fig. 2 view), written atomically as PNG."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from artifacts.atomic import write_bytes

    layers = list(range(len(shares["vlm"])))
    fig, ax = plt.subplots(figsize=(max(4, 0.3 * len(layers) + 2), 3))
    bottom = [0.0] * len(layers)
    for key, color in (("vlm", "tab:blue"), ("video", "tab:orange"), ("action", "tab:gray")):
        ax.bar(layers, shares[key], bottom=bottom, label=key, color=color)
        bottom = [b + v for b, v in zip(bottom, shares[key])]
    ax.set_xlabel("expert layer")
    ax.set_ylabel("attention share")
    ax.set_ylim(0, 1)
    ax.legend(loc="upper right", fontsize="small")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    path = Path(path)
    write_bytes(path, buf.getvalue())
    return path
