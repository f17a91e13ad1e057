"""An obstacle head on ContourDiff's image features: the image -> a per-pixel vehicle probability.

Obstacle guidance (paper §IV-B, `ContourDiffPolicy.predict(obstacle_masks=...)`) and the planner's
obstacle stop line need an obstacle mask, and at deployment nothing but the image gives one. The
head predicts it from the stride-8 feature map the contour denoiser already computes (`encode`,
once per image), so it costs one small convolution stack per image and no second encoder:

    f8 (B, C8, H/8, W/8) -> conv3x3 -> ReLU -> conv3x3 -> ReLU -> conv1x1 -> logits (B, 1, H/8, W/8)
    -> bilinear upsampling (align_corners=False, DESIGN.md's convention) -> (B, H, W) logits.

It is trained with the ContourDiff weights frozen (`python -m perception.obstacles`), so a
checkpoint with a head samples exactly the corridors it sampled without one. Targets are the
datasets' own `obstacle_mask` (the rig image's vehicle pixels), area-averaged to the loss
resolution (`target_stride`); the loss is binary cross-entropy plus a soft Dice term (vehicles
cover a few per cent of the pixels). The head is stored in the ContourDiff checkpoint folder as
extra tensors `obstacle_head.*` with its config and validation figures under
config.json["obstacle_head"]; `ContourDiffPolicy.from_checkpoint` loads it when present.

    python -m perception.obstacles --checkpoint CKPT --data DIR [DIR ...] --out RUN [--iters N]

RUN/ gets metrics.csv (validation figures during training), state.safetensors + state.json
(resume after a kill: rerun the same command) and checkpoint/ (CKPT's files plus the head).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

PREFIX = "obstacle_head."


@dataclass(frozen=True)
class ObstacleHeadConfig:
    hidden: int = 48  # channels of the two 3x3 convolutions
    threshold: float = 0.5  # probability above which a pixel is an obstacle (`ContourDiffPolicy`)

    def to_dict(self) -> dict:
        return asdict(self)


class ObstacleHead(nn.Module):
    """Stride-8 features (B, C8, h, w) -> obstacle logits (B, H, W) at the image size `hw`."""

    def __init__(self, in_channels: int, config: ObstacleHeadConfig = ObstacleHeadConfig()):
        super().__init__()
        self.config = config
        h = config.hidden
        self.net = nn.Sequential(nn.Conv2d(in_channels, h, 3, padding=1), nn.ReLU(inplace=True),
                                 nn.Conv2d(h, h, 3, padding=1), nn.ReLU(inplace=True), nn.Conv2d(h, 1, 1))

    def forward(self, f8: torch.Tensor, hw: tuple[int, int]) -> torch.Tensor:
        z = self.net(f8)
        return F.interpolate(z, size=tuple(int(x) for x in hw), mode="bilinear", align_corners=False)[:, 0]


def head_from_tensors(extra: dict[str, torch.Tensor], config: dict, in_channels: int) -> ObstacleHead | None:
    """The head stored in a checkpoint (extra tensors `obstacle_head.*`, config["obstacle_head"]),
    or None when the checkpoint has none."""
    if "obstacle_head" not in config:
        return None
    cfg = ObstacleHeadConfig(**config["obstacle_head"]["config"])
    head = ObstacleHead(in_channels, cfg)
    sd = {k[len(PREFIX):]: v for k, v in extra.items() if k.startswith(PREFIX)}
    if not sd:
        raise ValueError("config.json names an obstacle head but the weights file has no obstacle_head.* tensors")
    head.load_state_dict(sd)
    return head.eval()


def mask_counts(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(tp, fp, fn) pixel counts (3,) of a predicted bool mask against a target of the same shape."""
    p, t = np.asarray(pred, dtype=bool), np.asarray(target, dtype=bool)
    if p.shape != t.shape:
        raise ValueError(f"prediction {p.shape} and target {t.shape} differ in shape")
    return np.array([(p & t).sum(), (p & ~t).sum(), (~p & t).sum()], np.float64)


def scores_from_counts(counts) -> dict:
    """(tp, fp, fn) -> {iou, precision, recall} (NaN where undefined)."""
    tp, fp, fn = (float(x) for x in counts)
    nan = float("nan")
    return {"iou": tp / (tp + fp + fn) if tp + fp + fn else nan, "precision": tp / (tp + fp) if tp + fp else nan,
            "recall": tp / (tp + fn) if tp + fn else nan}


def mask_scores(prob: np.ndarray, target: np.ndarray, threshold: float = 0.5) -> dict:
    """Pixel counts over a batch: prob (B, H, W) float in [0, 1], target (B, H, W) bool ->
    {iou, precision, recall} of `prob > threshold` (pooled over all pixels; NaN without positives)."""
    return scores_from_counts(mask_counts(np.asarray(prob) > threshold, target))


