"""The previous frame's plan, moved into the current frame and shifted one waypoint."""

from __future__ import annotations

import math

import torch

from model.warm_start import shift_plan


def arc(times: torch.Tensor, v: float, w: float) -> torch.Tensor:
    """Poses (x, y, heading) at `times` on a circle driven at speed v, yaw rate w, through
    the origin at t = 0 heading along +x."""
    h = w * times
    return torch.stack([v / w * torch.sin(h), v / w * (1 - torch.cos(h)), h], dim=-1)


def test_a_steady_arc_shifts_onto_itself():
    # Driving a circle, the plan made 0.5 s ago, seen from here, is the same circle: its
    # waypoints 2..8 are this frame's 1..7 exactly.  The 8th continues the last step in a
    # straight line, so it misses the circle by the chord's sagitta-sized error only.
    dt, v, w = 0.5, 8.0, 0.3
    t = dt * torch.arange(1, 9, dtype=torch.float64)
    plan = arc(t, v, w)[None]
    previous_pose = arc(torch.tensor([-dt], dtype=torch.float64), v, w)  # where the ego was, seen from now
    out = shift_plan(plan, previous_pose)
    assert out.shape == plan.shape
    assert torch.allclose(out[0, :7], plan[0, :7], atol=1e-9)
    step = v * dt
    err = torch.linalg.norm(out[0, 7, :2] - plan[0, 7, :2]).item()
    assert 0 < err <= step * (w * dt) * 1.01  # a linear continuation of an arc of angle w*dt
    assert abs(out[0, 7, 2].item() - plan[0, 7, 2].item()) < 1e-9  # the yaw rate carries on exactly


def test_straight_and_rotated_frames():
    # At rest facing +y in the previous frame's terms: a rotation by 90 degrees only.
    plan = torch.tensor([[[float(j + 1), 0.0, 0.0] for j in range(8)]])
    previous_pose = torch.tensor([[0.0, -1.0, math.pi / 2]])
    out = shift_plan(plan, previous_pose)
    expected = torch.tensor([[[0.0, float(j + 1), math.pi / 2] for j in range(8)]])
    assert torch.allclose(out, expected, atol=1e-6)


def _plan(model, batch, start=None, n=3, k=1):
    model.counter.reset()
    out = model.plan(batch, video_steps=k, action_steps=n, generator=torch.Generator().manual_seed(3), warm_start=start)
    return out, dict(model.counter)


def test_warm_rows_take_only_their_steps_and_cold_rows_are_untouched(tiny_batch):
    from model import build
    from model.warm_start import WarmStart

    model = build("tiny", seed=0)
    lv, n, w = model.cfg.video.num_layers, 3, 1
    cold, cold_counts = _plan(model, tiny_batch, n=n)
    previous = cold["trajectory"] + 0.5
    both = WarmStart(previous, torch.tensor([True, True]), w)
    warm, warm_counts = _plan(model, tiny_batch, both, n=n)
    # k = 1 video step, then the recording action step; w action steps in all, not n (the
    # video step runs the backbone alone: no WAM expert)
    assert warm_counts["video_layer"] == cold_counts["video_layer"] == lv * 2
    assert warm_counts["wam_expert_layer"] == lv * w and cold_counts["wam_expert_layer"] == lv * n
    assert (warm["trajectory"] - cold["trajectory"]).abs().max() > 0.1
    # A mixed batch: the cold row is the cold plan; the warm row is the all-warm batch's.
    mixed = WarmStart(previous, torch.tensor([False, True]), w)
    out, counts = _plan(model, tiny_batch, mixed, n=n)
    assert counts["wam_expert_layer"] == lv * n
    assert torch.allclose(out["trajectory"][0], cold["trajectory"][0], atol=1e-6)
    assert torch.allclose(out["trajectory"][1], warm["trajectory"][1], atol=1e-6)


def test_warm_rows_start_from_the_renoised_previous_plan(tiny_batch):
    # With the action velocity zeroed, the sampler returns its starting point: for a warm
    # row with w of n steps left, (1 - t_w) * plan + t_w * noise at t_w = w / n, in the
    # normalised action space, with the call's first noise draw.
    from model import build
    from model.warm_start import WarmStart

    model = build("tiny", seed=0)
    head = "fuse_v"
    inner = model.forward_pass

    def still(*a, **kw):
        out = inner(*a, **kw)
        if head in out:  # video-only passes have no action head
            out[head] = torch.zeros_like(out[head])
        return out

    model.forward_pass = still
    n, w = 4, 1
    previous = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(7))
    out = _plan(model, tiny_batch, WarmStart(previous, torch.tensor([True, False]), w), n=n)[0]
    eps = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(3))
    t_w = w / n
    start = (1 - t_w) * model.normalize_actions(previous, tiny_batch["ego_status"]) + t_w * eps
    assert torch.allclose(out["actions"][0], start[0], atol=1e-6)
    assert torch.allclose(out["actions"][1], eps[1], atol=1e-6)  # the cold row: its noise


def test_warm_start_steps_are_checked(tiny_batch):
    import pytest

    from base.errors import UserError
    from model import build
    from model.warm_start import WarmStart

    model = build("tiny", seed=0)
    plan = torch.zeros(2, 8, 3)
    for w in (0, 3):
        with pytest.raises(UserError, match="warm-start steps must be in 1..2"):
            _plan(model, tiny_batch, WarmStart(plan, torch.tensor([True, True]), w), n=3)
    with pytest.raises(UserError, match="warm starts need the async schedule"):
        model.plan(
            tiny_batch, action_steps=3, schedule="joint", warm_start=WarmStart(plan, torch.ones(2, dtype=bool), 1)
        )
