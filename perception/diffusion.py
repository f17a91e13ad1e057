"""Diffusion schedulers in the style of diffusers: `set_timesteps`, `step`, `add_noise`.

Timesteps are indices t = 0 .. T-1 into the schedule (t = T-1 is the noisiest). Training draws
t uniformly over the whole range 0..T-1 (the official code never trains T-1 yet starts there).
The cosine schedule is Nichol & Dhariwal's: alpha_bar(t) = f(t+1) / f(0), f(s) = cos^2(((s/T)+0.008)/1.008 * pi/2),
betas clipped to 0.999. With T = 50 as in the paper.

`prediction_type` is "epsilon" (the paper), "sample" (x0) or "v_prediction" (Salimans & Ho's
v = sqrt(ab) eps - sqrt(1 - ab) x0, as in diffusers: x0 = sqrt(ab) x_t - sqrt(1 - ab) v, so a small
noise level passes x_t through and the model only corrects it). Both samplers turn a model output
into (x0, eps) the same way, so a model of any kind works with either sampler.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch


@dataclass(frozen=True)
class SchedulerConfig:
    num_train_timesteps: int = 50
    beta_schedule: str = "cosine"
    prediction_type: str = "epsilon"
    clip_sample: float | None = 3.0  # clip predicted x0 to [-c, c] (normalized units); None: off

    def to_dict(self) -> dict:
        return asdict(self)


PREDICTION_TYPES = ("epsilon", "sample", "v_prediction")


def cosine_alphas_cumprod(T: int, s: float = 0.008) -> torch.Tensor:
    steps = torch.arange(T + 1, dtype=torch.float64)
    f = torch.cos(((steps / T) + s) / (1 + s) * math.pi / 2) ** 2
    ab = f / f[0]
    betas = (1 - ab[1:] / ab[:-1]).clamp(max=0.999)
    return torch.cumprod(1 - betas, 0)


class _Base:
    def __init__(self, config: SchedulerConfig = SchedulerConfig()):
        if config.beta_schedule == "cosine":
            ab = cosine_alphas_cumprod(config.num_train_timesteps)
        elif config.beta_schedule == "linear":
            betas = torch.linspace(1e-4, 0.02 * 1000 / config.num_train_timesteps, config.num_train_timesteps,
                                   dtype=torch.float64)
            ab = torch.cumprod(1 - betas, 0)
        else:
            raise ValueError(f"unknown beta_schedule {config.beta_schedule!r}")
        if config.prediction_type not in PREDICTION_TYPES:
            raise ValueError(f"unknown prediction_type {config.prediction_type!r}")
        self.config = config
        self.alphas_cumprod = ab  # float64, (T,)
        self.betas = 1 - ab / torch.cat([torch.ones(1, dtype=ab.dtype), ab[:-1]])
        self.timesteps = torch.arange(config.num_train_timesteps - 1, -1, -1)

    @property
    def num_train_timesteps(self) -> int:
        return self.config.num_train_timesteps

    def _ab(self, t, like: torch.Tensor) -> torch.Tensor:
        """alpha_bar at integer t (int or (B,) tensor), shaped to broadcast against `like` (B, ...)."""
        t = torch.as_tensor(t)
        ab = self.alphas_cumprod.to(like.device)[t.long().to(like.device)].to(like.dtype)
        return ab.reshape(ab.shape + (1,) * (like.ndim - ab.ndim))

    def add_noise(self, original: torch.Tensor, noise: torch.Tensor, timesteps) -> torch.Tensor:
        """Forward process q(x_t | x_0): sqrt(ab_t) x0 + sqrt(1 - ab_t) noise."""
        ab = self._ab(timesteps, original)
        return ab.sqrt() * original + (1 - ab).sqrt() * noise

    def split(self, model_output: torch.Tensor, t, sample: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(x0, eps) implied by a model output at step t."""
        ab = self._ab(t, sample)
        if self.config.prediction_type == "epsilon":
            eps = model_output
            x0 = (sample - (1 - ab).sqrt() * eps) / ab.sqrt()
        elif self.config.prediction_type == "v_prediction":
            x0 = ab.sqrt() * sample - (1 - ab).sqrt() * model_output
            eps = (1 - ab).sqrt() * sample + ab.sqrt() * model_output
        else:
            x0 = model_output
            eps = (sample - ab.sqrt() * x0) / (1 - ab).clamp(min=1e-12).sqrt()
        if self.config.clip_sample is not None:
            c = self.config.clip_sample
            x0c = x0.clamp(-c, c)
            if not torch.equal(x0c, x0):
                eps = (sample - ab.sqrt() * x0c) / (1 - ab).clamp(min=1e-12).sqrt()
            x0 = x0c
        return x0, eps

    def target(self, x0: torch.Tensor, noise: torch.Tensor, timesteps=None) -> torch.Tensor:
        """The training target for the configured prediction type (timesteps: needed for v)."""
        if self.config.prediction_type == "epsilon":
            return noise
        if self.config.prediction_type == "v_prediction":
            if timesteps is None:
                raise ValueError("the v_prediction target needs the timesteps")
            ab = self._ab(timesteps, x0)
            return ab.sqrt() * noise - (1 - ab).sqrt() * x0
        return x0


