"""Where the ego-state token E goes: the VLA expert only (the paper's Eq. 7, `ego_token="vla"`)
or both experts (`ego_token="both"`, the layout of models saved before the field existed)."""

import dataclasses

import pytest
import torch

from model import build


def _velocities(model, batch, ego_scale: float) -> dict:
    b = dict(batch)
    b["ego_history"] = batch["ego_history"] * ego_scale
    b["ego_status"] = batch["ego_status"].clone()
    b["ego_status"][:, 2:4] = batch["ego_status"][:, 2:4] * ego_scale  # accelerations: the origin stays put
    enc = model.encode(b)
    g = torch.Generator().manual_seed(0)
    x_a = torch.randn(enc.size, 8, 3, generator=g)
    x_v = torch.randn(enc.x0_video.shape, generator=g)
    t = torch.full((enc.size,), 0.4)
    with torch.no_grad():
        return model.forward_pass(enc, x_a, t, x_v=x_v, t_v=t, couple=False)


def test_default_puts_the_ego_token_in_the_vla_expert_only(tiny_batch):
    model = build("tiny", seed=0)
    assert model.cfg.ego_token == "vla"
    assert (model.video.expert.lead, model.vlm.expert.lead) == (0, 1)
    assert model.video.expert.ego_in is None and model.vlm.expert.ego_in is not None
    assert model.video.expert.suffix_len == 8 and model.vlm.expert.suffix_len == 9
    base, moved = _velocities(model, tiny_batch, 1.0), _velocities(model, tiny_batch, 3.0)
    assert torch.equal(base["wam_v"], moved["wam_v"])  # the WAM expert never reads the ego state
    assert not torch.allclose(base["vla_v"], moved["vla_v"])


def test_both_gives_the_wam_expert_its_own_ego_token(tiny_cfg, tiny_batch):
    model = build(dataclasses.replace(tiny_cfg, ego_token="both"), seed=0)
    assert (model.video.expert.lead, model.vlm.expert.lead) == (1, 1)
    assert model.video.expert.pos_embed.shape[1] == 9
    base, moved = _velocities(model, tiny_batch, 1.0), _velocities(model, tiny_batch, 3.0)
    assert not torch.allclose(base["wam_v"], moved["wam_v"])
    assert not torch.allclose(base["vla_v"], moved["vla_v"])


@pytest.mark.parametrize("ego_token", ["vla", "both"])
def test_every_stage_and_plan_runs_with_either_placement(ego_token, tiny_cfg, tiny_batch):
    model = build(dataclasses.replace(tiny_cfg, ego_token=ego_token), seed=0)
    with torch.no_grad():
        for cab in model.cab.values():  # open the CAB gates so the coupled path matters
            cab.gate_wam.fill_(0.5)
            cab.gate_vla.fill_(0.5)
    for stage in model.stages:
        out = model.loss(stage, tiny_batch, torch.Generator().manual_seed(0))
        assert torch.isfinite(out["loss"])
    plan = model.plan(tiny_batch, generator=torch.Generator().manual_seed(1))
    assert plan["trajectory"].shape == (2, 8, 3) and torch.isfinite(plan["trajectory"]).all()


def test_the_ego_token_reaches_the_fused_plan_through_cab_only_when_the_wam_lacks_it(tiny_batch):
    """With E in the VLA expert only, the WAM stream learns of the ego state through CAB."""
    model = build("tiny", seed=0)
    with torch.no_grad():
        for cab in model.cab.values():
            cab.gate_wam.fill_(0.5)
    enc = model.encode(tiny_batch)
    g = torch.Generator().manual_seed(0)
    x_a, x_v = torch.randn(enc.size, 8, 3, generator=g), torch.randn(enc.x0_video.shape, generator=g)
    t = torch.full((enc.size,), 0.4)
    other = dataclasses.replace(enc, ego=enc.ego * 3.0)
    with torch.no_grad():
        a = model.forward_pass(enc, x_a, t, x_v=x_v, t_v=t)
        b = model.forward_pass(other, x_a, t, x_v=x_v, t_v=t)
        c = model.forward_pass(other, x_a, t, x_v=x_v, t_v=t, couple=False)
        d = model.forward_pass(enc, x_a, t, x_v=x_v, t_v=t, couple=False)
    assert not torch.allclose(a["wam_v"], b["wam_v"])  # coupled: E reaches the WAM stream via CAB
    assert torch.equal(c["wam_v"], d["wam_v"])  # uncoupled: it cannot


def test_trimot_keeps_the_ego_token(tiny_batch):
    model = build("tiny", variant="tri-mot", seed=0)
    assert model.cfg.ego_token == "vla" and model.trimot_expert.lead == 1
    assert model.trimot_expert.ego_in is not None