# ---------------------------------------------------------------------------------------------- training
@dataclass(frozen=True)
class ObstacleTrainConfig:
    iters: int = 3000
    batch: int = 64
    lr: float = 1e-3
    weight_decay: float = 1e-4
    dice_weight: float = 1.0
    target_stride: int = 2  # loss resolution: the image area-averaged by this factor
    # perception.train's split: episode e is validation when e % n == n - 1 (the last one when no e is)
    val_every_nth_episode: int = 12
    val_interval: int = 500
    ckpt_interval: int = 500
    frame_stride: int = 1  # use every n-th frame of each episode
    encode_batch: int = 64
    seed: int = 0
    threads: int = 2
    head: ObstacleHeadConfig = field(default_factory=ObstacleHeadConfig)

    def to_dict(self) -> dict:
        return asdict(self)


def _frames(data_dirs, cfg: ObstacleTrainConfig):
    """Yield (split, images (T, H, W, 3) uint8, obstacle masks (T, H, W) bool) per episode."""
    from perception.data import EPISODE_GLOB, validation_episodes

    for d in data_dirs:
        files = sorted(Path(d).glob(EPISODE_GLOB))
        if not files:
            raise FileNotFoundError(f"no episode files in {d}")
        val = validation_episodes(len(files), cfg.val_every_nth_episode)
        for e, f in enumerate(files):
            with np.load(f, allow_pickle=False) as z:
                img, om = z["image"][::cfg.frame_stride], z["obstacle_mask"][::cfg.frame_stride]
            yield ("val" if e in val else "train"), img, om


