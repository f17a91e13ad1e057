"""Train ContourDiff (or a baseline) on a dataset made by `closed_loop.collect`.

    python -m perception.train --data DIR [DIR ...] --out RUN [--method contourdiff|segmentation|mask_diffusion]
                               [--iters N] [--batch B] [--seed S]

RUN/ gets: metrics.csv (validation figures during training), state.safetensors + state.json
(everything needed to resume after a kill; rerun the same command), and checkpoint/ (the EMA
weights + config.json, loadable by perception.policy / perception.evaluate). Writes are atomic.
The split is by episode: every `val_every_nth_episode`-th episode is held out for validation.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from perception.checkpoint import (load_checkpoint, load_tensors, optimizer_from_tensors, optimizer_to_tensors,
                                   save_checkpoint, save_tensors)
from perception.camera import CameraRig
from perception.commands import COMMANDS
from perception.data import CorridorDataset, atomic_write_json, manifest_hash
from perception.diffusion import PREDICTION_TYPES, DDPMScheduler, SchedulerConfig
from perception.manoeuvre import classify_contour
from perception.model import NULL_COMMAND, ContourDiff, ModelConfig
from perception.obstacles import PREFIX as OBSTACLE_HEAD_PREFIX
from perception.templates import TemplateConfig, command_templates
from perception.yield_head import PREFIX as YIELD_HEAD_PREFIX

METHODS = ("contourdiff", "segmentation", "mask_diffusion")
# heads trained on the frozen encoder features: their tensors' prefixes in a checkpoint's extras
# ("obstacle_head.", "yield_head.") and their config.json keys (the same without the dot)
HEAD_PREFIXES = (OBSTACLE_HEAD_PREFIX, YIELD_HEAD_PREFIX)
HEAD_KEYS = tuple(p.rstrip(".") for p in HEAD_PREFIXES)


@dataclass
class TrainConfig:
    method: str = "contourdiff"
    iters: int = 6000
    batch: int = 32  # images per iteration
    samples_per_image: int = 2  # noise draws per image (the encoder runs once per image)
    lr: float = 3e-4
    weight_decay: float = 1e-4
    warmup: int = 300
    ema: float = 0.999
    command_dropout: float = 0.2
    val_every_nth_episode: int = 12
    val_images: int = 96
    val_interval: int = 500
    ckpt_interval: int = 200
    seed: int = 0
    threads: int = 2
    photometric_jitter: float = 0.1
    # the command token of a lane-change episode's frame: "episode" (the episode's command) or
    # "label" (the lane change only where the frame's label corridor is compatible with it, by the
    # one manoeuvre classifier; follow_lane where the label shows no lane change: the ego waiting
    # for a gap, or the change still beyond the label's reach)
    lane_change_tokens: str = "episode"
    # draw training frames so that every command (its training token) is equally likely, whatever its
    # frame count: DAgger-style sets are lopsided (the learned driver stalls on some commands)
    balance_commands: bool = False
    # token tuning: train only these commands' token embeddings (rows of model.cmd), every other
    # weight and buffer frozen (the network in eval mode, so BatchNorm statistics stay), on the frames
    # whose training token is one of them, without command dropout. Needs init_from. The other
    # commands and the unconditioned sampler then sample exactly what init_from samples. "none"
    # (UNCONDITIONED), alone: the unconditioned token, trained on every frame; every command then
    # samples exactly what init_from samples
    tune_commands: tuple[str, ...] = ()
    # noise templates made from the training labels (perception.templates)
    templates: TemplateConfig = field(default_factory=TemplateConfig)
    # start from this checkpoint's weights (a fine-tune: a new run, new optimizer); a "sample" (x0)
    # checkpoint turned into a v-prediction one gets its output head negated (at the noisiest step
    # v = -x0, so the network starts where it was)
    init_from: str | None = None
    # DDIM's last timestep for validation and the checkpoint's default sampler (SamplingConfig)
    final_timestep: int = 0
    model: ModelConfig = field(default_factory=ModelConfig)
    # x0 prediction: measured better than the paper's epsilon for few-step DDIM (README)
    scheduler: SchedulerConfig = field(default_factory=lambda: SchedulerConfig(prediction_type="sample"))

    def to_dict(self) -> dict:
        return asdict(self)


def _as_dirs(data_dirs) -> list[str]:
    dirs = [data_dirs] if isinstance(data_dirs, (str, os.PathLike)) else list(data_dirs)
    if not dirs:
        raise ValueError("no dataset folder given")
    return [str(d) for d in dirs]


def append_metrics_row(path: Path, row: dict) -> None:
    """Append one validation row to a metrics CSV (header written with the first row) and echo it."""
    new = not path.exists()
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)
    tqdm.write(json.dumps(row), file=sys.stderr)


def training_command(command: int, contour: np.ndarray, rig: CameraRig) -> int:
    """TrainConfig.lane_change_tokens == "label": a lane-change episode's frame keeps its lane
    change where its label contour ((N, 2) normalized, rig image) is compatible with it
    (perception.manoeuvre, road family: the change ahead, or under way), else trains follow_lane.
    Other commands are returned unchanged."""
    name = COMMANDS[int(command)]
    if name not in ("change_lane_left", "change_lane_right"):
        return int(command)
    m = classify_contour(contour, rig, "road")
    return int(command) if name in m.compatible else COMMANDS.index("follow_lane")


# the name of the "no command" token (model.NULL_COMMAND) in TrainConfig.tune_commands
UNCONDITIONED = "none"


def tuned_command_ids(cfg: TrainConfig) -> list[int]:
    """TrainConfig.tune_commands as token ids (checked: known commands or UNCONDITIONED, which is
    tuned alone; a ContourDiff fine-tune)."""
    if not cfg.tune_commands:
        return []
    bad = [c for c in cfg.tune_commands if c not in COMMANDS and c != UNCONDITIONED]
    if bad:
        raise ValueError(f"tune_commands: unknown command(s) {', '.join(bad)}; expected some of "
                         f"{', '.join(COMMANDS)}, or {UNCONDITIONED!r} (the unconditioned token) alone")
    if UNCONDITIONED in cfg.tune_commands and len(set(cfg.tune_commands)) > 1:
        raise ValueError(f"tune_commands: {UNCONDITIONED!r} (the unconditioned token, trained on every frame) "
                         f"is tuned alone, not with {', '.join(c for c in cfg.tune_commands if c != UNCONDITIONED)}")
    if cfg.method != "contourdiff" or not cfg.init_from:
        raise ValueError("tune_commands tunes a ContourDiff checkpoint's tokens: needs method contourdiff and init_from")
    return sorted({NULL_COMMAND if c == UNCONDITIONED else COMMANDS.index(c) for c in cfg.tune_commands})


def load_split(data_dirs, cfg: TrainConfig):
    """-> (train arrays, val arrays, dataset meta) over one or several dataset folders (concatenated;
    each folder is split by episode on its own). Arrays: images (F,H,W,3) uint8 tensor, contours
    (F,N,2) normalized, commands (F,), masks/obstacle/road (val only), scenario class per frame."""
    keys = ("image", "contour", "command") + (("mask",) if cfg.method != "contourdiff" else ())
    out = {"train": {k: [] for k in keys},
           "val": {k: [] for k in ("image", "contour", "command", "mask", "road_mask", "obstacle_mask", "scenario")}}
    if cfg.lane_change_tokens not in ("episode", "label"):
        raise ValueError(f"lane_change_tokens must be 'episode' or 'label', got {cfg.lane_change_tokens!r}")
    split = {"episodes": 0, "val_episodes": {}, "relabelled": 0}
    for data_dir in _as_dirs(data_dirs):
        ds = CorridorDataset(data_dir, only_valid=True, cache_episodes=1)
        n_ep = len(ds.files)
        val_eps = {e for e in range(n_ep) if e % cfg.val_every_nth_episode == cfg.val_every_nth_episode - 1}
        if not val_eps and n_ep >= 2:
            val_eps = {n_ep - 1}
        if n_ep < 2:
            val_eps = set()
        rig = CameraRig.from_dict(ds.meta[0]["rig"]) if ds.meta else None
        for i in tqdm(range(len(ds)), desc=f"load {data_dir}", unit="fr", file=sys.stderr, mininterval=2):
            d = ds[i]
            part = "val" if d["episode"] in val_eps else "train"
            if part == "train" and cfg.lane_change_tokens == "label":
                c = training_command(d["command"], d["contour"], rig)
                split["relabelled"] += c != d["command"]
                d = {**d, "command": c}
            for k in out[part]:
                out[part][k].append(d[k])
        split["episodes"] += n_ep
        split["val_episodes"][data_dir] = sorted(val_eps)
    res = {}
    for part, arrs in out.items():
        if not arrs["image"]:
            res[part] = None
            continue
        r = {"image": torch.from_numpy(np.stack(arrs["image"])),
             "contour": torch.from_numpy(np.stack(arrs["contour"])).float(),
             "command": torch.tensor(arrs["command"], dtype=torch.long)}
        if part == "train" and "mask" in arrs:
            r["mask"] = np.stack(arrs["mask"])
        if part == "val":
            for k in ("mask", "road_mask", "obstacle_mask"):
                r[k] = np.stack(arrs[k])
            r["scenario"] = arrs["scenario"]
        res[part] = r
    return res["train"], res["val"], split


def frame_weights(commands: torch.Tensor) -> torch.Tensor:
    """(F,) sampling weights of the training frames, given their command ids (F,) int: each command
    present gets the same total weight, shared equally by its frames (they sum to 1)."""
    commands = torch.as_tensor(commands).long()
    if commands.ndim != 1 or len(commands) == 0:
        raise ValueError(f"commands must be a non-empty (F,) tensor, got shape {tuple(commands.shape)}")
    counts = torch.bincount(commands)
    w = 1.0 / counts[commands].double()
    return w / w.sum()


class EMA:
    """Exponential moving average of a model's state; `keys`: only these entries are averaged (the
    others keep their first value exactly: frozen weights)."""

    def __init__(self, model: torch.nn.Module, decay: float, keys=None):
        self.decay = decay
        self.keys = None if keys is None else set(keys)
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in model.state_dict().items():
            if self.keys is not None and k not in self.keys:
                continue
            if v.dtype.is_floating_point:
                self.shadow[k].mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                self.shadow[k].copy_(v)


def lr_at(step: int, cfg: TrainConfig) -> float:
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    p = (step - cfg.warmup) / max(1, cfg.iters - cfg.warmup)
    return cfg.lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(1.0, p))))


def jitter(images_u8: torch.Tensor, g: torch.Generator, amount: float) -> torch.Tensor:
    x = images_u8.permute(0, 3, 1, 2).float() / 255.0
    if amount > 0:
        B = x.shape[0]
        gain = 1 + amount * (2 * torch.rand((B, 3, 1, 1), generator=g) - 1)
        bias = amount * 0.5 * (2 * torch.rand((B, 1, 1, 1), generator=g) - 1)
        x = (x * gain + bias).clamp(0, 1)
    return x


class _Method:
    """What differs between methods: the network, its loss on a batch and its mask predictor."""

    def __init__(self, cfg: TrainConfig, train_set: dict, rig: CameraRig | None = None):
        self.cfg = cfg
        self.model = self.new_model()
        self.templates, self.templates_info = None, None
        if cfg.method == "contourdiff":
            self.model.normalizer.fit(train_set["contour"])
            self.templates, self.templates_info = command_templates(train_set["contour"], train_set["command"],
                                                                    rig, cfg.templates)
            self.sched = DDPMScheduler(cfg.scheduler)

    def new_model(self) -> torch.nn.Module:
        if self.cfg.method == "contourdiff":
            return ContourDiff(self.cfg.model)
        from perception.baselines import BaselineConfig, MaskDiffusionNet, SegmentationNet
        bc = BaselineConfig()
        return SegmentationNet(bc) if self.cfg.method == "segmentation" else MaskDiffusionNet(bc, self.cfg.scheduler)

    def model_config(self) -> dict:
        if self.cfg.method == "contourdiff":
            return self.cfg.model.to_dict()
        return self.model.config.to_dict()

    def loss(self, train_set: dict, idx: torch.Tensor, g: torch.Generator) -> torch.Tensor:
        cfg, model = self.cfg, self.model
        imgs = jitter(train_set["image"][idx], g, cfg.photometric_jitter)
        if cfg.method == "segmentation":
            return model.loss(imgs, train_set["lowres"][idx])
        if cfg.method == "mask_diffusion":
            return model.loss(imgs, train_set["lowres"][idx], cfg.samples_per_image, g)
        spi = cfg.samples_per_image
        x0 = model.normalizer.normalize(train_set["contour"][idx]).repeat_interleave(spi, 0)
        cmd = train_set["command"][idx].repeat_interleave(spi, 0)
        # token tuning has no dropout, except that the unconditioned token's takes every frame
        p_drop = 1.0 if UNCONDITIONED in cfg.tune_commands else 0.0 if cfg.tune_commands else cfg.command_dropout
        drop = torch.rand(cmd.shape, generator=g) < p_drop
        cmd = torch.where(drop, torch.full_like(cmd, NULL_COMMAND), cmd)
        t = torch.randint(0, self.sched.num_train_timesteps, (x0.shape[0],), generator=g)  # the whole range
        noise = torch.randn(x0.shape, generator=g)
        xt = self.sched.add_noise(x0, noise, t)
        ctx = model.repeat(model.encode(imgs), spi)
        return torch.nn.functional.mse_loss(model.denoise(xt, t, ctx, cmd), self.sched.target(x0, noise, t))

    def predict_masks(self, model: torch.nn.Module, images: torch.Tensor, commands, k: int, seed: int,
                      rig_dict: dict) -> np.ndarray:
        """(B, K, H, W) bool predicted masks, rasterised like the labels."""
        H, W = images.shape[1:3]
        if self.cfg.method == "contourdiff":
            from perception.camera import CameraRig
            from perception.metrics import contours_to_masks
            from perception.policy import ContourDiffPolicy, SamplingConfig
            pol = ContourDiffPolicy(model, self.cfg.scheduler, CameraRig.from_dict(rig_dict), self.templates,
                                    SamplingConfig(final_timestep=self.cfg.final_timestep))
            cs = pol.predict(images, command=commands, k=k, seed=seed)
            return np.stack([contours_to_masks(c, H, W) for c in cs])
        from perception.baselines import masks_via_contour
        return masks_via_contour(model.predict_masks(images, k=k, seed=seed))


def validate(method: _Method, model: torch.nn.Module, val: dict, rig_dict: dict) -> dict:
    from perception.metrics import image_metrics

    cfg = method.cfg
    model.eval()
    n = min(cfg.val_images, len(val["image"]))
    idx = np.linspace(0, len(val["image"]) - 1, n).round().astype(int)
    rows = []
    for j in range(0, n, 16):
        b = idx[j:j + 16]
        masks = method.predict_masks(model, val["image"][b], None, 2, j, rig_dict)
        for i, bi in enumerate(b):
            r = image_metrics(masks[i], val["mask"][bi], val["obstacle_mask"][bi], val["road_mask"][bi])
            rows.append((r["iou"], r["obstacle_overlap"], r["offroad_overlap"]))
    a = np.array(rows)
    model.train()
    return {"val_iou": float(a[:, 0].mean()), "val_obstacle_overlap": float(a[:, 1].mean()),
            "val_offroad_overlap": float(a[:, 2].mean())}


def _model_dict(d: dict) -> dict:
    """A saved ContourDiff model config as JSON, with the defaults of fields added since it was saved."""
    return json.loads(json.dumps(ModelConfig.from_dict(d).to_dict()))


def init_weights(model: torch.nn.Module, cfg: TrainConfig) -> None:
    """Load cfg.init_from's weights into `model` (same architecture; strict), converting the output
    head from x0 to v prediction where the two checkpoints differ that way. A ContourDiff run may
    add point strides (`ModelConfig.point_strides`) to the checkpoint's: the new projections keep
    their zero initialisation, so the run starts with the checkpoint's outputs."""
    weights, config, _ = load_checkpoint(cfg.init_from)
    if config.get("method", "contourdiff") != cfg.method:
        raise ValueError(f"{cfg.init_from} holds a {config.get('method')!r} model, not {cfg.method}")
    mine = json.loads(json.dumps(model.config.to_dict()))
    theirs = config.get("model")
    extended = False
    if cfg.method == "contourdiff" and theirs is not None:
        theirs = _model_dict(theirs)
        ps_mine, ps_theirs = tuple(mine.pop("point_strides")), tuple(theirs.pop("point_strides"))
        if ps_mine != ps_theirs:
            if not set(ps_theirs) < set(ps_mine) or ps_mine[:len(ps_theirs)] != ps_theirs:
                raise ValueError(f"{cfg.init_from} samples point strides {list(ps_theirs)}; this run's "
                                 f"{list(ps_mine)} may only append strides to them")
            extended = True
    if theirs != mine:
        raise ValueError(f"{cfg.init_from} has another model configuration than this run")
    src = config.get("scheduler", {}).get("prediction_type")
    dst = cfg.scheduler.prediction_type
    if src != dst:
        if (src, dst) != ("sample", "v_prediction"):
            raise ValueError(f"cannot start a {dst} run from a {src} checkpoint")
        weights = dict(weights)
        for k in ("head.weight", "head.bias"):
            weights[k] = -weights[k]
    if extended:
        have = model.state_dict()
        n_old = len(ps_theirs) - 1  # their fine strides (all but 8) keep their indices
        new = {k for k in have if k.startswith("point_feat_fine.") and int(k.split(".")[1]) >= n_old}
        missing = set(have) - set(weights)
        if missing != new or set(weights) - set(have):
            raise ValueError(f"{cfg.init_from}: unexpected weights for a point-stride extension "
                             f"(missing {sorted(missing - new)}, extra {sorted(set(weights) - set(have))})")
        weights = {**{k: have[k] for k in new}, **weights}
    model.load_state_dict(weights)


