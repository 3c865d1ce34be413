"""How waypoints become the flow's actions: residual over constant velocity, or global min-max."""

import dataclasses

import pytest
import torch

from base.errors import UserError
from model import build


def _status(speeds):
    s = torch.zeros(len(speeds), 8)
    s[:, 0] = torch.tensor(speeds)
    return s


def test_residual_measures_from_the_constant_velocity_rollout(tiny_model):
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
