import math

import pytest
import torch

from perception.diffusion import DDIMScheduler, SchedulerConfig


@pytest.mark.parametrize("steps", [1, 3, 5, 50])
@pytest.mark.parametrize("prediction_type", ["epsilon", "sample"])
def test_oracle_denoiser_returns_x0_exactly(steps, prediction_type):
    s = DDIMScheduler(SchedulerConfig(prediction_type=prediction_type, clip_sample=None))
    s.set_timesteps(steps)
    assert s.timesteps[0] == 49 and len(s.timesteps) == steps and (steps == 1 or s.timesteps[-1] == 0)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    x = torch.randn(4, 50, 2, generator=g, dtype=torch.float64)
    for t in s.timesteps.tolist():
        ab = s.alphas_cumprod[t].item()
        eps = (x - math.sqrt(ab) * x0) / math.sqrt(1 - ab)
        x = s.step(eps if prediction_type == "epsilon" else x0, t, x).prev_sample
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
