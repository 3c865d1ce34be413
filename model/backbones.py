"""Build or load the two backbones with the reference libraries' own classes.

The internals reached into (block submodules, rotary tables, processors' layouts) were
written against the versions pinned below; a different install warns once.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import torch
import torch.nn as nn

from base.errors import UserError

from .configs import VideoBackboneConfig, VLMBackboneConfig

PINNED = {"diffusers": "0.43.0", "transformers": "5.27.1"}


def check_versions() -> dict[str, str]:
    import diffusers
    import transformers

    found = {"diffusers": diffusers.__version__, "transformers": transformers.__version__}
    for name, want in PINNED.items():
        if found[name] != want:
            warnings.warn(f"model/ is verified against {name}=={want}, found {found[name]}", stacklevel=2)
    return found


def _config_dir(path: str | Path, sub: str) -> Path:
    root = Path(path)
    if (root / sub / "config.json").exists():
        return root / sub
    if (root / "config.json").exists():
        return root
    raise UserError(f"pretrained folder {root}: no config.json (nor {sub}/config.json)")


def build_video_backbone(cfg: VideoBackboneConfig, pretrained: str | Path | None = None) -> nn.Module:
    from diffusers import WanTransformer3DModel

    if pretrained is None:
        return WanTransformer3DModel(**cfg.diffusers_kwargs())
    folder = _config_dir(pretrained, "transformer")
    want = cfg.diffusers_kwargs()
    config = WanTransformer3DModel.load_config(str(folder))
    for key in ("num_attention_heads", "attention_head_dim", "num_layers", "in_channels", "patch_size", "text_dim"):
        got = config.get(key)
        got = tuple(got) if isinstance(got, list) else got
        if got != want[key]:
            raise UserError(
                f"pretrained video backbone {folder}: config key {key} is {got}, the model config says {want[key]}"
            )
    if not any(folder.glob("*.safetensors")):
        raise UserError(f"pretrained folder {folder}: no .safetensors weights")
    try:
        # diffusers' own loader (accelerate places the fp32-kept modules).
        model = WanTransformer3DModel.from_pretrained(str(folder), torch_dtype=torch.float32)
    except (OSError, ValueError, RuntimeError) as e:  # truncated, foreign or mismatched weights
        raise UserError(
            f"pretrained video backbone {folder}: cannot load weights ({type(e).__name__}: "
            f"{str(e).splitlines()[0][:200]})"
        ) from None
    return model


def build_vlm_backbone(cfg: VLMBackboneConfig, pretrained: str | Path | None = None) -> nn.Module:
    """A `Qwen3VLModel` (vision tower + text model; the LM head is not used)."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration, Qwen3VLModel

    if pretrained is None:
        return Qwen3VLModel(cfg.hf_config())
    folder = _config_dir(pretrained, "vlm")
    tc = Qwen3VLConfig.from_pretrained(str(folder)).text_config
    checks = {
        "hidden_size": cfg.hidden,
        "num_hidden_layers": cfg.num_layers,
        "num_attention_heads": cfg.num_heads,
        "num_key_value_heads": cfg.num_kv_heads,
        "head_dim": cfg.head_dim,
    }
    for key, want in checks.items():
        if getattr(tc, key) != want:
            raise UserError(
                f"pretrained VLM {folder}: text_config.{key} is {getattr(tc, key)}, the model config says {want}"
            )
    try:
        return Qwen3VLForConditionalGeneration.from_pretrained(str(folder), dtype="float32").model
    except OSError as e:
        raise UserError(f"pretrained VLM {folder}: {str(e).splitlines()[0]}") from None
