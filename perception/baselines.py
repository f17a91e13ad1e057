"""Baselines on the same data and a comparable budget (paper Table I).

- `SegmentationNet`: a deterministic mask predictor in the role of the paper's YOLOv11: the same
  image encoder with a light decoder to a low-resolution mask logit (stride 4), trained with
  BCE + Dice on the label masks. One mask per image (its K "samples" are identical).
- `MaskDiffusionNet`: SegDiff-style diffusion over a low-resolution mask in [-1, 1], conditioned
  on the image: a small U-Net-like denoiser that takes the noisy mask, the image features and the
  timestep and predicts the noise; sampled with DDIM; the mask is the sign of the result.
Both output masks at the rig's resolution (bilinear upsampling of the logits); for a fair
comparison every predicted mask goes through the canonical contour and the labels' rasteriser
(`masks_via_contour`), like ContourDiff's.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from perception.checkpoint import load_checkpoint
from perception.contour import canonical_contour, contour_to_mask
from perception.diffusion import DDIMScheduler, SchedulerConfig
from perception.model import ImageEncoder, _conv_bn, _ResBlock, sinusoidal

LOWRES_STRIDE = 4


@dataclass(frozen=True)
class BaselineConfig:
    enc_channels: tuple[int, ...] = (16, 32, 64, 96)
    image_mean: tuple[float, float, float] = (0.45, 0.45, 0.45)
    image_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    dec_channels: int = 64
    sample_steps: int = 10  # mask diffusion: DDIM steps

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "BaselineConfig":
        d = dict(d)
        for k in ("enc_channels", "image_mean", "image_std"):
            d[k] = tuple(d[k])
        return cls(**d)


class _Backbone(nn.Module):
    """Image -> fused stride-4 features (the shared encoder plus a small top-down path)."""

    def __init__(self, cfg: BaselineConfig):
        super().__init__()
        self.enc = ImageEncoder(cfg.enc_channels)
        c1, c2, c3, c4 = cfg.enc_channels
        d = cfg.dec_channels
        self.l16 = nn.Conv2d(c4, d, 1)
        self.l8 = nn.Conv2d(c3, d, 1)
        self.l4 = nn.Conv2d(c2, d, 1)
        self.fuse = _conv_bn(d, d)
        self.register_buffer("img_mean", torch.tensor(cfg.image_mean).view(1, 3, 1, 1))
        self.register_buffer("img_std", torch.tensor(cfg.image_std).view(1, 3, 1, 1))

    def forward(self, images):
        if images.dtype == torch.uint8:
            images = images.permute(0, 3, 1, 2).float() / 255.0
        x = (images - self.img_mean) / self.img_std
        e = self.enc
        f4 = e.s4(e.s2(x))
        f8 = e.s8(f4)
        f16 = e.s16(f8)
        y = F.interpolate(self.l16(f16), size=f8.shape[-2:], mode="bilinear", align_corners=False) + self.l8(f8)
        y = F.interpolate(y, size=f4.shape[-2:], mode="bilinear", align_corners=False) + self.l4(f4)
        return self.fuse(y)


class SegmentationNet(nn.Module):
    def __init__(self, cfg: BaselineConfig = BaselineConfig()):
        super().__init__()
        self.config = cfg
        self.backbone = _Backbone(cfg)
        self.head = nn.Sequential(_ResBlock(cfg.dec_channels), nn.Conv2d(cfg.dec_channels, 1, 1))

    def forward(self, images):  # -> (B, 1, H/4, W/4) logits
        return self.head(self.backbone(images))

    def loss(self, images, target_lowres):
        logit = self(images)
        p = torch.sigmoid(logit)
        bce = F.binary_cross_entropy_with_logits(logit, target_lowres)
        inter = (p * target_lowres).sum((1, 2, 3))
        dice = 1 - (2 * inter + 1) / (p.sum((1, 2, 3)) + target_lowres.sum((1, 2, 3)) + 1)
        return bce + dice.mean()

    @torch.inference_mode()
    def predict_masks(self, images, k: int = 1, seed: int = 0, **_) -> np.ndarray:
        logit = self(images)
        H, W = images.shape[1:3]
        up = F.interpolate(logit, size=(H, W), mode="bilinear", align_corners=False)[:, 0] > 0
        return up[:, None].expand(-1, k, -1, -1).numpy()


class MaskDiffusionNet(nn.Module):
    def __init__(self, cfg: BaselineConfig = BaselineConfig(), scheduler: SchedulerConfig = SchedulerConfig()):
        super().__init__()
        self.config = cfg
        d = cfg.dec_channels
        self.backbone = _Backbone(cfg)
        self.inp = nn.Conv2d(1, d, 3, 1, 1)
        self.time = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, 2 * d))
        self.down = _conv_bn(2 * d, d, 2)
        self.mid = nn.Sequential(_ResBlock(d), _ResBlock(d))
        self.up = _conv_bn(2 * d, d)
        self.out = nn.Conv2d(d, 1, 3, 1, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)
        self.scheduler_config = scheduler
        self.sched = DDIMScheduler(scheduler)

    def denoise(self, x, t, feats):
        scale, shift = self.time(sinusoidal(t, self.config.dec_channels)).chunk(2, -1)
        h = torch.cat([self.inp(x), feats], 1)
        h0 = h[:, : self.config.dec_channels] * (1 + scale[..., None, None]) + shift[..., None, None]
        h = torch.cat([h0, h[:, self.config.dec_channels:]], 1)
        z = self.mid(self.down(h))
        z = F.interpolate(z, size=h.shape[-2:], mode="bilinear", align_corners=False)
        return self.out(self.up(torch.cat([z, h0], 1)))

    def loss(self, images, target_lowres, samples_per_image: int = 2, generator=None):
        feats = self.backbone(images).repeat_interleave(samples_per_image, 0)
        x0 = (target_lowres * 2 - 1).repeat_interleave(samples_per_image, 0)
        t = torch.randint(0, self.sched.num_train_timesteps, (x0.shape[0],), generator=generator)
        noise = torch.randn(x0.shape, generator=generator)
        xt = self.sched.add_noise(x0, noise, t)
        return F.mse_loss(self.denoise(xt, t, feats), self.sched.target(x0, noise, t))

    @torch.inference_mode()
    def predict_masks(self, images, k: int = 6, seed: int = 0, steps: int | None = None, **_) -> np.ndarray:
        B, H, W = images.shape[0], images.shape[1], images.shape[2]
        feats = self.backbone(images).repeat_interleave(k, 0)
        g = torch.Generator().manual_seed(int(seed))
        x = torch.randn((B * k, 1) + feats.shape[-2:], generator=g)
        self.sched.set_timesteps(steps or self.config.sample_steps)
        for t in self.sched.timesteps.tolist():
            out = self.denoise(x, torch.full((B * k,), t, dtype=torch.long), feats)
            x = self.sched.step(out, t, x).prev_sample
        up = F.interpolate(x, size=(H, W), mode="bilinear", align_corners=False)[:, 0] > 0
        return up.reshape(B, k, H, W).numpy()


def masks_via_contour(masks: np.ndarray) -> np.ndarray:
    """(..., H, W) predicted masks -> the same masks through the canonical contour and the labels'
    rasteriser (empty where no contour is usable)."""
    m = np.asarray(masks, dtype=bool)
    flat = m.reshape((-1,) + m.shape[-2:])
    out = np.zeros_like(flat)
    for i, x in enumerate(flat):
        r = canonical_contour(x)
        if r.valid:
            out[i] = contour_to_mask(r.contour, *x.shape)
    return out.reshape(m.shape)


def lowres_target(masks: np.ndarray, stride: int = LOWRES_STRIDE) -> np.ndarray:
    """(F, H, W) bool -> (F, 1, H/s, W/s) float32 area-averaged occupancy."""
    F_, H, W = masks.shape
    out = np.stack([cv2.resize(m.astype(np.float32), (W // stride, H // stride), interpolation=cv2.INTER_AREA)
                    for m in masks])
    return out[:, None]


def load_baseline(folder: str | Path):
    weights, config, _ = load_checkpoint(folder)
    cfg = BaselineConfig.from_dict(config["model"])
    if config["method"] == "segmentation":
        net = SegmentationNet(cfg)
    elif config["method"] == "mask_diffusion":
        net = MaskDiffusionNet(cfg, SchedulerConfig(**config["scheduler"]))
    else:
        raise ValueError(f"{folder} holds a {config['method']!r} model, not a baseline")
    net.load_state_dict(weights)
    return net.eval(), config