@dataclass
class StepOutput:
    prev_sample: torch.Tensor
    pred_original_sample: torch.Tensor


class DDPMScheduler(_Base):
    """Ancestral DDPM sampling (the paper's sampler), posterior variance beta_tilde."""

    def set_timesteps(self, num_inference_steps: int | None = None) -> None:
        n = num_inference_steps or self.num_train_timesteps
        if n != self.num_train_timesteps:
            raise ValueError("DDPMScheduler samples every training step; use DDIMScheduler for fewer steps")
        self.timesteps = torch.arange(self.num_train_timesteps - 1, -1, -1)

    def step(self, model_output: torch.Tensor, timestep: int, sample: torch.Tensor,
             generator: torch.Generator | None = None, noise: torch.Tensor | None = None) -> StepOutput:
        t = int(timestep)
        x0, _ = self.split(model_output, t, sample)
        ab_t = self.alphas_cumprod[t]
        ab_prev = self.alphas_cumprod[t - 1] if t > 0 else torch.tensor(1.0, dtype=torch.float64)
        beta_t = 1 - ab_t / ab_prev
        c0 = (ab_prev.sqrt() * beta_t / (1 - ab_t)).item()
        ct = ((1 - beta_t).sqrt() * (1 - ab_prev) / (1 - ab_t)).item()
        mean = c0 * x0 + ct * sample
        if t == 0:
            return StepOutput(mean, x0)
        var = (beta_t * (1 - ab_prev) / (1 - ab_t)).item()
        if noise is None:
            noise = torch.randn(sample.shape, generator=generator, dtype=sample.dtype, device=sample.device)
        return StepOutput(mean + math.sqrt(var) * noise, x0)


class DDIMScheduler(_Base):
    """Deterministic DDIM (eta = 0) over a few evenly spaced steps; the last step goes to alpha_bar = 1,
    so an oracle denoiser returns x0 exactly."""

    def set_timesteps(self, num_inference_steps: int | None = None, final_timestep: int = 0,
                      timesteps: list[int] | None = None) -> None:
        """num_inference_steps evenly spaced from T-1 down to final_timestep (the last model call;
        its x0 is the sample). final_timestep > 0 suits v-prediction, whose output at t = 0 is
        almost its input. Or, as in diffusers, an explicit `timesteps` list (strictly decreasing,
        in 0..T-1) instead of the count."""
        T = self.num_train_timesteps
        if timesteps is not None:
            if num_inference_steps is not None:
                raise ValueError("give num_inference_steps or timesteps, not both")
            ts = [int(v) for v in timesteps]
            if not ts or any(b >= a for a, b in zip(ts, ts[1:])) or ts[-1] < 0 or ts[0] > T - 1:
                raise ValueError(f"timesteps must be strictly decreasing in 0..{T - 1}, got {list(timesteps)}")
            self.timesteps = torch.tensor(ts, dtype=torch.long)
            return
        if num_inference_steps is None:
            raise ValueError("give num_inference_steps or timesteps")
        if not 1 <= num_inference_steps <= T:
            raise ValueError(f"num_inference_steps must be in 1..{T}, got {num_inference_steps}")
        if not 0 <= final_timestep <= T - 1:
            raise ValueError(f"final_timestep must be in 0..{T - 1}, got {final_timestep}")
        ts = torch.linspace(T - 1, final_timestep, num_inference_steps).round().long()
        self.timesteps = torch.unique_consecutive(ts)

    def step(self, model_output: torch.Tensor, timestep: int, sample: torch.Tensor,
             prev_timestep: int | None = None, **_) -> StepOutput:
        t = int(timestep)
        if prev_timestep is None:
            ts = self.timesteps.tolist()
            i = ts.index(t)
            prev_timestep = ts[i + 1] if i + 1 < len(ts) else -1
        x0, eps = self.split(model_output, t, sample)
        if prev_timestep < 0:
            return StepOutput(x0, x0)
        ab_prev = self.alphas_cumprod[prev_timestep].item()
        return StepOutput(math.sqrt(ab_prev) * x0 + math.sqrt(1 - ab_prev) * eps, x0)
