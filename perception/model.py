"""ContourDiff: a denoiser over N contour points conditioned on the image (paper §III-B/C).

- An image encoder trained from scratch (residual CNN) gives a feature map at stride 8 and a
  coarser map at stride 16 whose cells become global image tokens.
- Each contour point samples the stride-8 features bilinearly at its position
  (F.grid_sample, align_corners=False: DESIGN.md's normalized convention), adds a Fourier
  embedding of its position and a learned index embedding. `ModelConfig.point_strides` may add
  the encoder's finer maps (stride 4, 2): each is sampled the same way and added through its own
  projection, zero-initialised, so a model extended from a stride-8 checkpoint starts where it was.
- A sinusoidal timestep token and an optional command token (the paper's class token; index 6 =
  "no command", used for command dropout) join the point tokens in a stack of transformer blocks
  (self-attention over points + tokens, cross-attention to the global image tokens, MLP).
- A head predicts the noise (or x0) per point.
`encode(image)` runs once per image; its output (features, cross-attention keys/values) is shared
by every sample and every denoising step (`denoise`).

Contour coordinates inside the model are normalized by the dataset's per-axis mean/std
(`ContourNormalizer`, saved with the model).

`ContourDiff.set_fast_inference(True)` (what `ContourDiffPolicy` does by default,
`SamplingConfig.fast_inference`) changes how inference is computed, not what: on a CPU, in float32
and without autograd, the transformer's linear layers run through oneDNN's fused linear (the MLP's
GELU fused into its first layer) instead of MKL's GEMM, and the encoder in channels-last layout.
The outputs agree to float rounding (about 1e-6; tests/test_model.py). One predict() call of
the shipped checkpoint (6 corridors, 2 DDIM steps) took 4-10 % less time on session 28's AMD host
(medians of blocks of calls alternating between the two, one or two threads); one linear layer of
the transformer's shape 0.60 ms against MKL's 0.91. Training (autograd on) never takes it.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from perception.commands import COMMANDS

NULL_COMMAND = len(COMMANDS)  # index of the "no command" token


def _onednn_linear_op():
    """torch's oneDNN fused linear (the op its CPU compiler emits), or None where this build lacks it."""
    try:
        return torch.ops.mkldnn._linear_pointwise
    except (AttributeError, RuntimeError):
        return None


_ONEDNN_LINEAR = _onednn_linear_op() if torch.backends.mkldnn.is_available() else None


def linear(x: torch.Tensor, layer: nn.Linear, gelu: bool = False, fast: bool = False) -> torch.Tensor:
    """layer(x), then GELU (erf form, nn.GELU's) if `gelu`. fast: through oneDNN's fused linear when
    that applies (the op exists, x is a float32 CPU tensor, autograd is off); the same values to
    float rounding. Anything else takes F.linear."""
    if (fast and _ONEDNN_LINEAR is not None and x.dtype == torch.float32 and x.device.type == "cpu"
            and layer.weight.dtype == torch.float32 and not torch.is_grad_enabled()):
        return _ONEDNN_LINEAR(x, layer.weight, layer.bias, "gelu" if gelu else "none", [], "none" if gelu else "")
    y = F.linear(x, layer.weight, layer.bias)
    return F.gelu(y) if gelu else y


@dataclass(frozen=True)
class ModelConfig:
    n_points: int = 50
    d_model: int = 128
    n_heads: int = 4
    n_layers: int = 4
    mlp_ratio: float = 2.0
    enc_channels: tuple[int, ...] = (16, 32, 64, 96)  # strides 2, 4, 8, 16
    fourier_freqs: int = 10
    image_mean: tuple[float, float, float] = (0.45, 0.45, 0.45)
    image_std: tuple[float, float, float] = (0.25, 0.25, 0.25)
    use_global_tokens: bool = True
    # the feature maps each contour point samples: 8 always, optionally the finer 4 and 2
    point_strides: tuple[int, ...] = (8,)

    def __post_init__(self):
        ps = tuple(int(v) for v in self.point_strides)
        if 8 not in ps or len(set(ps)) != len(ps) or not set(ps) <= {2, 4, 8}:
            raise ValueError(f"point_strides must hold 8 and may add 4 and 2, without repeats; got {self.point_strides!r}")
        object.__setattr__(self, "point_strides", ps)

    @property
    def fine_strides(self) -> tuple[int, ...]:
        """The point strides other than 8, in the configured order."""
        return tuple(v for v in self.point_strides if v != 8)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        d = dict(d)
        for k in ("enc_channels", "image_mean", "image_std", "point_strides"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)


