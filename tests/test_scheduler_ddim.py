import math

import pytest
import torch

from perception.diffusion import DDIMScheduler, SchedulerConfig


def _sample_with_oracle(s: DDIMScheduler, prediction_type: str, seed: int, batch: int):
    """(x0, the sample) of DDIM over s.timesteps from noise, with a denoiser that knows x0."""
    g = torch.Generator().manual_seed(seed)
    x0 = torch.randn(batch, 50, 2, generator=g, dtype=torch.float64)
    x = torch.randn(batch, 50, 2, generator=g, dtype=torch.float64)
    for t in s.timesteps.tolist():
        ab = s.alphas_cumprod[t].item()
        eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
        v = math.sqrt(ab) * eps - math.sqrt(1 - ab) * x0
        x = s.step({"epsilon": eps, "sample": x0, "v_prediction": v}[prediction_type], t, x).prev_sample
    return x0, x



@pytest.mark.parametrize("steps", [1, 3, 5, 50])
@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_oracle_denoiser_returns_x0_exactly(steps, prediction_type):
    s = DDIMScheduler(SchedulerConfig(prediction_type=prediction_type, clip_sample=None))
    s.set_timesteps(steps)
    assert s.timesteps[0] == 49 and len(s.timesteps) == steps and (steps == 1 or s.timesteps[-1] == 0)
    x0, x = _sample_with_oracle(s, prediction_type, seed=0, batch=4)
    assert torch.allclose(x, x0, atol=1e-10)


def test_step_closed_form():
    s = DDIMScheduler(SchedulerConfig(clip_sample=None))
    s.set_timesteps(5)
    ts = s.timesteps.tolist()
    g = torch.Generator().manual_seed(3)
    x, eps = torch.randn(1, 50, 2, generator=g), torch.randn(1, 50, 2, generator=g)
    t, tp = ts[1], ts[2]
    ab, abp = s.alphas_cumprod[t].item(), s.alphas_cumprod[tp].item()
    x0 = (x - math.sqrt(1 - ab) * eps) / math.sqrt(ab)
    out = s.step(eps, t, x)
    assert torch.allclose(out.prev_sample, math.sqrt(abp) * x0 + math.sqrt(1 - abp) * eps, atol=1e-5)


def test_bad_step_counts():
    s = DDIMScheduler()
    for n in (0, 51):
        with pytest.raises(ValueError, match="num_inference_steps"):
            s.set_timesteps(n)


@pytest.mark.parametrize("final", [0, 12, 30])
def test_final_timestep_ends_the_steps_there_and_an_oracle_still_returns_x0(final):
    s = DDIMScheduler(SchedulerConfig(prediction_type="v_prediction", clip_sample=None))
    s.set_timesteps(3, final_timestep=final)
    assert s.timesteps.tolist() == [49, round((49 + final) / 2), final]  # halves to even, as torch
    x0, x = _sample_with_oracle(s, "v_prediction", seed=1, batch=2)
    assert torch.allclose(x, x0, atol=1e-10)
    with pytest.raises(ValueError, match="final_timestep"):
        s.set_timesteps(2, final_timestep=50)


def test_v_target_closed_form_and_its_split():
    """target() is v = sqrt(ab) eps - sqrt(1 - ab) x0; split() of that target at x_t gives back x0 and eps."""
    s = DDIMScheduler(SchedulerConfig(prediction_type="v_prediction", clip_sample=None))
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(5, 50, 2, generator=g, dtype=torch.float64)
    eps = torch.randn(5, 50, 2, generator=g, dtype=torch.float64)
    t = torch.tensor([0, 7, 24, 40, 49])
    ab = s.alphas_cumprod[t].view(5, 1, 1)
    v = s.target(x0, eps, t)
    assert torch.allclose(v, ab.sqrt() * eps - (1 - ab).sqrt() * x0, atol=1e-12)
    xt = s.add_noise(x0, eps, t)
    x0_hat, eps_hat = s.split(v, t.view(5), xt)
    assert torch.allclose(x0_hat, x0, atol=1e-10) and torch.allclose(eps_hat, eps, atol=1e-10)
    with pytest.raises(ValueError, match="timesteps"):
        s.target(x0, eps)


@pytest.mark.parametrize("prediction_type", ["epsilon", "sample", "v_prediction"])
def test_explicit_timesteps_oracle_returns_x0_and_bad_lists_are_refused(prediction_type):
    """set_timesteps(timesteps=[...]) as in diffusers: that schedule exactly, and an oracle
    denoiser still returns x0 through it."""
    s = DDIMScheduler(SchedulerConfig(prediction_type=prediction_type, clip_sample=None))
    s.set_timesteps(timesteps=[49, 10, 3, 0])
    assert s.timesteps.tolist() == [49, 10, 3, 0]
    x0, x = _sample_with_oracle(s, prediction_type, seed=1, batch=3)
    assert torch.allclose(x, x0, atol=1e-10)
    for bad in ([], [10, 10], [0, 49], [50, 0], [49, -1]):
        with pytest.raises(ValueError, match="strictly decreasing"):
            s.set_timesteps(timesteps=bad)
    with pytest.raises(ValueError, match="not both"):
        s.set_timesteps(2, timesteps=[49, 0])