@torch.inference_mode()
def precompute(policy, data_dirs, cfg: ObstacleTrainConfig, progress: bool = True) -> dict:
    """Frozen stride-8 features (float16) and targets of every frame, split by episode.
    -> {"train"/"val": {"f8": (F, C, h, w), "target": (F, H/s, W/s) float16 area fractions,
    "mask": (F, H, W) bool (val only)}}."""
    net = policy._net
    s = cfg.target_stride
    out = {p: {"f8": [], "target": [], "mask": []} for p in ("train", "val")}
    bar = tqdm(desc="features", unit="fr", disable=not progress, file=sys.stderr, mininterval=2)
    for part, img, om in _frames(data_dirs, cfg):
        for i in range(0, len(img), cfg.encode_batch):
            x = torch.from_numpy(np.ascontiguousarray(img[i:i + cfg.encode_batch]))
            out[part]["f8"].append(net.encode(x).f8.half())
            m = om[i:i + cfg.encode_batch]
            H, W = m.shape[1:]
            tgt = np.stack([cv2.resize(mm.astype(np.float32), (W // s, H // s), interpolation=cv2.INTER_AREA)
                            for mm in m])
            out[part]["target"].append(torch.from_numpy(tgt).half())
            if part == "val":
                out[part]["mask"].append(m)
            bar.update(len(m))
    bar.close()
    res = {}
    for p, d in out.items():
        if not d["f8"]:
            raise ValueError(f"no {p} frames (need at least {cfg.val_every_nth_episode} episodes for a validation split)")
        res[p] = {"f8": torch.cat(d["f8"]), "target": torch.cat(d["target"])}
        if p == "val":
            res[p]["mask"] = np.concatenate(d["mask"])
    return res


def loss_fn(logits: torch.Tensor, target: torch.Tensor, dice_weight: float) -> torch.Tensor:
    """logits, target (B, h, w) (target: obstacle area fraction in [0, 1]) -> BCE + w * soft Dice."""
    bce = F.binary_cross_entropy_with_logits(logits, target)
    p = torch.sigmoid(logits)
    inter = (p * target).sum()
    dice = 1 - (2 * inter + 1.0) / (p.sum() + target.sum() + 1.0)
    return bce + dice_weight * dice


@torch.inference_mode()
def validate(head: ObstacleHead, val: dict, threshold: float, hw: tuple[int, int], batch: int = 64) -> dict:
    probs = []
    for i in range(0, len(val["f8"]), batch):
        probs.append(torch.sigmoid(head(val["f8"][i:i + batch].float(), hw)).numpy())
    return mask_scores(np.concatenate(probs), val["mask"], threshold)


def train_obstacle_head(checkpoint: str | None, data_dirs, out: str, cfg: ObstacleTrainConfig = ObstacleTrainConfig(),
                        progress: bool = True, stop_at: int | None = None) -> dict | None:
    """Train the head on the frozen features of `checkpoint` (None: the shipped one); write
    out/checkpoint (the checkpoint's files plus the head) and return its config["obstacle_head"].
    Resumes from out/state.* when present. stop_at: stop after that step with the state saved and
    no checkpoint written, returning None (what a kill leaves; tests)."""
    from perception.checkpoint import load_tensors, save_checkpoint_with_head, save_tensors
    from perception.data import atomic_write_json
    from perception.policy import DEFAULT_CHECKPOINT, ContourDiffPolicy
    from perception.train import append_metrics_row

    torch.set_num_threads(cfg.threads)
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    src = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    dirs = [str(d) for d in ([data_dirs] if isinstance(data_dirs, (str, Path)) else data_dirs)]
    run_cfg = {"checkpoint": str(src), "data": dirs, "train": cfg.to_dict()}
    state_json = run / "state.json"
    if state_json.exists():
        old = json.loads(state_json.read_text())
        if old["run"] != run_cfg:
            raise ValueError(f"{run} holds a run with another configuration; use another --out")
    policy = ContourDiffPolicy.from_checkpoint(src)
    torch.manual_seed(cfg.seed)
    head = ObstacleHead(policy.model.encoder.out_channels[0], cfg.head)
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.iters, pct_start=0.1)
    g = torch.Generator().manual_seed(cfg.seed)
    step = 0
    if state_json.exists():
        from perception.checkpoint import optimizer_from_tensors

        st = json.loads(state_json.read_text())
        t = load_tensors(run / "state.safetensors")
        head.load_state_dict({k[len(PREFIX):]: v for k, v in t.items() if k.startswith(PREFIX)})
        optimizer_from_tensors(opt, t, st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        g.set_state(t["rng.generator"])
        step = int(st["step"])
    data = precompute(policy, dirs, cfg, progress)
    H, W = policy.image_hw
    tr = data["train"]
    n = len(tr["f8"])

    def save_state():
        from perception.checkpoint import optimizer_to_tensors

        ot, ometa = optimizer_to_tensors(opt)
        tensors = {**{PREFIX + k: v for k, v in head.state_dict().items()}, **ot, "rng.generator": g.get_state()}
        save_tensors(run / "state.safetensors", tensors)
        atomic_write_json(state_json, {"run": run_cfg, "step": step, "optimizer": ometa,
                                       "scheduler": sched.state_dict()})

    metrics_csv = run / "metrics.csv"
    t0 = time.time()
    last = {}
    bar = tqdm(total=cfg.iters, initial=step, desc="train obstacle head", unit="it", disable=not progress,
               file=sys.stderr, mininterval=2)
    head.train()
    while step < cfg.iters:
        idx = torch.randint(0, n, (cfg.batch,), generator=g)
        f8, tgt = tr["f8"][idx].float(), tr["target"][idx].float()
        flip = torch.rand(cfg.batch, generator=g) < 0.5  # a mirrored road is still a road
        f8 = torch.where(flip[:, None, None, None], f8.flip(-1), f8)
        tgt = torch.where(flip[:, None, None], tgt.flip(-1), tgt)
        loss = loss_fn(head(f8, tgt.shape[-2:]), tgt, cfg.dice_weight)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        if step % cfg.val_interval == 0 or step == cfg.iters:
            head.eval()
            last = {"step": step, "loss": float(loss.detach()), **validate(head, data["val"], cfg.head.threshold, (H, W)),
                    "elapsed_s": round(time.time() - t0, 1)}
            head.train()
            append_metrics_row(metrics_csv, last)
        if step % cfg.ckpt_interval == 0 or step == cfg.iters or step == stop_at:
            save_state()
        if step == stop_at:
            bar.close()
            return None
    bar.close()
    head.eval()
    record = {"config": cfg.head.to_dict(), "train": cfg.to_dict(), "data": dirs, "frames_train": int(n),
              "frames_val": int(len(data["val"]["f8"])), "val": last, "source_checkpoint": str(src)}
    save_checkpoint_with_head(src, run / "checkpoint", PREFIX, "obstacle_head", head.state_dict(), record)
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="train the obstacle head on a frozen ContourDiff checkpoint")
    ap.add_argument("--checkpoint", default=None, help="ContourDiff checkpoint folder (default: the shipped one)")
    ap.add_argument("--data", nargs="+", required=True, help="dataset folder(s) made by collect / dagger")
    ap.add_argument("--out", required=True, help="run folder (metrics.csv, state, checkpoint/)")
    ap.add_argument("--iters", type=int, default=ObstacleTrainConfig.iters)
    ap.add_argument("--batch", type=int, default=ObstacleTrainConfig.batch)
    ap.add_argument("--lr", type=float, default=ObstacleTrainConfig.lr)
    ap.add_argument("--frame-stride", type=int, default=ObstacleTrainConfig.frame_stride)
    ap.add_argument("--seed", type=int, default=ObstacleTrainConfig.seed)
    ap.add_argument("--threads", type=int, default=ObstacleTrainConfig.threads)
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    cfg = ObstacleTrainConfig(iters=a.iters, batch=a.batch, lr=a.lr, frame_stride=a.frame_stride, seed=a.seed,
                              threads=a.threads)
    res = train_obstacle_head(a.checkpoint, a.data, a.out, cfg, progress=not a.no_progress)
    print(json.dumps(res["val"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
