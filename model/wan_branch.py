"""The WAM branch: Dual-MoT over diffusers' `WanTransformer3DModel`.

Video tokens run through each `WanTransformerBlock`'s own submodules (norm1/2/3, attn1
q/k/v/out with the across-heads RMSNorm, Wan's 3-D RoPE, attn2 text cross-attention,
FFN, scale_shift_table modulation). The action expert's tokens share attn1: they attend
to the video keys and their own; with the prefix mask the video never attends to them,
so the video's per-layer keys/values can be cached exactly.

attn2 cross-attends to the instruction's umT5 features as Wan2.2 was trained: encoded
once per distinct text by the latent cache (drive/cache/text.py), zero past the text's
tokens, projected by the DiT's own `condition_embedder.text_embedder`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn

from .attention import attend
from .counters import LayerCounter
from .expert import ActionExpert, ExpertGeometry, ExpertStream


def wan_rope(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Wan's interleaved (even/odd) rotary embedding; x [..., D], cos/sin broadcastable."""
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)
    c, s = cos[..., 0::2], sin[..., 1::2]
    return torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], dim=-1).flatten(-2).type_as(x)


def wan_rope_pair(q: torch.Tensor, k: torch.Tensor, c: torch.Tensor, s: torch.Tensor):
    """`wan_rope` of q and of k [B, H, S, D] in one set of elementwise ops over both (the
    same products, bit for bit); c = cos[..., 0::2], s = sin[..., 1::2] taken beforehand."""
    hq = q.shape[1]
    x = torch.cat([q, k], dim=1)
    x1, x2 = x.unflatten(-1, (-1, 2)).unbind(-1)
    out = torch.stack([x1 * c - x2 * s, x1 * s + x2 * c], dim=-1).flatten(-2).type_as(x)
    return out[:, :hq], out[:, hq:]


@dataclass
class VideoKV:
    """Per-layer post-RoPE video keys/values [B, H, N, D] plus the latent grid they came from."""

    keys: list[torch.Tensor] = field(default_factory=list)
    values: list[torch.Tensor] = field(default_factory=list)
    frames: int = 0
    # the action tokens' rotary tables (cos[..., 0::2], sin[..., 1::2]) per suffix length:
    # fixed by the frames, so the recording pass computes them for every later step
    suffix_rope: dict = field(default_factory=dict)


@dataclass
class VideoTokens:
    h: torch.Tensor  # [B, N, inner]
    tproj: torch.Tensor  # [B, N, 6, inner]
    temb: torch.Tensor  # [B, N, inner]
    rope: tuple[torch.Tensor, torch.Tensor]  # [1, 1, N, D] each
    ctx: torch.Tensor  # [B, Lt, inner]
    shape: tuple[int, ...]  # (B, C, T, H, W) of the latent input


