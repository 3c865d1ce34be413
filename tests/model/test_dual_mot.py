"""Shared attention: the prefix mask keeps backbone tokens blind to the action tokens."""

import dataclasses

import torch

from model import build
from model.qwen_branch import QwenRun
from model.wan_branch import WanRun


def _video_out(model, enc, x_a, t_a, with_actions):
    x_v = enc.x0_video
    t_v = torch.full((enc.size,), 0.6)
    vt = model.video.video_tokens(x_v, model.token_times(t_v, x_v.shape), enc.text)
    if with_actions:
        a, temb, mods = model.video.expert.embed(x_a, enc.ego, t_a)
        run = WanRun(model.video, vt, None, (a, temb, mods), model.cfg.mask)
    else:
        run = WanRun(model.video, vt, None, None)
    for i in range(run.depth):
        run.layer(i)
    return run.video_velocity()


def _prefix_out(model, enc, x_a, t_a, with_actions):
    prefix = model.prefix_inputs(enc)
    if with_actions:
        a, temb, mods = model.vlm.expert.embed(x_a, enc.ego, t_a)
        run = QwenRun(model.vlm, prefix, None, (a, temb, mods), model.cfg.mask)
    else:
        run = QwenRun(model.vlm, prefix, None, None)
    for i in range(run.depth):
        run.layer(i)
    return run.prefix_hidden()


def test_prefix_mask_backbones_ignore_actions_bidirectional_does_not(tiny_cfg, tiny_batch):
    x_a = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(0))
    t_a = torch.full((2,), 0.5)
    prefix_model = build("tiny", seed=0)
    bidir_model = build(dataclasses.replace(tiny_cfg, mask="bidirectional"), seed=0)
    with torch.no_grad():
        enc = prefix_model.encode(tiny_batch)
        base_v = _video_out(prefix_model, enc, x_a, t_a, False)
        base_p = _prefix_out(prefix_model, enc, x_a, t_a, False)
        assert torch.equal(_video_out(prefix_model, enc, x_a, t_a, True), base_v)
        assert torch.equal(_prefix_out(prefix_model, enc, x_a, t_a, True), base_p)
        enc_b = bidir_model.encode(tiny_batch)
        assert torch.allclose(_video_out(bidir_model, enc_b, x_a, t_a, False), base_v)
        assert not torch.allclose(_video_out(bidir_model, enc_b, x_a, t_a, True), base_v, atol=1e-6)
        assert not torch.allclose(_prefix_out(bidir_model, enc_b, x_a, t_a, True), base_p, atol=1e-6)


def test_action_positions_continue_after_prefix(tiny_model, tiny_batch):
    enc = tiny_model.encode(tiny_batch)
    prefix = tiny_model.prefix_inputs(enc)
    n_valid_text = (tiny_batch["instruction"] != 0).sum(1)
    last_valid = prefix.pos[0, 0, : prefix.embeds.shape[1] - 64].max() + n_valid_text
    assert torch.equal(prefix.suffix_start, last_valid + 1)
    assert prefix.valid.sum(1).tolist() == (prefix.embeds.shape[1] - 64 + n_valid_text).tolist()
