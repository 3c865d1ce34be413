"""Asynchronous sampling with caching equals recomputation; counters prove what ran."""

import dataclasses

import pytest
import torch

from base.errors import UserError
from model import build
from model.flow import time_grid


def _plan(model, batch, **kw):
    model.counter.reset()
    out = model.plan(batch, generator=torch.Generator().manual_seed(11), **kw)
    return out, dict(model.counter)


@pytest.mark.parametrize("variant", ["brainwam", "tri-mot", "wam-only", "vla-only"])
def test_cached_async_equals_recompute_and_counts(variant, tiny_cfg, tiny_batch):
    model = build("tiny", variant=variant, seed=0)
    lv, lq, n = tiny_cfg.video.num_layers, tiny_cfg.vlm.num_layers, 3
    for k in range(4):
        cached, c_counts = _plan(model, tiny_batch, video_steps=k, action_steps=n, cache=True)
        fresh, f_counts = _plan(model, tiny_batch, video_steps=k, action_steps=n, cache=False)
        assert cached["trajectory"].shape == (2, 8, 3)
        assert torch.isfinite(cached["trajectory"]).all()
        assert (cached["trajectory"] - fresh["trajectory"]).abs().max().item() <= 1e-5
        if model.video is not None:
            # k video passes, one recording pass, then no video layer
            assert c_counts["video_layer"] == lv * (k + 1)
            assert f_counts["video_layer"] == lv * (k + n)
            # video-only steps run no action expert (the prefix mask keeps the video blind to it)
            expert = "trimot_expert_layer" if variant == "tri-mot" else "wam_expert_layer"
            assert c_counts[expert] == f_counts[expert] == lv * n
            # the video stops on its flow-shifted grid (Wan's shift 5: 1, 10/11, 5/7, 0)
            assert cached["video_t"] == pytest.approx(time_grid(n, tiny_cfg.flow.video_shift)[k])
        if model.vlm is not None:
            assert c_counts["vlm_vision"] == 1 and c_counts["vlm_layer"] == lq  # once for the whole batch
            vlm_passes = n  # the video-only steps need no VLM prefix, Tri-MoT's neither
            assert f_counts["vlm_vision"] == vlm_passes and f_counts["vlm_layer"] == lq * vlm_passes


def test_counter_per_step_no_video_after_stop(tiny_batch):
    model = build("tiny", seed=0)
    seen = []

    def spy(name, orig):
        def run(*a, **kw):
            before = model.counter["video_layer"], model.counter["wam_expert_layer"]
            out = orig(*a, **kw)
            seen.append((name, model.counter["video_layer"] - before[0], model.counter["wam_expert_layer"] - before[1]))
            return out

        return run

    model.forward_pass = spy("pass", model.forward_pass)
    model.video_step = spy("video", model.video_step)
    model.plan(tiny_batch, video_steps=1, action_steps=4, cache=True)
    # one video step (backbone alone), the recording action step, three action-only
    assert seen == [("video", 2, 0), ("pass", 2, 2), ("pass", 0, 2), ("pass", 0, 2), ("pass", 0, 2)]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return ((a - b).norm() / b.norm()).item()


def test_each_video_step_changes_the_plan(tiny_batch):
    """The actions read the video at its frozen state t_k, so no two k plan alike.

    Measured on the normalised actions (the flow state the experts produce; the trajectory
    adds the same constant-velocity rollout for every k). Rounding alone moves a float32
    result by a relative ~1e-7 per operation (eps = 1.19e-7), ~1e-6 over the few hundred
    operations of a plan; 1e-4 is 100x that, so only a real change of the video state
    passes. (The random-init tiny model changes its actions by 7e-4 .. 4e-3 between k.)
    """
    model = build("tiny", seed=0)
    plans = [_plan(model, tiny_batch, video_steps=k, action_steps=3)[0]["actions"] for k in range(4)]
    again = _plan(model, tiny_batch, video_steps=2, action_steps=3, cache=False)[0]["actions"]
    assert _rel(again, plans[2]) <= 1e-6  # the same plan recomputed: float noise at most
    for i in range(4):
        for j in range(i + 1, 4):
            assert _rel(plans[i], plans[j]) > 1e-4, (i, j)


