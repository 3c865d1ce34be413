"""How waypoints become the flow's actions: the offset from constant velocity (or from a
constant-turn arc) standardised by train-split statistics (the default), scaled by a fixed
reach, or global min-max."""

import dataclasses

import pytest
import torch

from base.errors import UserError
from model import build
from model.brainwam import TURN_MIN_SPEED, action_statistics, ego_rollout


def _status(speeds):
    s = torch.zeros(len(speeds), 8)
    s[:, 0] = torch.tensor(speeds)
    return s


def test_residual_measures_from_the_constant_velocity_rollout(tiny_cfg):
    tiny_model = build(dataclasses.replace(tiny_cfg, action_norm="residual"), seed=0)
    status = _status([0.0, 10.0])
    t = 0.5 * torch.arange(1, 9)
    cv = torch.zeros(2, 8, 3)
    cv[..., 0] = status[:, :1] * t
    assert torch.equal(tiny_model.normalize_actions(cv, status), torch.zeros(2, 8, 3))
    # a 2.5 m/s^2 brake (the reach's acceleration) ends one unit behind the rollout at 4 s,
    # and reaches one unit of offset at every waypoint in proportion to t^2
    braking = cv.clone()
    braking[..., 0] -= 0.5 * 2.5 * t**2
    x = tiny_model.normalize_actions(braking, status)
    assert torch.allclose(x[..., 0], torch.full((2, 8), -1.0))
    poses = torch.randn(2, 8, 3, generator=torch.Generator().manual_seed(0)) * 5
    back = tiny_model.denormalize_actions(tiny_model.normalize_actions(poses, status), status)
    assert torch.allclose(back, poses, atol=1e-5)


def test_global_min_max_maps_the_range_to_unit_interval(tiny_cfg):
    model = build(dataclasses.replace(tiny_cfg, action_norm="global"), seed=0)
    status = _status([3.0])
    lo = torch.tensor(tiny_cfg.action_low).expand(1, 8, 3)
    hi = torch.tensor(tiny_cfg.action_high).expand(1, 8, 3)
    assert torch.allclose(model.normalize_actions(lo, status), torch.full((1, 8, 3), -1.0))
    assert torch.allclose(model.normalize_actions(hi, status), torch.full((1, 8, 3), 1.0))


def test_unknown_action_norm_is_one_line(tiny_cfg):
    with pytest.raises(UserError, match="action_norm 'minmax'"):
        dataclasses.replace(tiny_cfg, action_norm="minmax")


