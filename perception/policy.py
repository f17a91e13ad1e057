"""ContourDiff inference: one entry point, `ContourDiffPolicy.predict`.

    policy = ContourDiffPolicy.from_checkpoint()          # the shipped checkpoint
    contours = policy.predict(images, command="turn_left", k=6)   # (B, K, 50, 2) normalized

Sampling variants (paper §III-C, §IV):
- sampler "ddpm" (the paper's, all T steps) or "ddim" (deterministic, few steps; the default);
- command conditioning: `command` per image (name/id) or None (unconditioned; the null token);
  `SamplingConfig.command_scale` w != 1 applies classifier-free guidance (the model is trained with
  command dropout): out = out_null + w (out_command - out_null), one batched pass for both;
- obstacle guidance: `obstacle_masks` (B, H, W) bool; after each step the points that lie inside an
  obstacle are pushed out along the gradient of the obstacle's distance field, scaled by the
  schedule (sqrt(1 - alpha_bar) of the step reached, plus a full push at the end);
- predicted obstacles: a checkpoint with an obstacle head (perception.obstacles) predicts a vehicle
  probability per pixel from the same image features; `obstacle_masks="predicted"` guides with
  its mask (probability > the head's threshold), `return_obstacles=True` also returns the
  probabilities (B, H, W), `predict_obstacles(images)` only them;
- the yield decision: a checkpoint with a yield head (perception.yield_head) says from the same
  features whether the ego should wait at a junction and where it would stop:
  `yield_speed=SPEED` also returns (probability (B,), stop distance (B,) m, the image features);
  `predict_yield` only the first two. A head with `history_lag_s` also compares the image with
  the one that long before: pass that image's features (the third element an earlier call
  returned) as `yield_history`, or its image to `predict_yield(..., history=)`. A checkpoint with
  a standing yield head as well (`yield_head_standing`, perception.yield_head --as-standing-head)
  decides from it where SPEED < its `below_mps` and from the yield head elsewhere; with a
  `blend_below_mps` as well, the probability between the two speeds is the mean of both heads'
  (the stop distance stays the yield head's);
- noise templates: `templates=True` starts each sample from its command's template contour
  (perception.templates: the mean of K canonical training labels), `templates=[commands...]` sample j from the template of
  commands[j % len]; forward-noised to t0 with fresh noise per sample, then denoised from t0.
Image features are computed once per image and shared by all samples and steps.
"""
from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from perception.camera import CameraRig
from perception.checkpoint import load_checkpoint
from perception.commands import COMMANDS, command_id
from perception.diffusion import DDIMScheduler, DDPMScheduler, SchedulerConfig
from perception.model import NULL_COMMAND, ContourDiff, ModelConfig, fuse_batchnorm

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "contourdiff"


@dataclass(frozen=True)
class SamplingConfig:
    sampler: str = "ddim"
    steps: int = 2  # DDIM steps (x0 model: 2 steps match full DDPM within 0.01 IoU, measured)
    final_timestep: int = 0  # DDIM: the last step's timestep (> 0 for a v-prediction model)
    k: int = 6
    template_t0: int = 10  # templates: start at t = t0 of T (1-based, the paper's 10 of 50)
    guidance_scale: float = 1.0  # obstacle guidance
    guidance_margin_px: float = 1.0
    command_scale: float = 1.0  # classifier-free guidance weight of the command (1: plain conditioning)
    # oneDNN's fused linear layers and a channels-last encoder on a CPU (ContourDiff.set_fast_inference):
    # the same outputs to float rounding, 4-10 % faster per call; False: torch's default kernels
    fast_inference: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