def test_video_shift_one_is_the_unshifted_schedule(tiny_cfg, tiny_batch):
    """flow.video_shift = 1 steps the video along t_s = 1 - s / N, the schedule before the shift."""
    flat = dataclasses.replace(tiny_cfg, flow=dataclasses.replace(tiny_cfg.flow, video_shift=1.0))
    model = build(flat, seed=0)
    shifted = build(tiny_cfg, seed=0)
    for k in range(4):
        out, _ = _plan(model, tiny_batch, video_steps=k, action_steps=3)
        assert out["video_t"] == 1.0 - k / 3
        assert _plan(shifted, tiny_batch, video_steps=k, action_steps=3)[0]["video_t"] == time_grid(3, 5.0)[k]
    # same weights, shifted vs flat video steps: the plans differ once the video has moved
    for k in (1, 2):
        a = _plan(model, tiny_batch, video_steps=k, action_steps=3)[0]["actions"]
        b = _plan(shifted, tiny_batch, video_steps=k, action_steps=3)[0]["actions"]
        assert _rel(a, b) > 1e-4
    a = _plan(model, tiny_batch, video_steps=0, action_steps=3)[0]["actions"]
    b = _plan(shifted, tiny_batch, video_steps=0, action_steps=3)[0]["actions"]
    assert torch.equal(a, b)  # no video step: the shift changes nothing


def _video_velocity_beside_the_expert(model, enc, x_a, t_a, x_v, t_v):
    """The video velocity as the sampler computed it before video-only steps dropped the
    expert: one full WAM pass with the action expert beside the video."""
    return model.forward_pass(enc, x_a, t_a, x_v=x_v, t_v=t_v, streams=("wam",), couple=False, want_video=True)[
        "video_v"
    ]


@pytest.mark.parametrize("mask", ["prefix", "bidirectional"])
def test_a_video_only_step_equals_the_pass_beside_the_expert(mask, tiny_cfg, tiny_batch):
    """Dropping the discarded expert from a video-only step changes no bit of the video
    velocity, under either mask: the prefix mask never lets the video read the action
    tokens (so the backbone runs alone); the bidirectional one does (so the expert still
    runs for its keys, only its last update and readout go)."""
    model = build(dataclasses.replace(tiny_cfg, mask=mask), seed=0).eval()
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        enc = model.encode(tiny_batch, need_target=False)
        x_a = torch.randn(2, 8, 3, generator=g)
        x_v = torch.cat([enc.x0_video[:, :, :1], torch.randn(enc.x0_video[:, :, 1:].shape, generator=g)], 2)
        t_a, t_v = torch.ones(2), torch.full((2,), 0.8)
        ref = _video_velocity_beside_the_expert(model, enc, x_a, t_a, x_v, t_v)
        model.counter.reset()
        got = model.video_step(enc, x_a, t_a, x_v, t_v)
        assert torch.equal(got, ref)
        lv = tiny_cfg.video.num_layers
        assert model.counter["video_layer"] == lv
        assert model.counter["wam_expert_layer"] == (0 if mask == "prefix" else lv)
        if mask == "bidirectional":  # the expert's keys matter here: the backbone alone differs
            assert not torch.equal(model.video_pass(enc, x_v, t_v), ref)


