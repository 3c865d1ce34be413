"""Stage-3 helpers: freeze both branches so that only CAB, the fusion and D_fuse train."""

from __future__ import annotations

import torch.nn as nn

from base.errors import UserError


def branch_modules(model) -> list[nn.Module]:
    return [m for m in (model.video, model.vlm, model.trimot_expert) if m is not None]


def coordination_modules(model) -> list[nn.Module]:
    return [m for m in (model.cab, model.fusion, model.decoder) if m is not None]


def freeze_branches(model) -> None:
    """No grad and eval mode for both backbones and both experts (kept so by model.train())."""
    if model.cfg.variant != "brainwam":
        raise UserError(f"model variant {model.variant} has no stage-3 coordination modules to train")
    for m in branch_modules(model):
        m.requires_grad_(False)
        m.eval()
    for m in coordination_modules(model):
        m.requires_grad_(True)
    model._frozen = True


def unfreeze(model) -> None:
    model._frozen = False
    model.requires_grad_(True)
    model.train(model.training)


def trainable_parameters(model, mode: str = "frozen") -> list[nn.Parameter]:
    """Stage-3 parameters: `frozen` = CAB + fusion + decoder (freezes the rest), `full` = all."""
    if mode == "frozen":
        freeze_branches(model)
        return [p for m in coordination_modules(model) for p in m.parameters()]
    if mode == "full":
        unfreeze(model)
        return [p for p in model.parameters() if p.requires_grad]
    raise UserError(f"stage-3 mode {mode!r} unknown (use frozen, full)")