def train(data_dir, run_dir: str, cfg: TrainConfig, progress: bool = True, stop_at: int | None = None) -> Path:
    """Train (or resume) into run_dir on one dataset folder or a list of them; returns the checkpoint
    folder. `stop_at` ends this run early at that step, as a kill right after a checkpoint would
    (tests, time-boxed runs). A resumed run may be given more data (only --iters and the data may
    change on resume)."""
    if cfg.method not in METHODS:
        raise ValueError(f"unknown method {cfg.method!r}; expected one of {', '.join(METHODS)}")
    torch.set_num_threads(cfg.threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    state_json = run / "state.json"
    data_dirs = _as_dirs(data_dir)
    train_set, val_set, split = load_split(data_dirs, cfg)
    if train_set is None:
        raise ValueError(f"{', '.join(data_dirs)}: no valid frames to train on")
    if cfg.method != "contourdiff":
        from perception.baselines import lowres_target
        train_set["lowres"] = torch.from_numpy(lowres_target(train_set.pop("mask")))
    first_ep = CorridorDataset(data_dirs[0], episodes=[0]).meta[0]
    rig_dict = first_ep["rig"]
    for other in data_dirs[1:]:
        if CorridorDataset(other, episodes=[0]).meta[0]["rig"] != rig_dict:
            raise ValueError(f"{other} was recorded with another camera rig than {data_dirs[0]}")

    tune = tuned_command_ids(cfg)
    torch.manual_seed(cfg.seed)
    method = _Method(cfg, train_set, CameraRig.from_dict(rig_dict))
    model = method.model
    if cfg.init_from and not state_json.exists():
        init_weights(model, cfg)
    params = list(model.parameters())
    if tune:
        model.requires_grad_(False)
        model.cmd.weight.requires_grad_(True)
        params = [model.cmd.weight]
        keep_rows = torch.ones(model.cmd.weight.shape[0], dtype=torch.bool)
        keep_rows[tune] = False
        cmd_ref = model.cmd.weight.detach().clone()  # the frozen rows are those of init_from (or of the resumed run: the same)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = EMA(model, cfg.ema, keys=("cmd.weight",) if tune else None)
    g = torch.Generator().manual_seed(cfg.seed)
    step, elapsed = 0, 0.0
    if state_json.exists():
        meta = json.loads(state_json.read_text())
        # may change on resume (as may the data): a fine-tune may relabel the lane-change tokens
        free = ("iters", "threads", "lane_change_tokens", "balance_commands")
        same = {k: v for k, v in meta["config"].items() if k not in free}
        for k, v in (("tune_commands", []), ("templates", TemplateConfig().to_dict())):
            same.setdefault(k, v)  # a run saved before the field existed: its default
        if isinstance(same.get("model"), dict):  # a run saved before a model field existed: its default
            same["model"] = _model_dict(same["model"])
        if same != {k: v for k, v in json.loads(json.dumps(cfg.to_dict())).items() if k not in free}:
            raise ValueError(f"{run} holds a run with another configuration (only --iters, --threads, "
                             f"--lane-change-tokens, --balance-commands and the data may change on resume); use another --out")
        t = load_tensors(run / "state.safetensors")
        model.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
        ema.shadow = {k[4:]: v for k, v in t.items() if k.startswith("ema.")}
        optimizer_from_tensors(opt, t, meta["optimizer"])
        g.set_state(t["rng.generator"])
        torch.set_rng_state(t["rng.torch"])
        step, elapsed = int(meta["step"]), float(meta.get("elapsed_s", 0.0))
        print(f"resumed {run} at step {step}", file=sys.stderr)

    config_json = {
        "method": cfg.method, "model": method.model_config(), "scheduler": cfg.scheduler.to_dict(),
        **({"sampling": {"final_timestep": cfg.final_timestep}} if cfg.final_timestep else {}),
        "train": cfg.to_dict(), "rig": rig_dict, "label": first_ep.get("label"),
        "image_normalisation": {"mean": list(cfg.model.image_mean), "std": list(cfg.model.image_std),
                                "input": "RGB uint8 / 255"},
        **({"templates": {"config": cfg.templates.to_dict(), "commands": method.templates_info}}
           if method.templates_info is not None else {}),
        "data": {"dirs": data_dirs,
                 "manifest_sha256": {d: manifest_hash(d) if (Path(d) / "manifest.json").exists() else None
                                     for d in data_dirs},
                 "frames_train": int(len(train_set["image"])),
                 "frames_val": 0 if val_set is None else int(len(val_set["image"])), **split},
    }

    def save_state():
        ot, om = optimizer_to_tensors(opt)
        tensors = {**{f"model.{k}": v for k, v in model.state_dict().items()},
                   **{f"ema.{k}": v for k, v in ema.shadow.items()}, **ot,
                   "rng.generator": g.get_state(), "rng.torch": torch.get_rng_state()}
        save_tensors(run / "state.safetensors", tensors)
        atomic_write_json(state_json, {"step": step, "config": cfg.to_dict(), "optimizer": om,
                                       "elapsed_s": elapsed})

    heads_extra, heads_cfg = {}, {}
    if tune:  # the encoder is frozen: init_from's heads on its features still fit, so they travel along
        _, src_cfg, src_extra = load_checkpoint(cfg.init_from)
        heads_extra = {k: v for k, v in src_extra.items() if k.startswith(HEAD_PREFIXES)}
        heads_cfg = {k: src_cfg[k] for k in HEAD_KEYS if k in src_cfg}
        # and what made init_from (its own training record), so the checkpoint's history stays readable
        heads_cfg["init_from_record"] = {k: src_cfg[k] for k in ("step", "train", "data", "train_elapsed_s",
                                                                  "init_from_record") if k in src_cfg}

    def save_ema_checkpoint(extra_cfg: dict):
        extra = {"templates": method.templates} if method.templates is not None else {}
        save_checkpoint(run / "checkpoint", ema.shadow, {**config_json, **heads_cfg, **extra_cfg},
                        extra={**extra, **heads_extra})

    metrics_csv = run / "metrics.csv"
    F_train = len(train_set["image"])
    bar = tqdm(total=cfg.iters, initial=step, desc=f"train {cfg.method}", unit="it", disable=not progress,
               file=sys.stderr)
    model.train()
    t_last = time.time()
    end = cfg.iters if stop_at is None else min(cfg.iters, stop_at)
    weights = frame_weights(train_set["command"]) if cfg.balance_commands else None
    if tune:  # only the tuned tokens' frames (balanced between them when asked, else uniform)
        on = torch.isin(torch.as_tensor(train_set["command"]).long(), torch.tensor(tune))
        if UNCONDITIONED in cfg.tune_commands:  # every frame trains the unconditioned token
            on = torch.ones_like(on)
        if not bool(on.any()):
            raise ValueError(f"no training frame has the token of {', '.join(cfg.tune_commands)}")
        weights = (weights if weights is not None else torch.ones(len(on), dtype=torch.float64)) * on
        model.eval()  # frozen BatchNorm statistics
    while step < end:
        if weights is None:
            idx = torch.randint(0, F_train, (cfg.batch,), generator=g)
        else:
            idx = torch.multinomial(weights, cfg.batch, replacement=True, generator=g)
        for pg in opt.param_groups:
            pg["lr"] = lr_at(step, cfg)
        loss = method.loss(train_set, idx, g)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if tune:
            with torch.no_grad():
                model.cmd.weight[keep_rows] = cmd_ref[keep_rows]
        ema.update(model, step)
        if tune:
            ema.shadow["cmd.weight"][keep_rows] = cmd_ref[keep_rows]
        step += 1
        now = time.time()
        elapsed += now - t_last
        t_last = now
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.4f}")
        row = None
        if val_set is not None and (step % cfg.val_interval == 0 or step == cfg.iters):
            ema_model = method.new_model()
            ema_model.load_state_dict(ema.shadow)
            row = {"step": step, "loss": float(loss.item()), "elapsed_s": round(elapsed, 1),
                   **validate(method, ema_model, val_set, rig_dict)}
            append_metrics_row(metrics_csv, row)
        if step % cfg.ckpt_interval == 0 or step == end or row is not None:
            save_state()
            save_ema_checkpoint({"step": step, "train_elapsed_s": round(elapsed, 1),
                                 **({"last_val": row} if row else {})})
        t_last = time.time()
    bar.close()
    return run / "checkpoint"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perception.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, nargs="+", help="one or more dataset folders (concatenated)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--method", default="contourdiff", choices=METHODS)
    ap.add_argument("--iters", type=int, default=TrainConfig.iters)
    ap.add_argument("--batch", type=int, default=TrainConfig.batch)
    ap.add_argument("--lr", type=float, default=TrainConfig.lr)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-interval", type=int, default=TrainConfig.val_interval)
    ap.add_argument("--threads", type=int, default=TrainConfig.threads,
                    help="torch threads (2 on this machine; 1 each for two runs side by side)")
    ap.add_argument("--prediction-type", choices=PREDICTION_TYPES, default="sample",
                    help="what the denoiser predicts: the noise (the paper), x0 or v")
    ap.add_argument("--init-from", default=None, help="start from this checkpoint folder's weights (a fine-tune)")
    ap.add_argument("--final-timestep", type=int, default=0,
                    help="DDIM's last timestep for validation and the checkpoint's sampler (v-prediction: > 0)")
    ap.add_argument("--point-strides", type=int, nargs="+", default=list(ModelConfig.point_strides),
                    help="ContourDiff: the feature maps each contour point samples (8, optionally 4 and 2; "
                         "--init-from may append strides to its checkpoint's)")
    ap.add_argument("--lane-change-tokens", choices=("episode", "label"), default=TrainConfig.lane_change_tokens,
                    help="command token of lane-change episodes' frames: the episode's, or the lane change "
                         "only where the label shows it (else follow_lane)")
    ap.add_argument("--balance-commands", action="store_true",
                    help="draw frames so that every command is equally likely (may change on resume)")
    ap.add_argument("--tune-commands", nargs="+", default=[], metavar="COMMAND",
                    help="train only these commands' token embeddings (all else frozen; needs --init-from); "
                         f"{UNCONDITIONED!r} alone: the unconditioned token, on every frame")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        model_cfg = ModelConfig(point_strides=tuple(args.point_strides))
    except ValueError as e:
        ap.error(str(e))
    cfg = TrainConfig(balance_commands=args.balance_commands, method=args.method, iters=args.iters, batch=args.batch, lr=args.lr, seed=args.seed,
                      val_interval=args.val_interval, threads=args.threads,
                      lane_change_tokens=args.lane_change_tokens, init_from=args.init_from,
                      tune_commands=tuple(args.tune_commands),
                      final_timestep=args.final_timestep,
                      model=model_cfg,
                      scheduler=SchedulerConfig(prediction_type=args.prediction_type))
    try:
        ck = train(args.data, args.out, cfg, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as e:
        print(f"train: error: {e}", file=sys.stderr)
        return 2
    print(f"checkpoint: {ck}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