def test_passes_skip_the_last_layer_outputs_nothing_reads(tiny_batch):
    """A recording pass without a video velocity stops the last video and VLM layers at
    their keys/values: same keys, same action velocities as the untrimmed pass."""
    from model.qwen_branch import PrefixKV, QwenRun
    from model.wan_branch import VideoKV, WanRun

    model = build("tiny", seed=0).eval()
    with torch.no_grad():
        enc = model.encode(tiny_batch, need_target=False)
        x_a = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(4))
        t_a, t_v = torch.full((2,), 0.5), torch.full((2,), 0.7)
        rec_v, rec_p = VideoKV(), PrefixKV()
        out = model.forward_pass(enc, x_a, t_a, x_v=enc.x0_video, t_v=t_v, record_video=rec_v, record_prefix=rec_p)
        full = model.forward_pass(enc, x_a, t_a, x_v=enc.x0_video, t_v=t_v, want_video=True)
        assert torch.equal(out["fuse_v"], full["fuse_v"]) and "video_v" in full
        vt = model.video.video_tokens(enc.x0_video, model.token_times(t_v, enc.x0_video.shape), enc.text)
        ref_v = VideoKV()
        run = WanRun(model.video, vt, None, None, record=ref_v)
        for i in range(run.depth):
            run.layer(i)
        ref_p = PrefixKV()
        qrun = QwenRun(model.vlm, model.prefix_inputs(enc), None, None, record=ref_p)
        for i in range(qrun.depth):
            qrun.layer(i)
        for a, b in zip(
            rec_v.keys + rec_v.values + rec_p.keys + rec_p.values, ref_v.keys + ref_v.values + ref_p.keys + ref_p.values
        ):
            assert torch.equal(a, b)
        assert torch.equal(model.prefix_pass(enc).keys[-1], ref_p.keys[-1])
        trimmed = WanRun(model.video, vt, None, None, kv_only_last=True)
        for i in range(trimmed.depth):
            trimmed.layer(i)
        with pytest.raises(RuntimeError, match="no video velocity"):
            trimmed.video_velocity()


def test_bidirectional_cache_is_an_approximation(tiny_cfg, tiny_batch):
    model = build(dataclasses.replace(tiny_cfg, mask="bidirectional"), seed=0)
    cached, _ = _plan(model, tiny_batch, video_steps=0, cache=True)
    fresh, _ = _plan(model, tiny_batch, video_steps=0, cache=False)
    assert (cached["trajectory"] - fresh["trajectory"]).abs().max().item() > 1e-6


def test_joint_schedule_runs_video_every_step(tiny_cfg, tiny_batch):
    model = build("tiny", seed=0)
    model.counter.reset()
    out = model.joint(tiny_batch, steps=5, generator=torch.Generator().manual_seed(0))
    assert model.counter["video_layer"] == tiny_cfg.video.num_layers * 5
    assert model.counter["vlm_layer"] == tiny_cfg.vlm.num_layers
    assert out["video_t"] == 0.0 and out["video_steps"] == 5
    ref = model.joint(tiny_batch, steps=5, cache=False, generator=torch.Generator().manual_seed(0))
    assert (out["trajectory"] - ref["trajectory"]).abs().max().item() <= 1e-5
    assert model.counter["vlm_layer"] == tiny_cfg.vlm.num_layers * 6  # 1 cached + 5 recomputed


def test_plan_is_deterministic_and_needs_no_target(tiny_model, tiny_batch):
    batch = {k: v for k, v in tiny_batch.items() if k != "target"}
    a = tiny_model.plan(batch, generator=torch.Generator().manual_seed(1))["trajectory"]
    b = tiny_model.plan(batch, generator=torch.Generator().manual_seed(1))["trajectory"]
    c = tiny_model.plan(batch, generator=torch.Generator().manual_seed(2))["trajectory"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_plan_argument_errors(tiny_model, tiny_batch):
    with pytest.raises(UserError, match="video_steps"):
        tiny_model.plan(tiny_batch, video_steps=4, action_steps=3)
    with pytest.raises(UserError, match="schedule"):
        tiny_model.plan(tiny_batch, schedule="sync")
    with pytest.raises(UserError, match="action_steps"):
        tiny_model.plan(tiny_batch, action_steps=0)
