"""Every variant trains one step; gradients land only where the stage says; freezing."""

import pytest
import torch

from base.errors import UserError
from model import build, freeze_branches, trainable_parameters


def _groups(model):
    g = {}
    if model.video is not None:
        g["video_backbone"] = model.video.dit
        if model.video.expert is not None:
            g["wam_expert"] = model.video.expert
    if model.vlm is not None:
        g["vlm_backbone"] = model.vlm.vlm.language_model
        g["vlm_vision"] = model.vlm.vlm.visual
        if model.vlm.expert is not None:
            g["vla_expert"] = model.vlm.expert
    for name in ("cab", "fusion", "decoder", "trimot_expert"):
        if getattr(model, name) is not None and any(True for _ in getattr(model, name).parameters()):
            g[name] = getattr(model, name)
    return g


def _with_grad(model):
    out = set()
    for name, mod in _groups(model).items():
        if any(p.grad is not None and p.grad.abs().sum() > 0 for p in mod.parameters()):
            out.add(name)
    return out


EXPECTED = {
    ("brainwam", "wam"): {"video_backbone", "wam_expert"},
    ("brainwam", "vla"): {"vlm_backbone", "vlm_vision", "vla_expert"},
    ("brainwam", "fuse"): {
        "video_backbone",
        "wam_expert",
        "vlm_backbone",
        "vlm_vision",
        "vla_expert",
        "cab",
        "fusion",
        "decoder",
    },
    ("cab-only", "fuse"): {
        "video_backbone",
        "wam_expert",
        "vlm_backbone",
        "vlm_vision",
        "vla_expert",
        "cab",
        "decoder",
    },
    ("cif-only", "fuse"): {
        "video_backbone",
        "wam_expert",
        "vlm_backbone",
        "vlm_vision",
        "vla_expert",
        "fusion",
        "decoder",
    },
    ("wam-only", "wam"): {"video_backbone", "wam_expert"},
    ("vla-only", "vla"): {"vlm_backbone", "vlm_vision", "vla_expert"},
    ("tri-mot", "fuse"): {"video_backbone", "vlm_backbone", "vlm_vision", "trimot_expert"},
}


@pytest.mark.parametrize("variant, stage", sorted(EXPECTED))
def test_variant_stage_trains_one_step(variant, stage, tiny_batch):
    model = build("tiny", variant=variant, seed=0)
    assert stage in model.stages
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    out = model.loss(stage, tiny_batch, torch.Generator().manual_seed(0))
    assert torch.isfinite(out["loss"]) and out["loss"].item() > 0
    out["loss"].backward()
    assert _with_grad(model) == EXPECTED[(variant, stage)]
    opt.step()
    again = model.loss(stage, tiny_batch, torch.Generator().manual_seed(0))
    assert again["loss"].item() != out["loss"].item()


def test_stage_not_in_variant_is_user_error(tiny_batch):
    with pytest.raises(UserError, match="no stage 'vla'"):
        build("tiny", variant="wam-only").loss_vla(tiny_batch)
    with pytest.raises(UserError, match="no stage 'wam'"):
        build("tiny", variant="tri-mot").loss_wam(tiny_batch)
    with pytest.raises(UserError, match="stage-3"):
        freeze_branches(build("tiny", variant="vla-only"))


def test_loss_by_stage_name_is_the_stage_loss(tiny_model, tiny_batch):
    a = tiny_model.loss("vla", tiny_batch, torch.Generator().manual_seed(3))["loss"]
    b = tiny_model.loss_vla(tiny_batch, torch.Generator().manual_seed(3))["loss"]
    assert a.item() == b.item()
    with pytest.raises(UserError, match="stage 'pre'"):
        tiny_model.loss("pre", tiny_batch)


def test_losses_deterministic_per_generator(tiny_model, tiny_batch):
    a = tiny_model.loss_fuse(tiny_batch, torch.Generator().manual_seed(3))["loss"]
    b = tiny_model.loss_fuse(tiny_batch, torch.Generator().manual_seed(3))["loss"]
    c = tiny_model.loss_fuse(tiny_batch, torch.Generator().manual_seed(4))["loss"]
    assert a.item() == b.item() and a.item() != c.item()


def test_frozen_stage3_leaves_branches_bit_identical(tiny_batch):
    model = build("tiny", seed=0)
    params = trainable_parameters(model, "frozen")
    model.train()
    assert not model.video.training and not model.vlm.training and model.cab.training
    frozen_before = {k: v.clone() for k, v in model.state_dict().items() if k.startswith(("video.", "vlm."))}
    coord_before = [p.detach().clone() for p in params]
    names = {id(p) for p in params}
    assert names == {id(p) for m in (model.cab, model.fusion, model.decoder) for p in m.parameters()}
    opt = torch.optim.AdamW(params, lr=1e-2, weight_decay=0.01)
    for _ in range(2):
        opt.zero_grad()
        model.loss_fuse(tiny_batch, torch.Generator().manual_seed(0))["loss"].backward()
        opt.step()
    after = model.state_dict()
    assert all(torch.equal(after[k], v) for k, v in frozen_before.items())
    assert any(not torch.equal(a, b) for a, b in zip(coord_before, params))
    assert all(p.grad is None for m in (model.video, model.vlm) for p in m.parameters())


def test_full_mode_trains_everything(tiny_batch):
    model = build("tiny", seed=0)
    trainable_parameters(model, "frozen")
    params = trainable_parameters(model, "full")
    assert len(params) == len(list(model.parameters()))
    assert model.video.training == model.training
    with pytest.raises(UserError, match="mode"):
        trainable_parameters(model, "partial")
