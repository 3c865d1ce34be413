"""Per-module parameter counts, built on the `meta` device (no memory, any size)."""

from __future__ import annotations

import torch

from .backbones import build_video_backbone, build_vlm_backbone
from .brainwam import BrainWAM
from .build import resolve_config
from .configs import ModelConfig
from .tokenizer import ByteTokenizer


def _count(module) -> int:
    return 0 if module is None else sum(p.numel() for p in module.parameters())


def meta_model(config: str | ModelConfig, variant: str | None = "brainwam") -> BrainWAM:
    cfg = resolve_config(config, variant)
    with torch.device("meta"):
        dit = build_video_backbone(cfg.video) if cfg.uses_video else None
        vlm = build_vlm_backbone(cfg.vlm) if cfg.uses_vlm else None
        tok = ByteTokenizer(cfg.vlm.byte_token_offset, cfg.vlm.pad_token_id, cfg.data.instruction_len)
        return BrainWAM(cfg, dit, vlm, tok)


def param_counts(config: str | ModelConfig, variant: str | None = "brainwam") -> dict[str, int]:
    m = meta_model(config, variant)
    counts = {
        "cab": _count(m.cab),
        "cif": _count(m.fusion),
        "decoder": _count(m.decoder),
        "wam_action_expert": _count(m.video.expert) if m.video is not None else 0,
        "vla_action_expert": _count(m.vlm.expert) if m.vlm is not None else 0,
        "trimot_action_expert": _count(m.trimot_expert),
        "video_backbone": _count(m.video.dit) if m.video is not None else 0,
        "vlm_backbone": _count(m.vlm.vlm) if m.vlm is not None else 0,
    }
    counts["total"] = _count(m)
    return counts
