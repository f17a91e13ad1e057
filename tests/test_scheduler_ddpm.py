import math

import pytest
import torch

from perception.diffusion import DDPMScheduler, SchedulerConfig, cosine_alphas_cumprod


def test_cosine_schedule_closed_form():
    T = 50
    ab = cosine_alphas_cumprod(T)
    f = lambda t: math.cos(((t / T) + 0.008) / 1.008 * math.pi / 2) ** 2
    for t in (0, 9, 25, 48):
        assert ab[t].item() == pytest.approx(f(t + 1) / f(0), rel=1e-9)
    assert ab[-1] < 1e-3 and torch.all(ab[1:] < ab[:-1])


def test_add_noise_closed_form():
    s = DDPMScheduler()
    x0, n = torch.randn(3, 50, 2, generator=torch.Generator().manual_seed(0)), torch.randn(3, 50, 2)
    t = torch.tensor([0, 10, 49])
    xt = s.add_noise(x0, n, t)
    for i in range(3):
        ab = s.alphas_cumprod[t[i]].item()
        assert torch.allclose(xt[i], math.sqrt(ab) * x0[i] + math.sqrt(1 - ab) * n[i], atol=1e-6)


def test_step_posterior_mean_and_variance():
    s = DDPMScheduler(SchedulerConfig(clip_sample=None))
    g = torch.Generator().manual_seed(1)
    x0, eps = torch.randn(1, 50, 2, generator=g), torch.randn(1, 50, 2, generator=g)
    t = 20
    xt = s.add_noise(x0, eps, t)
    z = torch.randn(1, 50, 2, generator=g)
    out = s.step(eps, t, xt, noise=z)  # oracle epsilon
    ab_t, ab_p = s.alphas_cumprod[t].item(), s.alphas_cumprod[t - 1].item()
    beta = 1 - ab_t / ab_p
    mean = math.sqrt(ab_p) * beta / (1 - ab_t) * x0 + math.sqrt(1 - beta) * (1 - ab_p) / (1 - ab_t) * xt
    var = beta * (1 - ab_p) / (1 - ab_t)
    assert torch.allclose(out.pred_original_sample, x0, atol=1e-5)
    assert torch.allclose(out.prev_sample, mean + math.sqrt(var) * z, atol=1e-5)
    # the last step returns the predicted x0
    assert torch.allclose(s.step(eps, 0, s.add_noise(x0, eps, 0)).prev_sample, x0, atol=1e-5)


def test_clipping_keeps_the_prediction_consistent():
    s = DDPMScheduler(SchedulerConfig(clip_sample=1.0))
    x = torch.full((1, 50, 2), 5.0)
    x0, eps = s.split(torch.zeros(1, 50, 2), 5, x)
    assert x0.abs().max() <= 1.0
    assert torch.allclose(s.add_noise(x0, eps, 5), x, atol=1e-5)  # (x0, eps) still explain x_t


def test_full_chain_with_oracle_lands_on_x0():
    s = DDPMScheduler(SchedulerConfig(clip_sample=None))
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(2, 50, 2, generator=g) * 0.5
    x = torch.randn(2, 50, 2, generator=g)
    s.set_timesteps()
    assert s.timesteps[0] == 49 and s.timesteps[-1] == 0 and len(s.timesteps) == 50
    for t in s.timesteps.tolist():
        ab = s.alphas_cumprod[t].item()
        eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)  # oracle noise for the current sample
        x = s.step(eps, t, x, generator=g).prev_sample
    assert torch.allclose(x, x0, atol=1e-4)
    with pytest.raises(ValueError):
        s.set_timesteps(10)
