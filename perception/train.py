"""Train ContourDiff (or a baseline) on a dataset made by `closed_loop.collect`.

    python -m perception.train --data DIR --out RUN [--method contourdiff|segmentation|mask_diffusion]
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

from perception.checkpoint import (load_tensors, optimizer_from_tensors, optimizer_to_tensors, save_checkpoint,
                                   save_tensors)
from perception.commands import COMMANDS
from perception.data import CorridorDataset, atomic_write_json, manifest_hash
from perception.diffusion import DDPMScheduler, SchedulerConfig
from perception.model import NULL_COMMAND, ContourDiff, ModelConfig

METHODS = ("contourdiff", "segmentation", "mask_diffusion")


@dataclass
class TrainConfig:
    method: str = "contourdiff"
    iters: int = 6000
    batch: int = 32  # images per iteration
    samples_per_image: int = 4  # noise draws per image (the encoder runs once per image)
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
    model: ModelConfig = field(default_factory=ModelConfig)
    scheduler: SchedulerConfig = field(default_factory=SchedulerConfig)

    def to_dict(self) -> dict:
        return asdict(self)


def load_split(data_dir: str, cfg: TrainConfig):
    """-> (train arrays, val arrays, dataset meta). Arrays: images (F,H,W,3) uint8 tensor, contours (F,N,2),
    commands (F,), masks/obstacle/road (val only), scenario class per frame."""
    ds = CorridorDataset(data_dir, only_valid=True, cache_episodes=1)
    n_ep = len(ds.files)
    val_eps = {e for e in range(n_ep) if e % cfg.val_every_nth_episode == cfg.val_every_nth_episode - 1}
    if not val_eps and n_ep >= 2:
        val_eps = {n_ep - 1}
    if n_ep < 2:
        val_eps = set()
    out = {"train": {k: [] for k in ("image", "contour", "command")},
           "val": {k: [] for k in ("image", "contour", "command", "mask", "road_mask", "obstacle_mask", "scenario")}}
    for i in tqdm(range(len(ds)), desc="load", unit="fr", file=sys.stderr, mininterval=2):
        d = ds[i]
        part = "val" if d["episode"] in val_eps else "train"
        for k in out[part]:
            out[part][k].append(d[k])
    res = {}
    for part, arrs in out.items():
        if not arrs["image"]:
            res[part] = None
            continue
        r = {"image": torch.from_numpy(np.stack(arrs["image"])),
             "contour": torch.from_numpy(np.stack(arrs["contour"])).float(),
             "command": torch.tensor(arrs["command"], dtype=torch.long)}
        if part == "val":
            for k in ("mask", "road_mask", "obstacle_mask"):
                r[k] = np.stack(arrs[k])
            r["scenario"] = arrs["scenario"]
        res[part] = r
    return res["train"], res["val"], {"episodes": n_ep, "val_episodes": sorted(val_eps)}


def command_templates(contours: torch.Tensor, commands: torch.Tensor) -> torch.Tensor:
    """(6, N, 2): per command the mean of its training label contours (canonical order makes the
    point-wise mean meaningful); the overall mean for a command without frames."""
    overall = contours.mean(0)
    return torch.stack([contours[commands == c].mean(0) if (commands == c).any() else overall
                        for c in range(len(COMMANDS))])


class EMA:
    def __init__(self, model: torch.nn.Module, decay: float):
        self.decay = decay
        self.shadow = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model: torch.nn.Module, step: int) -> None:
        d = min(self.decay, (1 + step) / (10 + step))
        for k, v in model.state_dict().items():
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


def validate(model: ContourDiff, sched_cfg: SchedulerConfig, val: dict, cfg: TrainConfig, rig_dict: dict,
             templates: torch.Tensor) -> dict:
    from perception.camera import CameraRig
    from perception.metrics import contours_to_masks, image_metrics
    from perception.policy import ContourDiffPolicy

    policy = ContourDiffPolicy(model, sched_cfg, CameraRig.from_dict(rig_dict), templates)
    n = min(cfg.val_images, len(val["image"]))
    idx = np.linspace(0, len(val["image"]) - 1, n).round().astype(int)
    H, W = val["image"].shape[1:3]
    rows = []
    for j in range(0, n, 16):
        b = idx[j:j + 16]
        cs = policy.predict(val["image"][b], command=None, k=2, seed=j)
        cc = policy.predict(val["image"][b], command=val["command"][b].tolist(), k=2, seed=j)
        for i, bi in enumerate(b):
            r = image_metrics(contours_to_masks(cs[i], H, W), val["mask"][bi], val["obstacle_mask"][bi],
                              val["road_mask"][bi])
            rc = image_metrics(contours_to_masks(cc[i], H, W), val["mask"][bi], val["obstacle_mask"][bi],
                               val["road_mask"][bi])
            rows.append((r["iou"], r["obstacle_overlap"], r["offroad_overlap"], rc["iou"]))
    a = np.array(rows)
    model.train()
    return {"val_iou": float(a[:, 0].mean()), "val_obstacle_overlap": float(a[:, 1].mean()),
            "val_offroad_overlap": float(a[:, 2].mean()), "val_iou_cmd": float(a[:, 3].mean())}


def train(data_dir: str, run_dir: str, cfg: TrainConfig, progress: bool = True) -> Path:
    if cfg.method != "contourdiff":
        from perception.baselines import train_baseline
        return train_baseline(data_dir, run_dir, cfg, progress)
    torch.set_num_threads(cfg.threads)
    run = Path(run_dir)
    run.mkdir(parents=True, exist_ok=True)
    state_json = run / "state.json"
    train_set, val_set, split = load_split(data_dir, cfg)
    if train_set is None:
        raise ValueError(f"{data_dir} has no valid frames to train on")
    data_meta = json.loads((Path(data_dir) / "manifest.json").read_text()) if (Path(data_dir) / "manifest.json").exists() else {}
    first_ep = CorridorDataset(data_dir, episodes=[0]).meta[0]
    rig_dict = first_ep["rig"]

    torch.manual_seed(cfg.seed)
    model = ContourDiff(cfg.model)
    model.normalizer.fit(train_set["contour"])
    templates = command_templates(train_set["contour"], train_set["command"])
    sched = DDPMScheduler(cfg.scheduler)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    ema = EMA(model, cfg.ema)
    g = torch.Generator().manual_seed(cfg.seed)
    step = 0
    if state_json.exists():
        meta = json.loads(state_json.read_text())
        same = {k: v for k, v in meta["config"].items() if k != "iters"}
        if same != {k: v for k, v in json.loads(json.dumps(cfg.to_dict())).items() if k != "iters"}:
            raise ValueError(f"{run} holds a run with another configuration (only --iters may change "
                             f"on resume); use another --out")
        t = load_tensors(run / "state.safetensors")
        model.load_state_dict({k[6:]: v for k, v in t.items() if k.startswith("model.")})
        ema.shadow = {k[4:]: v for k, v in t.items() if k.startswith("ema.")}
        optimizer_from_tensors(opt, t, meta["optimizer"])
        g.set_state(t["rng.generator"])
        torch.set_rng_state(t["rng.torch"])
        step = int(meta["step"])
        print(f"resumed {run} at step {step}", file=sys.stderr)

    config_json = {
        "method": "contourdiff", "model": cfg.model.to_dict(), "scheduler": cfg.scheduler.to_dict(),
        "train": cfg.to_dict(), "rig": rig_dict, "label": first_ep.get("label"),
        "image_normalisation": {"mean": list(cfg.model.image_mean), "std": list(cfg.model.image_std),
                                "input": "RGB uint8 / 255"},
        "data": {"dir": str(data_dir), "manifest_sha256": manifest_hash(data_dir) if data_meta else None,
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

    def save_ema_checkpoint(extra_cfg: dict):
        save_checkpoint(run / "checkpoint", ema.shadow, {**config_json, **extra_cfg},
                        extra={"templates": templates})

    metrics_csv = run / "metrics.csv"
    elapsed = json.loads(state_json.read_text()).get("elapsed_s", 0.0) if state_json.exists() else 0.0
    F_train = len(train_set["image"])
    bar = tqdm(total=cfg.iters, initial=step, desc="train", unit="it", disable=not progress, file=sys.stderr)
    model.train()
    t_last = time.time()
    while step < cfg.iters:
        idx = torch.randint(0, F_train, (cfg.batch,), generator=g)
        imgs = jitter(train_set["image"][idx], g, cfg.photometric_jitter)
        x0 = model.normalizer.normalize(train_set["contour"][idx]).repeat_interleave(cfg.samples_per_image, 0)
        cmd = train_set["command"][idx].repeat_interleave(cfg.samples_per_image, 0)
        drop = torch.rand(cmd.shape, generator=g) < cfg.command_dropout
        cmd = torch.where(drop, torch.full_like(cmd, NULL_COMMAND), cmd)
        t = torch.randint(0, sched.num_train_timesteps, (x0.shape[0],), generator=g)  # the whole range
        noise = torch.randn(x0.shape, generator=g)
        xt = sched.add_noise(x0, noise, t)
        for pg in opt.param_groups:
            pg["lr"] = lr_at(step, cfg)
        ctx = model.encode(imgs)
        ctx = model.select(ctx, torch.arange(cfg.batch).repeat_interleave(cfg.samples_per_image))
        out = model.denoise(xt, t, ctx, cmd)
        loss = torch.nn.functional.mse_loss(out, sched.target(x0, noise))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        ema.update(model, step)
        step += 1
        now = time.time()
        elapsed += now - t_last
        t_last = now
        bar.update(1)
        bar.set_postfix(loss=f"{loss.item():.4f}")
        row = None
        if val_set is not None and (step % cfg.val_interval == 0 or step == cfg.iters):
            ema_model = ContourDiff(cfg.model)
            ema_model.load_state_dict(ema.shadow)
            row = {"step": step, "loss": float(loss.item()), "elapsed_s": round(elapsed, 1),
                   **validate(ema_model, cfg.scheduler, val_set, cfg, rig_dict, templates)}
            new = not metrics_csv.exists()
            with open(metrics_csv, "a", newline="") as f:
                w = csv.DictWriter(f, fieldnames=list(row))
                if new:
                    w.writeheader()
                w.writerow(row)
            tqdm.write(json.dumps(row), file=sys.stderr)
        if step % cfg.ckpt_interval == 0 or step == cfg.iters or row is not None:
            save_state()
            save_ema_checkpoint({"step": step, "train_elapsed_s": round(elapsed, 1),
                                 **({"last_val": row} if row else {})})
        t_last = time.time()
    bar.close()
    return run / "checkpoint"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perception.train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--method", default="contourdiff", choices=METHODS)
    ap.add_argument("--iters", type=int, default=TrainConfig.iters)
    ap.add_argument("--batch", type=int, default=TrainConfig.batch)
    ap.add_argument("--lr", type=float, default=TrainConfig.lr)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--val-interval", type=int, default=TrainConfig.val_interval)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    cfg = TrainConfig(method=args.method, iters=args.iters, batch=args.batch, lr=args.lr, seed=args.seed,
                      val_interval=args.val_interval)
    try:
        ck = train(args.data, args.out, cfg, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as e:
        print(f"train: error: {e}", file=sys.stderr)
        return 2
    print(f"checkpoint: {ck}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
