import pytest
import torch

from base.errors import UserError
from model.configs import FlowConfig
from model.flow import euler_step, flow_sampler, interpolate, sample_timesteps, shift_times, time_grid, velocity_target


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
    assert abs(t.mean().item() - 0.6) < 0.01  # Beta(1.5, 1): mean a / (a + b)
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


def test_flow_shift_known_values():
    # t' = s t / (1 + (s - 1) t): Wan2.2-TI2V-5B's s = 5 on a 3-step grid, and s = 3 (Wan at 480p)
    assert time_grid(3, 5.0) == pytest.approx([1.0, 10 / 11, 5 / 7, 0.0], abs=1e-15)
    assert time_grid(2, 3.0) == [1.0, 0.75, 0.0]
    assert time_grid(3, 5.0)[0] == 1.0 and time_grid(3, 5.0)[-1] == 0.0
    assert shift_times(0.5, 5.0) == pytest.approx(5 / 6)
    t = torch.tensor([0.0, 0.1, 0.5, 0.9, 1.0])
    assert torch.allclose(shift_times(t, 5.0), 5 * t / (1 + 4 * t))
    # a shift above 1 moves every interior time towards the noise
    assert all(a > b for a, b in zip(time_grid(10, 5.0)[1:-1], time_grid(10)[1:-1]))


def test_flow_shift_matches_diffusers_flow_match_scheduler():
    from diffusers import FlowMatchEulerDiscreteScheduler

    grid = time_grid(10)
    sched = FlowMatchEulerDiscreteScheduler(shift=5.0)
    sched.set_timesteps(sigmas=grid[:-1])
    ours = torch.tensor(time_grid(10, 5.0), dtype=torch.float32)
    assert torch.allclose(sched.sigmas, ours, atol=1e-6)


def test_flow_shift_one_reproduces_the_unshifted_schedule_exactly():
    assert time_grid(7, 1.0) == [1.0 - i / 7 for i in range(8)] == time_grid(7)
    for kind in ("uniform", "logit_normal", "beta"):
        old = sample_timesteps(kind, 1000, torch.Generator().manual_seed(3))
        assert torch.equal(sample_timesteps(kind, 1000, torch.Generator().manual_seed(3), shift=1.0), old)
    flat = FlowConfig(video_shift=1.0)
    old = sample_timesteps("logit_normal", 1000, torch.Generator().manual_seed(4))
    assert torch.equal(flow_sampler(flat, "video")(1000, torch.Generator().manual_seed(4)), old)


def test_training_video_times_are_shifted_actions_are_not():
    cfg = FlowConfig()
    assert cfg.video_shift == 5.0
    g = lambda: torch.Generator().manual_seed(9)  # noqa: E731
    raw = sample_timesteps("logit_normal", 4000, g(), t_min=0.0)
    video = flow_sampler(cfg, "video")(4000, g())
    assert torch.allclose(video, shift_times(raw, 5.0) * (1 - cfg.t_min) + cfg.t_min, atol=1e-6)
    assert video.min() >= cfg.t_min and video.max() <= 1.0
    # logit-normal median 0.5 -> 5/6 after the shift
    assert abs(video.median().item() - 5 / 6) < 0.02
    action = flow_sampler(cfg, "action")(4000, g())
    assert torch.equal(action, sample_timesteps("beta", 4000, g()))
