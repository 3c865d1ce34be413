"""The VLA branch: Dual-MoT over transformers' Qwen3-VL.

The vision tower (with DeepStack mergers) runs unchanged on the camera views. The
semantic tokens U (vision-start, image tokens, vision-end per view, then the
instruction) run through each `Qwen3VLTextDecoderLayer`'s own submodules (RMSNorms,
q/k/v/o, per-head q/k norms, interleaved M-RoPE, SwiGLU MLP) with the backbone's causal
mask, and DeepStack features are added after the first layers. The action expert's
suffix [E, a_1..a_L] attends to U and to itself; its positions continue after the last
valid prefix token, text-style on all three M-RoPE axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
import torch.nn as nn
import torch.nn.functional as F
from transformers.models.qwen3_vl.modeling_qwen3_vl import apply_rotary_pos_emb, rotate_half

from .attention import attend, key_mask
from .counters import LayerCounter
from .expert import ActionExpert, ExpertGeometry, ExpertStream


@dataclass
class PrefixInputs:
    embeds: torch.Tensor  # [B, P, hidden]
    valid: torch.Tensor  # [B, P] bool (False = instruction padding)
    pos: torch.Tensor  # [3, B, P] M-RoPE position ids
    visual_mask: torch.Tensor  # [B, P] bool, image tokens
    deepstack: list[torch.Tensor]  # each [B * n_image_tokens, hidden]
    suffix_start: torch.Tensor  # [B] first suffix position


@dataclass
class PrefixKV:
    keys: list[torch.Tensor] = field(default_factory=list)  # [B, Hk, P, D] post-RoPE
    values: list[torch.Tensor] = field(default_factory=list)
    valid: torch.Tensor | None = None
    suffix_start: torch.Tensor | None = None
    # per (suffix length, dtype): the suffix's rotary tables (unsqueezed over heads) and
    # the keys it may attend to; fixed by the prefix, so recorded once for every later step
    suffix: dict = field(default_factory=dict)


def rope_pair(q: torch.Tensor, k: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor):
    """`apply_rotary_pos_emb(q, k, cos, sin)` (cos/sin already unsqueezed over heads) in one
    set of elementwise ops over q and k joined on the head axis: the same values, bit for bit."""
    hq = q.shape[1]
    x = torch.cat([q, k], dim=1)
    out = (x * cos) + (rotate_half(x) * sin)
    return out[:, :hq], out[:, hq:]


def patchify(images: torch.Tensor, patch: int, merge: int, temporal: int, mean, std):
    """uint8 [N, 3, H, W] -> Qwen3-VL pixel_values [N * gh * gw, 3 * temporal * patch^2], grid_thw.

    Same layout as the Qwen2-VL image processor: rescale, normalise, group patches by
    merge window, repeat the single frame over the temporal patch.
    """
    n, c, hgt, wid = images.shape
    x = images.float() / 255.0
    dev = images.device
    x = (x - torch.tensor(mean, device=dev).view(1, c, 1, 1)) / torch.tensor(std, device=dev).view(1, c, 1, 1)
    gh, gw = hgt // patch, wid // patch
    x = x.reshape(n, c, gh // merge, merge, patch, gw // merge, merge, patch)
    x = x.permute(0, 2, 5, 3, 6, 1, 4, 7).unsqueeze(6)
    x = x.expand(-1, -1, -1, -1, -1, -1, temporal, -1, -1)
    x = x.reshape(n * gh * gw, c * temporal * patch * patch)
    grid = torch.tensor([[1, gh, gw]] * n, dtype=torch.long, device=dev)
    return x, grid


class MatmulPatchProjection(nn.Module):
    """Qwen3-VL's patch projection, a `Conv3d` whose kernel equals its stride, as one matmul
    on the flattened patches.

    Each output is one flattened patch volume dotted with one flattened filter: the same
    function, its sums taken in another order (within 1e-5 of transformers',
    `tests/model/test_parity.py`). On CPU the convolution's backward costs about ten times
    the matmul's (docs/performance.md). It holds the convolution's own `weight` and `bias`,
    so parameter names, shapes and state-dict keys are unchanged, and it is the leaf module
    whose forward runs (FSDP2 gathers a sharded weight in that forward's hook).
    """

    def __init__(self, conv: nn.Conv3d) -> None:
        super().__init__()
        if tuple(conv.kernel_size) != tuple(conv.stride) or any(conv.padding) or conv.groups != 1:
            raise ValueError(f"not a patch projection: {conv}")
        self.weight = conv.weight
        self.bias = conv.bias

    def forward(self, volumes: torch.Tensor) -> torch.Tensor:
        """[N, C, T, P, P] patch volumes -> [N, out, 1, 1, 1], as the convolution gives."""
        out = F.linear(volumes.flatten(1), self.weight.flatten(1), self.bias)
        return out.view(out.shape[0], -1, 1, 1, 1)


def prefix_positions(views: int, grid_h: int, grid_w: int, text_len: int) -> tuple[torch.Tensor, int]:
    """M-RoPE ids [3, P] for [vs, image, ve] * views + text, as Qwen3-VL's get_rope_index."""
    parts, cur = [], 0
    for _ in range(views):
        parts.append(torch.full((3, 1), cur))
        cur += 1
        hh, ww = torch.meshgrid(torch.arange(grid_h), torch.arange(grid_w), indexing="ij")
        parts.append(torch.stack([torch.zeros(grid_h * grid_w, dtype=torch.long), hh.flatten(), ww.flatten()]) + cur)
        cur += max(grid_h, grid_w)
        parts.append(torch.full((3, 1), cur))
        cur += 1
    text_start = cur
    parts.append(torch.arange(text_len).view(1, -1).expand(3, -1) + cur)
    return torch.cat(parts, dim=1).long(), text_start


class QwenBranch(nn.Module):
    def __init__(
        self,
        vlm: nn.Module,
        expert_geometry: ExpertGeometry | None,
        tokenizer,
        image_mean,
        image_std,
        counter: LayerCounter,
    ) -> None:
        super().__init__()
        self.vlm = vlm  # Qwen3VLModel (.visual, .language_model)
        vlm.visual.patch_embed.proj = MatmulPatchProjection(vlm.visual.patch_embed.proj)
        # No expert when another module (the Tri-MoT expert) owns the action tokens.
        self.expert = None if expert_geometry is None else ActionExpert(expert_geometry)
        self.tokenizer = tokenizer
        self.image_mean = tuple(image_mean)
        self.image_std = tuple(image_std)
        self.counter = counter

    @property
    def lm(self):
        return self.vlm.language_model

    @property
    def depth(self) -> int:
        return len(self.lm.layers)

    def pixel_values(self, images: torch.Tensor):
        vc = self.vlm.config.vision_config
        b, v = images.shape[:2]
        return patchify(
            images.reshape(b * v, *images.shape[2:]),
            vc.patch_size,
            vc.spatial_merge_size,
            vc.temporal_patch_size,
            self.image_mean,
            self.image_std,
        )

    def prefix_inputs(self, images: torch.Tensor, instruction: torch.Tensor) -> PrefixInputs:
        ids, text_valid = self.tokenizer(instruction)
        pixels, grid = self.pixel_values(images)
        return self.prefix_from(pixels, grid, images.shape[1], ids.to(images.device), text_valid.to(images.device))

    def prefix_from(
        self, pixels: torch.Tensor, grid: torch.Tensor, views: int, ids: torch.Tensor, text_valid: torch.Tensor
    ) -> PrefixInputs:
        cfg = self.vlm.config
        merge = cfg.vision_config.spatial_merge_size
        b = ids.shape[0]
        vis = self.vlm.visual(pixels.to(self.lm.embed_tokens.weight.dtype), grid_thw=grid, return_dict=True)
        self.counter["vlm_vision"] += 1
        gh, gw = int(grid[0, 1]) // merge, int(grid[0, 2]) // merge
        n_img = gh * gw
        emb = self.lm.embed_tokens
        hidden = emb.weight.shape[1]
        img = vis.pooler_output.reshape(b, views, n_img, hidden)
        special = emb(torch.tensor([cfg.vision_start_token_id, cfg.vision_end_token_id], device=ids.device))
        blocks = torch.cat([special[0].expand(b, views, 1, hidden), img, special[1].expand(b, views, 1, hidden)], 2)
        embeds = torch.cat([blocks.flatten(1, 2), emb(ids)], dim=1)
        n_vis = views * (n_img + 2)
        valid = torch.cat([torch.ones(b, n_vis, dtype=torch.bool, device=ids.device), text_valid], 1)
        one = torch.tensor([False] + [True] * n_img + [False], device=ids.device).repeat(views)
        visual_mask = torch.cat([one, torch.zeros(ids.shape[1], dtype=torch.bool, device=ids.device)])
        visual_mask = visual_mask.expand(b, -1)
        pos, text_start = prefix_positions(views, gh, gw, ids.shape[1])
        pos = pos.to(ids.device)[:, None].expand(3, b, -1)
        suffix_start = text_start + text_valid.long().sum(-1)
        return PrefixInputs(embeds, valid, pos, visual_mask, list(vis.deepstack_features), suffix_start)


class QwenRun:
    """One forward pass of the VLA branch, advanced layer by layer.

    `prefix` set: the semantic tokens run this pass (optionally recording keys/values
    into `record`). `prefix` None: the keys/values come from `cache`.
    `kv_only_last`: nothing reads the semantic tokens' final states (`prefix_hidden`), so
    the last layer computes only its keys/values and skips their attention and MLP.
    """

    def __init__(
        self,
        branch: QwenBranch,
        prefix: PrefixInputs | None,
        cache: PrefixKV | None,
        suffix: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
        mask: str = "prefix",
        record: PrefixKV | None = None,
        kv_only_last: bool = False,
    ) -> None:
        if prefix is None and cache is None:
            raise ValueError("QwenRun needs prefix inputs or a prefix cache")
        self.b = branch
        self.p = prefix
        self.h = None if prefix is None else prefix.embeds
        self.kv_only_last = kv_only_last
        self.trimmed = False
        self.cache = cache
        self.record = record
        self.mask = mask
        self.expert = None
        lm = branch.lm
        src = prefix if prefix is not None else cache
        self.valid = src.valid
        if record is not None:
            record.valid, record.suffix_start = src.valid, src.suffix_start
        if prefix is not None:
            self.rope_p = lm.rotary_emb(self.h, prefix.pos)
            p = prefix.embeds.shape[1]
            causal = torch.ones(p, p, dtype=torch.bool, device=self.h.device).tril()
            self.allowed_p = causal[None, None] & key_mask(self.valid)
        if suffix is not None:  # (tokens, time embedding, modulation) of the action expert
            tokens = suffix[0]
            b, s = tokens.shape[:2]
            key = (s, tokens.dtype)
            known = cache.suffix.get(key) if prefix is None else None
            if known is None:
                pos_a = (src.suffix_start[:, None] + torch.arange(s, device=tokens.device)).expand(3, b, s)
                cos, sin = lm.rotary_emb(tokens, pos_a)
                ones = torch.ones(b, 1, 1, s, dtype=torch.bool, device=tokens.device)
                known = (cos.unsqueeze(1), sin.unsqueeze(1), torch.cat([key_mask(self.valid), ones], dim=-1))
                if record is not None:
                    record.suffix[key] = known
            cos_u, sin_u, self.allowed_a = known
            self.expert = ExpertStream(branch.expert, *suffix, rope=lambda q, k: rope_pair(q, k, cos_u, sin_u))
            if prefix is not None and mask == "bidirectional":
                ones = torch.ones(b, 1, 1, s, dtype=torch.bool, device=tokens.device)
                self.allowed_p = torch.cat([self.allowed_p.expand(b, 1, -1, -1), ones.expand(b, 1, p, s)], -1)

    @property
    def depth(self) -> int:
        return self.b.depth

    def layer(self, i: int) -> None:
        layer = self.b.lm.layers[i]
        attn = layer.self_attn
        hd = attn.head_dim
        if self.h is not None:
            h = self.h
            x = layer.input_layernorm(h)
            shape = (*x.shape[:-1], -1, hd)
            q = attn.q_norm(attn.q_proj(x).view(shape)).transpose(1, 2)
            k = attn.k_norm(attn.k_proj(x).view(shape)).transpose(1, 2)
            v = attn.v_proj(x).view(shape).transpose(1, 2)
            q, k = apply_rotary_pos_emb(q, k, *self.rope_p)
            if self.record is not None:
                self.record.keys.append(k)
                self.record.values.append(v)
            self.b.counter["vlm_layer"] += 1
        else:
            k, v = self.cache.keys[i], self.cache.values[i]

        if self.expert is not None:
            ka, va = self.expert.project(i)
            self.b.counter["vla_expert_layer"] += 1

        if self.h is not None and self.kv_only_last and i == self.depth - 1:
            self.h, self.trimmed = None, True
        if self.h is not None:
            if self.expert is not None and self.mask == "bidirectional":
                out = attend(q, torch.cat([k, ka], 2), torch.cat([v, va], 2), self.allowed_p, attn.scaling)
            else:
                out = attend(q, k, v, self.allowed_p, attn.scaling)
            h = h + attn.o_proj(out.transpose(1, 2).reshape(*h.shape[:-1], -1))
            h = h + layer.mlp(layer.post_attention_layernorm(h))
            if i < len(self.p.deepstack):
                h = h.clone()
                m = self.p.visual_mask
                h[m, :] = h[m, :] + self.p.deepstack[i].to(h.dtype)
            self.h = h

        if self.expert is not None:
            self.expert.attend(torch.cat([k, ka], 2), torch.cat([v, va], 2), self.allowed_a, hd**-0.5)

    def prefix_hidden(self) -> torch.Tensor:
        """Final-normed semantic tokens (Qwen3-VL's last_hidden_state)."""
        if self.trimmed:
            raise RuntimeError("QwenRun: this pass ran with kv_only_last and has no final states")
        return self.b.lm.norm(self.h)

    def action_velocity(self) -> torch.Tensor:
        return self.expert.velocity()
