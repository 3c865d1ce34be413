import pytest
import torch

from model.flow import euler_step, interpolate, sample_timesteps, time_grid, velocity_target
from pipeline.errors import UserError


def test_interpolation_endpoints_and_target():
    x0 = torch.randn(3, 4)
    eps = torch.randn(3, 4)
    assert torch.allclose(interpolate(x0, eps, torch.zeros(3)), x0)
    assert torch.allclose(interpolate(x0, eps, torch.ones(3)), eps)
    t = torch.tensor([0.25, 0.5, 0.75])
    xt = interpolate(x0, eps, t)
    # d x_t / d t = eps - x0
    assert torch.allclose(interpolate(x0, eps, t + 1e-3) - xt, 1e-3 * velocity_target(x0, eps), atol=1e-6)


def test_euler_with_exact_velocity_recovers_data():
    x0, eps = torch.randn(5, 3), torch.randn(5, 3)
    x = eps.clone()
    grid = time_grid(3)
    assert grid[0] == 1.0 and grid[-1] == 0.0
    for t, tn in zip(grid[:-1], grid[1:]):
        x = euler_step(x, velocity_target(x0, eps), t, tn)
    assert torch.allclose(x, x0, atol=1e-6)


@pytest.mark.parametrize("kind", ["uniform", "logit_normal", "beta"])
def test_samplers_in_range_and_deterministic(kind):
    a = sample_timesteps(kind, 4000, torch.Generator().manual_seed(5))
    b = sample_timesteps(kind, 4000, torch.Generator().manual_seed(5))
    assert torch.equal(a, b)
    assert a.min() >= 0.001 and a.max() <= 1.0


def test_beta_sampler_moments():
    t = sample_timesteps("beta", 20000, torch.Generator().manual_seed(0), t_min=0.0, beta_alpha=1.5, beta_beta=1.0)
    assert abs(t.mean().item() - 0.6) < 0.01          # Beta(1.5, 1): mean a / (a + b)
    assert abs((t < 0.5).float().mean().item() - 0.5**1.5) < 0.015  # CDF t^1.5
    t2 = sample_timesteps("beta", 20000, torch.Generator().manual_seed(1), t_min=0.0, beta_alpha=0.5, beta_beta=2.0)
    assert abs(t2.mean().item() - 0.2) < 0.01


def test_logit_normal_median():
    t = sample_timesteps("logit_normal", 20000, torch.Generator().manual_seed(0), t_min=0.0)
    assert abs(t.median().item() - 0.5) < 0.02


def test_unknown_sampler_is_user_error():
    with pytest.raises(UserError, match="sampler"):
        sample_timesteps("cosine", 4, None)
    with pytest.raises(UserError):
        time_grid(0)