def obstacle_fields(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool obstacle mask -> (3, H, W) float32: inside-distance d (px, 0 outside) and its
    gradient (du, dv), pointing deeper into the obstacle."""
    m = mask.astype(np.uint8)
    if not m.any():
        return np.zeros((3,) + m.shape, np.float32)
    d = cv2.distanceTransform(m, cv2.DIST_L2, 3).astype(np.float32)
    gv, gu = np.gradient(cv2.GaussianBlur(d, (3, 3), 0))
    return np.stack([d, gu, gv]).astype(np.float32)


class ContourDiffPolicy:
    def __init__(self, model: ContourDiff, scheduler_config: SchedulerConfig, rig: CameraRig | None = None,
                 templates: torch.Tensor | None = None, sampling: SamplingConfig = SamplingConfig(),
                 meta: dict | None = None, obstacle_head=None, yield_head=None, standing_yield_head=None,
                 standing_below_mps: float | None = None, standing_blend_below_mps: float | None = None):
        self.model = model.eval()
        self.obstacle_head = None if obstacle_head is None else obstacle_head.eval()
        self.yield_head = None if yield_head is None else yield_head.eval()
        # the yield decision while the ego is slower than standing_below_mps (perception.yield_head,
        # --as-standing-head); the main head decides otherwise
        self.standing_yield_head = None if standing_yield_head is None else standing_yield_head.eval()
        self.standing_below_mps = standing_below_mps
        # from standing_below_mps up to standing_blend_below_mps (m/s; None: no such band) the yield
        # probability is the mean of both heads' (the standing head's history sees the cross traffic
        # move). On 36 held-out expert episodes at 0.5-3 m/s (benchmarks/bench_yield_head.py) the
        # mean's recall of "wait" is 0.836 against the yield head's 0.716, precision 0.709 / 0.676
        self.standing_blend_below_mps = standing_blend_below_mps
        if self.standing_yield_head is not None:
            if self.yield_head is None:
                raise ValueError("a standing yield head needs the main yield head beside it")
            if not (standing_below_mps is not None and math.isfinite(standing_below_mps) and standing_below_mps > 0):
                raise ValueError(f"a standing yield head needs below_mps > 0 m/s, got {standing_below_mps!r}")
            if standing_blend_below_mps is not None and not (
                    math.isfinite(standing_blend_below_mps) and standing_blend_below_mps > standing_below_mps):
                raise ValueError(f"the standing head's blend_below_mps must be finite and above its below_mps "
                                 f"({standing_below_mps} m/s), got {standing_blend_below_mps!r}")
            lags = {h.config.history_lag_s for h in (self.yield_head, self.standing_yield_head)} - {None}
            if len(lags) > 1:
                raise ValueError(f"the yield heads compare with images of different ages: {sorted(lags)} s")
            if self.standing_yield_head.config.input != self.yield_head.config.input:
                raise ValueError("the standing yield head must read what the main yield head reads")
        elif standing_blend_below_mps is not None:
            raise ValueError("blend_below_mps needs a standing yield head")
        # what predict() runs: BNs folded into the convs, inference kernels per sampling.fast_inference
        self._inference_net = fuse_batchnorm(self.model).set_fast_inference(sampling.fast_inference)
        self.scheduler_config = scheduler_config
        self.ddpm = DDPMScheduler(scheduler_config)
        self.ddim = DDIMScheduler(scheduler_config)
        self.rig = rig
        self.templates = templates  # (6, N, 2) image-normalized, or None
        self.sampling = sampling
        self.meta = meta or {}

    @property
    def _net(self) -> ContourDiff:
        """The inference copy of the model, its kernels following `sampling.fast_inference` (the
        sampling config may be replaced after construction)."""
        net = self._inference_net
        if net.fast_inference != bool(self.sampling.fast_inference):
            net.set_fast_inference(self.sampling.fast_inference)
        return net

    # ------------------------------------------------------------------ loading
    @classmethod
    def from_checkpoint(cls, folder: str | Path | None = None, sampling: SamplingConfig | None = None
                        ) -> "ContourDiffPolicy":
        folder = Path(folder) if folder is not None else DEFAULT_CHECKPOINT
        weights, config, extra = load_checkpoint(folder)
        if config.get("method", "contourdiff") != "contourdiff":
            raise ValueError(f"{folder} holds a {config.get('method')!r} model, not contourdiff")
        model = ContourDiff(ModelConfig.from_dict(config["model"]))
        model.load_state_dict(weights)
        rig = CameraRig.from_dict(config["rig"]) if "rig" in config else None
        samp = sampling or SamplingConfig(**config.get("sampling", {}))
        from perception.obstacles import head_from_tensors

        from perception.yield_head import STANDING_PREFIX
        from perception.yield_head import head_from_tensors as yield_head_from_tensors

        c8 = model.encoder.out_channels[0]
        head = head_from_tensors(extra, config, c8)
        yhead = yield_head_from_tensors(extra, config, c8)
        shead = yield_head_from_tensors(extra, config, c8, "yield_head_standing", STANDING_PREFIX)
        below = blend = None
        if shead is not None:
            below = float(config["yield_head_standing"]["below_mps"])
            blend = config["yield_head_standing"].get("blend_below_mps")
            blend = None if blend is None else float(blend)
        return cls(model, SchedulerConfig(**config["scheduler"]), rig, extra.get("templates"), samp, config, head,
                   yhead, shead, below, blend)

    @property
    def has_obstacle_head(self) -> bool:
        return self.obstacle_head is not None

    @property
    def has_yield_head(self) -> bool:
        return self.yield_head is not None

    @property
    def yield_history_lag_s(self) -> float | None:
        """s: how long before the image the yield heads' earlier image is (None: one image, or no head):
        the main head's, else the standing head's (both with history: the same, checked at load)."""
        if self.yield_head is None:
            return None
        lag = self.yield_head.config.history_lag_s
        if lag is None and self.standing_yield_head is not None:
            lag = self.standing_yield_head.config.history_lag_s
        return lag

    def standing_head_decides(self, speed) -> bool | np.ndarray:
        """Whether the yield decision at the ego's speed (m/s, scalar or (B,)) comes from the
        standing yield head (slower than its `below_mps`); False everywhere without one."""
        sp = np.asarray(speed, dtype=np.float64)
        if self.standing_yield_head is None:
            return False if sp.ndim == 0 else np.zeros(sp.shape, bool)
        out = sp < float(self.standing_below_mps)
        return bool(out) if out.ndim == 0 else out

    def standing_head_blends(self, speed) -> bool | np.ndarray:
        """Whether the yield probability at the ego's speed (m/s, scalar or (B,)) is the mean of
        both heads' (at or above `below_mps`, below `blend_below_mps`); False everywhere without a band."""
        sp = np.asarray(speed, dtype=np.float64)
        if self.standing_yield_head is None or self.standing_blend_below_mps is None:
            return False if sp.ndim == 0 else np.zeros(sp.shape, bool)
        out = (sp >= float(self.standing_below_mps)) & (sp < float(self.standing_blend_below_mps))
        return bool(out) if out.ndim == 0 else out

    @property
    def yield_on_pixels(self) -> bool:
        """True when the yield head reads the image's pixels (its own CNN), not the stride-8 features."""
        return self.yield_head is not None and self.yield_head.config.input == "pixels"

    def _yield_input(self, x_img: torch.Tensor, f8: torch.Tensor | None = None) -> torch.Tensor:
        """What the yield head reads for these images (B, H, W, 3) uint8: the images themselves for a
        head on pixels, else their stride-8 features (f8 when already computed)."""
        if self.yield_on_pixels:
            return x_img
        return self._net.encode(x_img).f8 if f8 is None else f8

    def _yield(self, x: torch.Tensor, command, speed, x_prev: torch.Tensor | None = None
               ) -> tuple[np.ndarray, np.ndarray]:
        """x / x_prev: the head's input (see _yield_input) for the images and the earlier ones."""
        if self.yield_head is None:
            raise ValueError("this checkpoint has no yield head (train one: python -m perception.yield_head)")
        B = x.shape[0]
        if command is None:
            raise ValueError("the yield decision needs a command")
        sp = torch.as_tensor(np.broadcast_to(np.asarray(speed, dtype=np.float32), (B,)).copy())
        if not torch.isfinite(sp).all():
            raise ValueError(f"yield speed must be finite (m/s), got {speed!r}")
        if x_prev is not None and self.yield_history_lag_s is None:
            x_prev = None  # a one-image head: the earlier input is not used
        cmd = self._commands(command, B)

        def run(head, rows=slice(None)):
            prev = None
            if head.config.history_lag_s is not None and x_prev is not None:
                prev = x_prev[rows]
            return head(x[rows], cmd[rows], sp[rows], prev)

        standing = torch.as_tensor(np.atleast_1d(self.standing_head_decides(sp.numpy())))
        blend = torch.as_tensor(np.atleast_1d(self.standing_head_blends(sp.numpy())))
        if not standing.any():
            lg, stop = run(self.yield_head)
        elif standing.all():
            lg, stop = run(self.standing_yield_head)
        else:  # each row from its own head
            lg_m, stop_m = run(self.yield_head, ~standing)
            lg_s, stop_s = run(self.standing_yield_head, standing)
            lg, stop = lg_m.new_empty(B), stop_m.new_empty(B)
            lg[~standing], stop[~standing] = lg_m, stop_m
            lg[standing], stop[standing] = lg_s.to(lg.dtype), stop_s.to(stop.dtype)
        p = torch.sigmoid(lg).float()
        if blend.any():  # the mean of both heads' probabilities (these rows' came from the yield head)
            lg_b, _ = run(self.standing_yield_head, blend)
            p[blend] = 0.5 * (p[blend] + torch.sigmoid(lg_b).float())
        return p.numpy(), stop.float().numpy()

    @torch.inference_mode()
    def predict_yield(self, images, command, speed, history=None) -> tuple[np.ndarray, np.ndarray]:
        """images (B, H, W, 3) uint8 (or one (H, W, 3)), command (name / id, or one per image),
        speed: the ego's speed (m/s, scalar or (B,)), history: the images `yield_history_lag_s`
        earlier (same shape; None: none, the head compares the image with itself; ignored by a
        one-image head) -> (yield probability (B,), stop distance (B,): the front bumper's arc
        length (m) from the ego's centre along its route where it would stop). The yield head
        (perception.yield_head; ValueError without one)."""
        x = self._images(images)
        prev = None
        if history is not None and self.yield_history_lag_s is not None:
            xp = self._images(history)
            if xp.shape != x.shape:
                raise ValueError(f"history images are {tuple(xp.shape)}, the images {tuple(x.shape)}")
            prev = self._yield_input(xp)
        return self._yield(self._yield_input(x), command, speed, prev)

    def _obstacle_prob(self, f8: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        if self.obstacle_head is None:
            raise ValueError("this checkpoint has no obstacle head (train one: python -m perception.obstacles)")
        return torch.sigmoid(self.obstacle_head(f8, hw))

    @torch.inference_mode()
    def predict_obstacles(self, images) -> np.ndarray:
        """images: (B, H, W, 3) uint8 RGB (or one (H, W, 3)) -> (B, H, W) float32 probability that
        a pixel shows a vehicle (the obstacle head; ValueError without one)."""
        x = self._images(images)
        return self._obstacle_prob(self._net.encode(x).f8, tuple(x.shape[1:3])).float().numpy()

    @property
    def image_hw(self) -> tuple[int, int] | None:
        return None if self.rig is None else (self.rig.height, self.rig.width)

    # ------------------------------------------------------------------ sampling
    def _images(self, images) -> torch.Tensor:
        x = torch.as_tensor(np.asarray(images)) if not torch.is_tensor(images) else images
        if x.ndim == 3:
            x = x[None]
        if x.ndim != 4 or x.shape[-1] != 3:
            raise ValueError(f"images must be (B, H, W, 3) or (H, W, 3), got {tuple(x.shape)}")
        if x.dtype != torch.uint8:
            raise ValueError(f"images must be uint8 RGB, got dtype {x.dtype}")
        if self.image_hw is not None and tuple(x.shape[1:3]) != self.image_hw:
            raise ValueError(f"images are {tuple(x.shape[1:3])}, the model's rig is {self.image_hw}")
        return x

    def _commands(self, command, B: int) -> torch.Tensor:
        if command is None:
            return torch.full((B,), NULL_COMMAND, dtype=torch.long)
        if isinstance(command, (str, int, np.integer)):
            return torch.full((B,), command_id(command), dtype=torch.long)
        cmds = [NULL_COMMAND if c is None else command_id(c) for c in command]
        if len(cmds) != B:
            raise ValueError(f"got {len(cmds)} commands for {B} images")
        return torch.tensor(cmds, dtype=torch.long)

    @torch.inference_mode()
    def predict(self, images, command=None, k: int | None = None, sampler: str | None = None,
                steps: int | None = None, obstacle_masks=None, templates=None, seed: int = 0,
                return_trajectory: bool = False, return_obstacles: bool = False,
                timesteps: list[int] | None = None, yield_speed=None, yield_history=None):
        """images: (B, H, W, 3) uint8 RGB (or one (H, W, 3)) -> contours (B, K, N, 2) float32 numpy,
        image-normalized coordinates; with return_obstacles, (contours, obstacle probabilities
        (B, H, W) float32), and with return_trajectory the trajectory last. obstacle_masks: (B, H, W)
        bool, or "predicted" (the obstacle head's). timesteps: an explicit DDIM
        schedule (strictly decreasing, e.g. [49, 10, 0]) instead of `steps` / the final timestep
        (DDIM from noise only). yield_speed: the ego's speed (m/s): also return the yield head's
        (probability (B,), stop distance (B,) m, the head's input: the image features, or the
        images for a head on pixels (a tensor to pass as a later call's yield_history)) from the same
        encoder pass (see predict_yield), after the obstacle probabilities; yield_history: the input
        that an earlier call returned for the image `yield_history_lag_s` before (None: none). See
        the module docstring for the options."""
        s = self.sampling
        k = k or s.k
        sampler = sampler or s.sampler
        if timesteps is not None and (sampler != "ddim" or (templates is not None and templates is not False)):
            raise ValueError("timesteps sets a DDIM schedule from noise; not with the DDPM sampler or templates")
        if sampler not in ("ddpm", "ddim"):
            raise ValueError(f"unknown sampler {sampler!r}; expected 'ddpm' or 'ddim'")
        x_img = self._images(images)
        B = x_img.shape[0]
        cmd = self._commands(command, B).repeat_interleave(k)
        g = torch.Generator().manual_seed(int(seed))
        m = self._net
        ctx0 = m.encode(x_img)
        ctx = m.repeat(ctx0, k)
        yld = None
        if yield_speed is not None:
            yin = self._yield_input(x_img, ctx0.f8)
            prev = None
            if yield_history is not None:
                prev = torch.as_tensor(yield_history)
                if prev.shape != yin.shape:
                    raise ValueError(f"yield_history: {tuple(prev.shape)}, this image's {tuple(yin.shape)}")
            # images are kept as a copy: the caller may reuse its image buffer for the next frame
            yld = (*self._yield(yin, command, yield_speed, prev), yin.clone() if self.yield_on_pixels else yin)
        want_pred = isinstance(obstacle_masks, str)
        if want_pred and obstacle_masks != "predicted":
            raise ValueError(f"obstacle_masks must be an array or 'predicted', got {obstacle_masks!r}")
        prob = None
        if want_pred or return_obstacles:
            prob = self._obstacle_prob(ctx0.f8, tuple(x_img.shape[1:3])).float().numpy()
            if want_pred:
                obstacle_masks = prob > self.obstacle_head.config.threshold
        N = m.config.n_points
        sch = self.ddpm if sampler == "ddpm" else self.ddim
        T = sch.num_train_timesteps
        if templates is not None and templates is not False:
            if self.templates is None:
                raise ValueError("this checkpoint has no noise templates")
            t0 = int(s.template_t0) - 1
            if templates is True:  # each sample starts from its own command's template
                if command is None:
                    raise ValueError("templates=True needs a command; pass a list of template commands instead")
                tid = cmd
            else:  # sample j of every image starts from templates[j % len(templates)]
                ids = [command_id(c) for c in templates]
                if not ids:
                    raise ValueError("templates must name at least one command")
                tid = torch.tensor([ids[j % len(ids)] for j in range(k)] * B)
            x0 = m.normalizer.normalize(self.templates[tid].float())
            x = sch.add_noise(x0, torch.randn(x0.shape, generator=g), torch.full((B * k,), t0))
            ts = torch.arange(t0, -1, -1) if sampler == "ddpm" else \
                torch.unique_consecutive(torch.linspace(t0, 0, min(s.steps if steps is None else steps, t0 + 1)).round().long())
        else:
            x = torch.randn((B * k, N, 2), generator=g)
            if sampler == "ddpm":
                ts = torch.arange(T - 1, -1, -1)
            else:
                if timesteps is not None:  # an explicit DDIM schedule instead of steps / final_timestep
                    sch.set_timesteps(timesteps=timesteps)
                else:
                    sch.set_timesteps(steps or s.steps, final_timestep=int(s.final_timestep))
                ts = sch.timesteps
        fields = None
        if obstacle_masks is not None:
            om = np.asarray(obstacle_masks, dtype=bool)
            if om.ndim == 2:
                om = om[None]
            if om.shape[0] != B:
                raise ValueError(f"got {om.shape[0]} obstacle masks for {B} images")
            fields = torch.from_numpy(np.stack([obstacle_fields(o) for o in om])).repeat_interleave(k, 0)
        traj = [x.clone()] if return_trajectory else None
        tl = ts.tolist()
        w_cmd = float(s.command_scale)
        cfg_on = w_cmd != 1.0 and bool((cmd != NULL_COMMAND).any())
        if cfg_on:  # each image's k conditioned samples, then the same k with the null command
            ctx2 = m.repeat(ctx0, 2 * k)
            cmd2 = torch.cat([cmd.view(B, k), torch.full((B, k), NULL_COMMAND, dtype=torch.long)], 1).reshape(-1)
        for i, t in enumerate(tl):
            if cfg_on:
                x2 = torch.cat([x.view(B, k, N, 2)] * 2, 1).reshape(B * 2 * k, N, 2)
                o = m.denoise(x2, torch.full((B * 2 * k,), t, dtype=torch.long), ctx2, cmd2).view(B, 2, k, N, 2)
                out = (o[:, 1] + w_cmd * (o[:, 0] - o[:, 1])).reshape(B * k, N, 2)
            else:
                out = m.denoise(x, torch.full((B * k,), t, dtype=torch.long), ctx, cmd)
            if sampler == "ddpm":
                x = sch.step(out, t, x, generator=g).prev_sample
            else:
                x = sch.step(out, t, x, prev_timestep=tl[i + 1] if i + 1 < len(tl) else -1).prev_sample
            if fields is not None:
                nxt = tl[i + 1] if i + 1 < len(tl) else -1
                w = 1.0 if nxt < 0 else float((1 - sch.alphas_cumprod[nxt]).sqrt())
                x = self._guide(x, fields, w * s.guidance_scale if nxt >= 0 else s.guidance_scale)
            if traj is not None:
                traj.append(x.clone())
        c = m.normalizer.unnormalize(x).reshape(B, k, N, 2).float().numpy()
        out = (c,) + ((prob,) if return_obstacles else ()) + ((yld,) if yld is not None else ())
        if return_trajectory:
            out += ([m.normalizer.unnormalize(t).reshape(B, k, N, 2).numpy() for t in traj],)
        return out if len(out) > 1 else c

    def _guide(self, x: torch.Tensor, fields: torch.Tensor, weight: float) -> torch.Tensor:
        """Push points inside obstacles out along -grad(d) by (d + margin) * weight (pixels)."""
        m = self.model
        H, W = fields.shape[-2:]
        pts = m.normalizer.unnormalize(x)
        f = F.grid_sample(fields, pts.unsqueeze(1).float(), mode="bilinear", padding_mode="zeros",
                          align_corners=False)[:, :, 0].transpose(1, 2)  # (S, N, 3)
        d, gu, gv = f[..., 0], f[..., 1], f[..., 2]
        inside = d > 0.25
        if not bool(inside.any()):
            return x
        gn = torch.sqrt(gu ** 2 + gv ** 2).clamp(min=1e-6)
        step = (d + self.sampling.guidance_margin_px) * weight * inside
        du = -gu / gn * step * (2.0 / W)  # pixels -> image-normalized units
        dv = -gv / gn * step * (2.0 / H)
        pts = pts + torch.stack([du, dv], -1)
        return m.normalizer.normalize(pts)
