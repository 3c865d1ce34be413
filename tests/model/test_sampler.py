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
            # the video stops on its flow-shifted grid (Wan's shift 5: 1, 10/11, 5/7, 0)
            assert cached["video_t"] == pytest.approx(time_grid(n, tiny_cfg.flow.video_shift)[k])
        if model.vlm is not None:
            assert c_counts["vlm_vision"] == 1 and c_counts["vlm_layer"] == lq  # once for the whole batch
            vlm_passes = n + (k if variant == "tri-mot" and model.video is not None else 0)
            assert f_counts["vlm_vision"] == vlm_passes and f_counts["vlm_layer"] == lq * vlm_passes


def test_counter_per_step_no_video_after_stop(tiny_batch):
    model = build("tiny", seed=0)
    seen = []
    orig = model.forward_pass

    def spy(*a, **kw):
        before = model.counter["video_layer"]
        out = orig(*a, **kw)
        seen.append(model.counter["video_layer"] - before)
        return out

    model.forward_pass = spy
    model.plan(tiny_batch, video_steps=1, action_steps=4, cache=True)
    assert seen == [2, 2, 0, 0, 0]  # one video step, the recording action step, three action-only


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