def _offsets_of(cfg, n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    status = _status((torch.rand(n, generator=g) * 12).tolist())
    t = 0.5 * torch.arange(1, 9)
    offset = torch.randn(n, 8, 3, generator=g) * torch.tensor([0.5, 2.0, 0.1]) * t[:, None]
    target = offset.clone()
    target[..., 0] += status[:, :1] * t
    return target, status, offset


def test_train_statistics_are_the_std_of_the_offset_from_constant_velocity(tiny_cfg):
    assert tiny_cfg.action_norm == "train"
    target, status, offset = _offsets_of(tiny_cfg)
    std = action_statistics(tiny_cfg, target, status)
    assert std.shape == (8, 3) and std.dtype == torch.float32
    want = offset.double().std(dim=0, unbiased=False).float()  # the offsets, not the poses
    assert torch.allclose(std, want, rtol=1e-5, atol=0)
    # the same rows in another order give the same bits (exactly rounded sums)
    perm = torch.randperm(len(target), generator=torch.Generator().manual_seed(1))
    assert torch.equal(action_statistics(tiny_cfg, target[perm], status[perm]), std)


def test_train_norm_gives_unit_spread_and_round_trips(tiny_cfg):
    net = build(tiny_cfg, seed=0)
    target, status, _ = _offsets_of(tiny_cfg)
    assert torch.equal(net.action_stats(), torch.ones(8, 3))  # identity until a stage sets them
    net.set_action_stats(action_statistics(tiny_cfg, target, status))
    x = net.normalize_actions(target, status)
    assert torch.allclose(x.double().std(dim=0, unbiased=False), torch.ones(8, 3, dtype=torch.float64), atol=1e-5)
    assert torch.allclose(net.denormalize_actions(x, status), target, atol=1e-4)
    # constant velocity is the origin: the prior's mean plans the rollout
    cv = torch.zeros(2, 8, 3)
    cv[..., 0] = status[:2, :1] * 0.5 * torch.arange(1, 9)
    assert torch.equal(net.normalize_actions(cv, status[:2]), torch.zeros(2, 8, 3))
    # the statistics travel with the weights; the config-derived norms save no scale
    assert "action_scale" in net.state_dict()
    assert "action_scale" not in build(dataclasses.replace(tiny_cfg, action_norm="residual"), seed=0).state_dict()


def test_bad_action_statistics_are_one_line(tiny_cfg):
    net = build(tiny_cfg, seed=0)
    with pytest.raises(UserError, match=r"action statistics: std must be \(8, 3\)"):
        net.set_action_stats(torch.ones(8, 2))
    with pytest.raises(UserError, match="finite values > 0"):
        net.set_action_stats(torch.zeros(8, 3))
    other = build(dataclasses.replace(tiny_cfg, action_norm="residual"), seed=0)
    with pytest.raises(UserError, match="keeps no action statistics"):
        other.set_action_stats(torch.ones(8, 3))
    assert other.action_stats() is None


def _arc(speed: float, curvature: float, t: torch.Tensor) -> torch.Tensor:
    """[1, L, 3]: the poses of a car that keeps its speed on a circle of this curvature."""
    s = speed * t
    return torch.stack(
        [torch.sin(curvature * s) / curvature, (1 - torch.cos(curvature * s)) / curvature, curvature * s], -1
    )[None]


def test_turn_origin_is_the_arc_the_lateral_acceleration_names(tiny_cfg):
    net = build(dataclasses.replace(tiny_cfg, action_norm="residual", action_origin="turn"), seed=0)
    t = 0.5 * torch.arange(1, 9)
    for speed, kappa in ((10.0, 0.02), (4.0, -0.05)):
        status = _status([speed])
        status[0, 3] = speed * speed * kappa  # ay = v^2 kappa, as the logs record it
        arc = _arc(speed, kappa, t)
        assert torch.allclose(net.normalize_actions(arc, status), torch.zeros(1, 8, 3), atol=1e-5)
        # the constant-velocity origin leaves the whole bend to the flow
        cv = build(dataclasses.replace(tiny_cfg, action_norm="residual"), seed=0)
        assert cv.normalize_actions(arc, status)[0, -1, 1].abs() > 0.1
        back = net.denormalize_actions(net.normalize_actions(arc, status), status)
        assert torch.allclose(back, arc, atol=1e-5)


def test_turn_origin_without_lateral_acceleration_or_speed_is_straight(tiny_cfg):
    t = 0.5 * torch.arange(1, 9)
    status = _status([0.0, 0.5 * TURN_MIN_SPEED, 8.0])
    status[:2, 3] = 0.7  # too slow for ay to name a yaw rate
    turn, straight = (ego_rollout(o, status, t, 3) for o in ("turn", "velocity"))
    assert torch.equal(turn, straight)
    status[2, 3] = 1e-9  # a yaw rate far below what the series needs
    assert torch.allclose(ego_rollout("turn", status, t, 3), straight, atol=1e-6)


def test_train_statistics_follow_the_origin(tiny_cfg):
    turn = dataclasses.replace(tiny_cfg, action_origin="turn")
    target, status, _ = _offsets_of(tiny_cfg)
    status[:, 3] = torch.linspace(-2.0, 2.0, len(status))
    t = 0.5 * torch.arange(1, 9)
    want = (target.double() - ego_rollout("turn", status.double(), t.double(), 3)).std(dim=0, unbiased=False)
    assert torch.allclose(action_statistics(turn, target, status), want.float(), rtol=1e-5, atol=0)
    # the velocity origin's statistics do not read ay
    flat = status.masked_fill(torch.arange(8) == 3, 0.0)
    assert torch.equal(action_statistics(tiny_cfg, target, status), action_statistics(tiny_cfg, target, flat))


def test_unknown_action_origin_is_one_line(tiny_cfg):
    with pytest.raises(UserError, match="action_origin 'arc'"):
        dataclasses.replace(tiny_cfg, action_origin="arc")