class ContourNormalizer(nn.Module):
    """Per-axis affine normalization of contours (normalized image coords <-> model space)."""

    def __init__(self, mean=(0.0, 0.3), std=(0.3, 0.3)):
        super().__init__()
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32))

    @torch.no_grad()
    def fit(self, contours: torch.Tensor) -> "ContourNormalizer":
        """contours: (B, N, 2) valid label contours."""
        self.mean.copy_(contours.reshape(-1, 2).mean(0))
        self.std.copy_(contours.reshape(-1, 2).std(0).clamp(min=1e-3))
        return self

    def normalize(self, c: torch.Tensor) -> torch.Tensor:
        return (c - self.mean) / self.std

    def unnormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.std + self.mean


def _conv_bn(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class _ResBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.c1 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.b1 = nn.BatchNorm2d(c)
        self.c2 = nn.Conv2d(c, c, 3, 1, 1, bias=False)
        self.b2 = nn.BatchNorm2d(c)

    def forward(self, x):
        return F.relu(x + self.b2(self.c2(F.relu(self.b1(self.c1(x)), inplace=True))), inplace=True)


class ImageEncoder(nn.Module):
    """(B, 3, H, W) float in [0, 1] -> stride-8 map (B, C8, H/8, W/8) and stride-16 map (B, C16, H/16, W/16)."""

    def __init__(self, channels=(32, 64, 96, 128)):
        super().__init__()
        c1, c2, c3, c4 = channels
        self.s2 = nn.Sequential(_conv_bn(3, c1, 2), _conv_bn(c1, c1))
        self.s4 = nn.Sequential(_conv_bn(c1, c2, 2), _ResBlock(c2))
        self.s8 = nn.Sequential(_conv_bn(c2, c3, 2), _ResBlock(c3), _ResBlock(c3))
        self.s16 = nn.Sequential(_conv_bn(c3, c4, 2), _ResBlock(c4))
        self.out_channels = (c3, c4)
        self.channels = {2: c1, 4: c2, 8: c3, 16: c4}

    def forward(self, x):
        m = self.maps(x)
        return m[8], m[16]

    def maps(self, x) -> dict[int, torch.Tensor]:
        """(B, 3, H, W) -> {stride: map} for strides 2, 4, 8 and 16 (one pass)."""
        f2 = self.s2(x)
        f4 = self.s4(f2)
        f8 = self.s8(f4)
        return {2: f2, 4: f4, 8: f8, 16: self.s16(f8)}


def fuse_batchnorm(module: nn.Module) -> nn.Module:
    """Inference copy of `module` with every BatchNorm2d that follows a Conv2d folded into that
    convolution (eval-mode statistics; the BN becomes Identity). Same outputs to float precision,
    fewer passes over the feature maps. The original is left untouched (training keeps its BNs)."""
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    m = copy.deepcopy(module).eval()

    def fold(parent: nn.Module) -> None:
        names = list(parent._modules)
        for i, name in enumerate(names):
            child = parent._modules[name]
            if isinstance(child, nn.BatchNorm2d) and i > 0:
                prev = parent._modules[names[i - 1]]
                if isinstance(prev, nn.Conv2d):
                    parent._modules[names[i - 1]] = fuse_conv_bn_eval(prev, child)
                    parent._modules[name] = nn.Identity()
            elif child is not None:
                fold(child)

    fold(m)  # pairs follow registration order: _conv_bn's (conv, bn, relu), _ResBlock's c1, b1, c2, b2
    return m


def sinusoidal(t: torch.Tensor, dim: int, max_period: float = 1000.0) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    a = t.float()[:, None] * freqs[None] * (1000.0 / 50.0)
    return torch.cat([torch.sin(a), torch.cos(a)], -1)


class FourierEmbedding(nn.Module):
    def __init__(self, n_freqs: int, d_out: int):
        super().__init__()
        self.register_buffer("freqs", (2.0 ** torch.arange(n_freqs, dtype=torch.float32)) * math.pi / 2)
        self.proj = nn.Linear(4 * n_freqs + 2, d_out)

    def forward(self, p):  # p: (..., 2) in image-normalized coords
        a = p[..., None] * self.freqs  # (..., 2, F)
        feats = torch.cat([p, torch.sin(a).flatten(-2), torch.cos(a).flatten(-2)], -1)
        return self.proj(feats)


class Block(nn.Module):
    """Pre-norm transformer block: self-attention, cross-attention to image tokens, MLP."""

    def __init__(self, d, heads, mlp_ratio, cross: bool):
        super().__init__()
        self.h = heads
        self.n1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.o1 = nn.Linear(d, d)
        self.cross = cross
        if cross:
            self.n2 = nn.LayerNorm(d)
            self.q2 = nn.Linear(d, d)
            self.kv2 = nn.Linear(d, 2 * d)  # applied once per image in `precompute`
            self.o2 = nn.Linear(d, d)
        self.n3 = nn.LayerNorm(d)
        self.mlp = nn.Sequential(nn.Linear(d, int(d * mlp_ratio)), nn.GELU(), nn.Linear(int(d * mlp_ratio), d))
        self.fast = False  # ContourDiff.set_fast_inference

    def _heads(self, x):
        B, L, D = x.shape
        return x.view(B, L, self.h, D // self.h).transpose(1, 2)

    def precompute(self, img_tokens):
        k, v = linear(img_tokens, self.kv2, fast=self.fast).chunk(2, -1)
        return self._heads(k), self._heads(v)

    def forward(self, x, kv=None, per_image: int = 1):
        """x: (S, L, D) tokens; kv: this block's image keys/values, (S / per_image, heads, L_img,
        d_head) each: sample i attends to image i // per_image (its queries are stacked along the
        length axis, which is exact for attention and copies no image tokens)."""
        B, L, D = x.shape
        f = self.fast
        q, k, v = linear(self.n1(x), self.qkv, fast=f).chunk(3, -1)
        a = F.scaled_dot_product_attention(self._heads(q), self._heads(k), self._heads(v))
        x = x + linear(a.transpose(1, 2).reshape(B, L, D), self.o1, fast=f)
        if self.cross and kv is not None:
            q2 = linear(self.n2(x), self.q2, fast=f)  # (S, L, D)
            if per_image > 1:
                q2 = q2.reshape(B // per_image, per_image * L, D)
            a = F.scaled_dot_product_attention(self._heads(q2), kv[0], kv[1])  # (B', h, L', d)
            x = x + linear(a.transpose(1, 2).reshape(B, L, D), self.o2, fast=f)
        return x + linear(linear(self.n3(x), self.mlp[0], gelu=True, fast=f), self.mlp[2], fast=f)


@dataclass
class ImageContext:
    """What `encode` computes once per image: shared by all samples and steps."""

    f8: torch.Tensor  # (B, C8, h, w)
    kv: list  # per block: (k, v) each (B, heads, L_img, d_head), or None
    per_image: int = 1  # samples per image: sample i belongs to image i // per_image (`repeat`)
    fine: tuple = ()  # the finer maps of ModelConfig.fine_strides, each (B, C_s, H/s, W/s)


class ContourDiff(nn.Module):
    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = c = config
        self.encoder = ImageEncoder(c.enc_channels)
        c8, c16 = self.encoder.out_channels
        d = c.d_model
        self.point_feat = nn.Linear(c8, d)
        self.point_feat_fine = nn.ModuleList(nn.Linear(self.encoder.channels[st], d) for st in c.fine_strides)
        for lin in self.point_feat_fine:
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)
        self.pos = FourierEmbedding(c.fourier_freqs, d)
        self.index = nn.Parameter(torch.randn(c.n_points, d) * 0.02)
        self.time_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.cmd = nn.Embedding(len(COMMANDS) + 1, d)
        if c.use_global_tokens:
            self.img_proj = nn.Linear(c16, d)
            self.img_pos = FourierEmbedding(4, d)
        self.blocks = nn.ModuleList(Block(d, c.n_heads, c.mlp_ratio, c.use_global_tokens) for _ in range(c.n_layers))
        self.norm = nn.LayerNorm(d)
        self.head = nn.Linear(d, 2)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        self.normalizer = ContourNormalizer()
        self.register_buffer("img_mean", torch.tensor(c.image_mean).view(1, 3, 1, 1))
        self.register_buffer("img_std", torch.tensor(c.image_std).view(1, 3, 1, 1))
        self.fast_inference = False

    def set_fast_inference(self, on: bool = True) -> "ContourDiff":
        """Compute inference (autograd off, float32, CPU) through oneDNN's fused linear layers and a
        channels-last encoder (the module docstring); the same outputs to float rounding. Returns self."""
        self.fast_inference = bool(on)
        for b in self.blocks:
            b.fast = self.fast_inference
        # off again: back to the default layout, so that torch's default kernels run as before
        self.encoder.to(memory_format=torch.channels_last if self.fast_inference else torch.contiguous_format)
        return self

    def encode(self, images: torch.Tensor) -> ImageContext:
        """images: (B, H, W, 3) uint8 or (B, 3, H, W) float in [0, 1] -> ImageContext."""
        if images.dtype == torch.uint8:
            images = images.permute(0, 3, 1, 2).float() / 255.0
        x = (images - self.img_mean) / self.img_std
        if self.fast_inference and not torch.is_grad_enabled() and x.device.type == "cpu":
            # channels-last convolutions; the maps used leave in the default layout
            maps = self.encoder.maps(x.contiguous(memory_format=torch.channels_last))
            maps = {st: maps[st].contiguous() for st in {8, 16, *self.config.fine_strides}}
        else:
            maps = self.encoder.maps(x)
        f8, f16 = maps[8], maps[16]
        fine = tuple(maps[st] for st in self.config.fine_strides)
        kv = [None] * len(self.blocks)
        if self.config.use_global_tokens:
            B, C, h, w = f16.shape
            ys = (torch.arange(h, device=f16.device, dtype=torch.float32) + 0.5) / h * 2 - 1
            xs = (torch.arange(w, device=f16.device, dtype=torch.float32) + 0.5) / w * 2 - 1
            grid = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), -1).reshape(1, h * w, 2)
            tok = self.img_proj(f16.flatten(2).transpose(1, 2)) + self.img_pos(grid)
            kv = [b.precompute(tok) for b in self.blocks]
        return ImageContext(f8, kv, 1, fine)

    @staticmethod
    def select(ctx: ImageContext, index: torch.Tensor) -> ImageContext:
        """Context rows for samples: index (S,) of the image each sample belongs to (copies the
        rows; `repeat` is the copy-free form of index = arange(B).repeat_interleave(k))."""
        if ctx.per_image != 1:
            raise ValueError("select() takes a per-image context (straight from encode)")
        kv = [None if p is None else (p[0][index], p[1][index]) for p in ctx.kv]
        return ImageContext(ctx.f8[index], kv, 1, tuple(f[index] for f in ctx.fine))

    @staticmethod
    def repeat(ctx: ImageContext, k: int) -> ImageContext:
        """The context of k samples per image (samples ordered image by image), without copying
        the image features: denoise() samples and attends per image."""
        if ctx.per_image != 1:
            raise ValueError("repeat() takes a per-image context (straight from encode)")
        return ImageContext(ctx.f8, ctx.kv, int(k), ctx.fine)

    def denoise(self, x: torch.Tensor, t: torch.Tensor, ctx: ImageContext, command: torch.Tensor | None = None):
        """x: (S, N, 2) noisy contours in model (normalized) space; t: (S,) timestep indices;
        ctx: per-sample context (see `select`); command: (S,) ids 0..5 or NULL_COMMAND (None: all null)
        -> (S, N, 2) the model output (noise or x0 per the scheduler's prediction type)."""
        S, N, _ = x.shape
        k = ctx.per_image
        if S != ctx.f8.shape[0] * k:
            raise ValueError(f"{S} samples for a context of {ctx.f8.shape[0]} images x {k} samples")
        pts = self.normalizer.unnormalize(x)  # image-normalized coords
        grid = pts.clamp(-1.5, 1.5).reshape(S // k, k, N, 2)  # each image's samples as grid rows
        feat = F.grid_sample(ctx.f8, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
        feat = feat.permute(0, 2, 3, 1).reshape(S, N, -1)  # (S, N, C8)
        temb = self.time_mlp(sinusoidal(t, self.config.d_model))
        h = self.point_feat(feat) + self.pos(pts) + self.index[None] + temb[:, None]
        for fmap, lin in zip(ctx.fine, self.point_feat_fine):
            ff = F.grid_sample(fmap, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            h = h + lin(ff.permute(0, 2, 3, 1).reshape(S, N, -1))
        if command is None:
            command = torch.full((S,), NULL_COMMAND, dtype=torch.long, device=x.device)
        toks = torch.stack([temb, self.cmd(command)], 1)
        z = torch.cat([toks, h], 1)
        for b, kv in zip(self.blocks, ctx.kv):
            z = b(z, kv, k)
        return self.head(self.norm(z[:, 2:]))
