"""`build(...)`: the one entry point that makes a BrainWAM model from a config."""

from __future__ import annotations

from pathlib import Path

import torch

from .backbones import build_video_backbone, build_vlm_backbone, check_versions
from .brainwam import BrainWAM
from .configs import ModelConfig, get_config, with_variant
from .tokenizer import ByteTokenizer, QwenTokenizer, has_tokenizer


def resolve_config(config: str | ModelConfig, variant: str | None = None) -> ModelConfig:
    cfg = get_config(config) if isinstance(config, str) else config
    return with_variant(cfg, variant) if variant is not None else cfg


def build(
    config: str | ModelConfig = "tiny",
    variant: str | None = None,
    pretrained_video: str | Path | None = None,
    pretrained_vlm: str | Path | None = None,
    seed: int = 0,
    device: str | torch.device | None = None,
) -> BrainWAM:
    """Build the model; random weights are drawn from `seed` without touching the global RNG."""
    check_versions()
    cfg = resolve_config(config, variant)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        dit = build_video_backbone(cfg.video, pretrained_video) if cfg.uses_video else None
        vlm = build_vlm_backbone(cfg.vlm, pretrained_vlm) if cfg.uses_vlm else None
        tokenizer = None
        if cfg.uses_vlm:
            if pretrained_vlm is not None and has_tokenizer(pretrained_vlm):
                tokenizer = QwenTokenizer(pretrained_vlm, cfg.vlm.pad_token_id, cfg.data.instruction_len)
            else:
                tokenizer = ByteTokenizer(cfg.vlm.byte_token_offset, cfg.vlm.pad_token_id, cfg.data.instruction_len)
        model = BrainWAM(cfg, dit, vlm, tokenizer, seed=seed)
    if device is not None:
        model = model.to(device)
    return model