class WanBranch(nn.Module):
    def __init__(
        self, dit: nn.Module, expert_geometry: ExpertGeometry | None, text_dim: int, counter: LayerCounter
    ) -> None:
        super().__init__()
        self.dit = dit
        # No expert when another module (the Tri-MoT expert) owns the action tokens.
        self.expert = None if expert_geometry is None else ActionExpert(expert_geometry)
        # The text context is the cached umT5 features (batch key `text_features`).
        self.text_dim = text_dim
        self.counter = counter

    @property
    def depth(self) -> int:
        return len(self.dit.blocks)

    @property
    def heads(self) -> int:
        return self.dit.config.num_attention_heads

    def text_context(self, features: torch.Tensor) -> torch.Tensor:
        """Cached umT5 features [B, Lt, text_dim] (zero past each text) -> the DiT's text input."""
        if features.ndim != 3 or features.shape[-1] != self.text_dim:
            raise ValueError(f"text features must be [B, Lt, {self.text_dim}], got {list(features.shape)}")
        return features

    def video_tokens(self, x_v: torch.Tensor, t_tokens: torch.Tensor, text: torch.Tensor) -> VideoTokens:
        """x_v [B, C, T, H, W] latents, t_tokens [B, N] on Wan's 0..1000 scale, text [B, Lt, text_dim]."""
        dit = self.dit
        cos, sin = dit.rope(x_v)  # [1, N, 1, D]
        h = dit.patch_embedding(x_v).flatten(2).transpose(1, 2).contiguous()
        n = t_tokens.shape[1]
        temb, tproj, ctx, _ = dit.condition_embedder(t_tokens.flatten(), text, None, timestep_seq_len=n)
        tproj = tproj.unflatten(2, (6, -1))
        return VideoTokens(h, tproj, temb, (cos.transpose(1, 2), sin.transpose(1, 2)), ctx, tuple(x_v.shape))

    def action_rope(self, frames: int, length: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Suffix positions continue after the last latent frame on the time axis (h = w = 0)."""
        rope = self.dit.rope
        sizes = [rope.t_dim, rope.h_dim, rope.w_dim]
        out = []
        for table in (rope.freqs_cos, rope.freqs_sin):
            t, hh, ww = table.split(sizes, dim=1)
            rows = torch.cat([t[frames : frames + length], hh[:1].expand(length, -1), ww[:1].expand(length, -1)], dim=1)
            out.append(rows[None, None].float())
        return out[0], out[1]

    def video_output(self, h: torch.Tensor, temb: torch.Tensor, shape: tuple[int, ...]) -> torch.Tensor:
        dit = self.dit
        b, _, f, hh, ww = shape
        p_t, p_h, p_w = dit.config.patch_size
        shift, scale = (dit.scale_shift_table.unsqueeze(0) + temb.unsqueeze(2)).chunk(2, dim=2)
        h = (dit.norm_out(h.float()) * (1 + scale.squeeze(2)) + shift.squeeze(2)).type_as(h)
        h = dit.proj_out(h)
        h = h.reshape(b, f // p_t, hh // p_h, ww // p_w, p_t, p_h, p_w, -1)
        h = h.permute(0, 7, 1, 4, 2, 5, 3, 6)
        return h.flatten(6, 7).flatten(4, 5).flatten(2, 3)


class WanRun:
    """One forward pass of the WAM branch, advanced layer by layer (so CAB can interleave).

    `video` set: the backbone runs this pass (optionally recording its keys/values into
    `record`). `video` None: the layer keys/values come from `cache`.
    `expert` None: backbone only (the parity path).
    `kv_only_last`: the caller wants no video velocity from this pass, so the last layer
    computes only its keys/values (what the suffix and a recording read) and skips the
    video's own attention, cross-attention and FFN, whose output nothing reads.
    `expert_keys_only`: the suffix runs only for the keys a bidirectional mask lets the
    video read (a video-only step discards the actions' velocity): its last layer's
    update and its readout are skipped.
    """

    def __init__(
        self,
        branch: WanBranch,
        video: VideoTokens | None,
        cache: VideoKV | None,
        suffix: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
        mask: str = "prefix",
        record: VideoKV | None = None,
        kv_only_last: bool = False,
        expert_keys_only: bool = False,
    ) -> None:
        if video is None and cache is None:
            raise ValueError("WanRun needs video tokens or a video cache")
        self.b = branch
        self.video = video
        self.h = None if video is None else video.h
        self.kv_only_last = kv_only_last
        self.expert_keys_only = expert_keys_only
        self.trimmed = False
        self.cache = cache
        self.record = record
        self.mask = mask
        frames = video.shape[2] if video is not None else cache.frames
        if record is not None:
            record.frames = frames
        self.expert = None
        if suffix is not None:  # (tokens, time embedding, modulation) of the action expert
            length = suffix[0].shape[1]
            tables = cache.suffix_rope.get(length) if video is None else None
            if tables is None:
                cos, sin = branch.action_rope(frames, length)
                tables = (cos[..., 0::2], sin[..., 1::2])
                if record is not None:
                    record.suffix_rope[length] = tables
            c, s = tables
            self.expert = ExpertStream(branch.expert, *suffix, rope=lambda q, k: wan_rope_pair(q, k, c, s))

    @property
    def depth(self) -> int:
        return self.b.depth

    def layer(self, i: int) -> None:
        blk = self.b.dit.blocks[i]
        attn1 = blk.attn1
        trim = self.h is not None and self.kv_only_last and i == self.depth - 1
        if self.h is not None:
            h = self.h
            mods = (blk.scale_shift_table.unsqueeze(0) + self.video.tproj.float()).chunk(6, dim=2)
            shift, scale, gate, c_shift, c_scale, c_gate = (m.squeeze(2) for m in mods)
            nh = (blk.norm1(h.float()) * (1 + scale) + shift).type_as(h)
            cos, sin = self.video.rope
            if not trim:
                q = wan_rope(attn1.norm_q(attn1.to_q(nh)).unflatten(2, (attn1.heads, -1)).transpose(1, 2), cos, sin)
            k = wan_rope(attn1.norm_k(attn1.to_k(nh)).unflatten(2, (attn1.heads, -1)).transpose(1, 2), cos, sin)
            v = attn1.to_v(nh).unflatten(2, (attn1.heads, -1)).transpose(1, 2)
            if self.record is not None:
                self.record.keys.append(k)
                self.record.values.append(v)
            self.b.counter["video_layer"] += 1
        else:
            k, v = self.cache.keys[i], self.cache.values[i]

        if self.expert is not None:
            ka, va = self.expert.project(i)
            self.b.counter["wam_expert_layer"] += 1

        if trim:
            self.h, self.trimmed = None, True
        if self.h is not None:
            if self.expert is not None and self.mask == "bidirectional":
                out = attend(q, torch.cat([k, ka], 2), torch.cat([v, va], 2))
            else:
                out = attend(q, k, v)
            out = out.transpose(1, 2).flatten(2, 3).type_as(q)
            out = attn1.to_out[1](attn1.to_out[0](out))
            h = (h.float() + out * gate).type_as(h)
            nh = blk.norm2(h.float()).type_as(h)
            h = h + blk.attn2(nh, self.video.ctx, None, None)
            nh = (blk.norm3(h.float()) * (1 + c_scale) + c_shift).type_as(h)
            self.h = (h.float() + blk.ffn(nh).float() * c_gate).type_as(h)

        if self.expert is not None:
            if self.expert_keys_only and i == self.depth - 1:
                self.expert.drop()
            else:
                self.expert.attend(torch.cat([k, ka], 2), torch.cat([v, va], 2))

    def video_velocity(self) -> torch.Tensor | None:
        if self.trimmed:
            raise RuntimeError("WanRun: this pass ran with kv_only_last and has no video velocity")
        if self.h is None:
            return None
        return self.b.video_output(self.h, self.video.temb, self.video.shape)

    def action_velocity(self) -> torch.Tensor:
        return self.expert.velocity()
