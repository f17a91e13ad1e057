"""A yield head on ContourDiff's image features: at a junction, should the ego wait, and where?

The corridor samples show where the ego may drive now; they do not show that a car approaching
the junction will be in the crossing when the ego gets there. One image holds no speeds, but the
positions of the other cars around the junction, the command and the ego's own speed say much of
it. This head learns the decision of a gap check that sees everything (the training data's
`yield_stop_m`, written by the driving-log tools: the stop line of a privileged gap check, NaN
when it lets the ego go) from the stride-8 feature map the contour denoiser already computes
(`encode`, once per image):

    f8 (B, C8, h, w) -> conv1x1 -> ReLU -> conv3x3 stride 2 -> ReLU -> flatten (the layout matters:
    where a car is decides) ++ one-hot command ++ speed / speed_scale -> MLP -> (yield logit,
    stop distance)

With `history_lag_s` set (`--history`), the head also sees how the scene moved: its input is
[f8, f8 - f8_prev], where f8_prev are the features of the image `history_lag_s` earlier (the
data's `prev_image`, written by `collect` / `dagger --history-lag STEPS`; at run time the planner
keeps the features of its earlier calls). Without an earlier image (an episode's first call)
f8_prev = f8, as in the data, whose first frames' earlier image is the episode's first.

With `input="pixels"` (`--input pixels`, session 22) the head reads the image instead of the
features, through a CNN of its own (four stride-2 convolutions with batch norm, a 1 x 1 to
`channels`, flattened into the same MLP; with history its input is [image, image - earlier image]):
a car 40 m down the crossing road is a few pixels, under one stride-8 cell. It takes 2.5 ms per call
on one core (5.4 ms with history; the head on features 0.7 ms) and is trained the same way (the
images are kept in memory as uint8).

The stop distance is the front bumper's arc length (m) from the ego's centre along its route
(the corridor planner's `stop_line_m`). The head is trained with the ContourDiff weights frozen
(`python -m perception.yield_head`), so a checkpoint with a head samples exactly the corridors it
sampled without one; it is stored in the checkpoint folder as extra tensors `yield_head.*` with its
config and validation figures under config.json["yield_head"], and `ContourDiffPolicy` loads it
when present. Only frames of the junction commands in intersection scenes train it.

    python -m perception.yield_head --checkpoint CKPT --data DIR [DIR ...] --out RUN [--iters N]
                                    [--history] [--as-standing-head] ...

A standing head (`--as-standing-head`, session 25): the trained head is stored beside the
checkpoint's own yield head instead of replacing it (extra tensors `yield_head_standing.*`,
config.json["yield_head_standing"], with `below_mps`), and `ContourDiffPolicy` takes the yield
decision from it while the ego is slower than `below_mps` (YieldTrainConfig.standing_mps), from the
main head otherwise; with `blend_below_mps` (`--standing-blend-mps`, session 27), from `below_mps`
up to that speed the probability is the mean of both heads'. Waiting at the line is where one image fails (the cross traffic's motion is
not in it) and where the data's labels were nearly all "wait" until `collect --stop-at-line
--line-hold`; a head with history trained on such data decides the standstill better, while the
main head, trained over several DAgger-style rounds, keeps the moving decisions (closed loop,
session 25).

RUN/ gets metrics.csv (validation figures during training), state.safetensors + state.json
(resume after a kill: rerun the same command) and checkpoint/ (CKPT's files plus the head).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from tqdm import tqdm

from perception.commands import COMMANDS, command_id

PREFIX = "yield_head."
STANDING_PREFIX = "yield_head_standing."  # a standing head's tensors (config.json["yield_head_standing"])
JUNCTION_COMMANDS = ("turn_left", "turn_right", "go_straight")
INPUTS = ("features", "pixels")


@dataclass(frozen=True)
class YieldHeadConfig:
    channels: int = 32  # channels of the two convolutions
    hidden: int = 128  # width of the MLP
    dropout: float = 0.2
    feature_hw: tuple[int, int] = (12, 48)  # the stride-8 map's size (the image's / 8)
    speed_scale_mps: float = 10.0
    use_speed: bool = True  # False: the ego's speed is not an input (the image and the command only)
    stop_scale_m: float = 10.0
    threshold: float = 0.5  # probability above which the ego yields (the planner's default)
    # s: the head also gets the features of the image this long before (None: one image only)
    history_lag_s: float | None = None
    # what the head reads: "features", the encoder's stride-8 map (feature_hw); "pixels", the image
    # itself through a CNN of its own (image_hw), as fine as the image: a car 40 m down the crossing
    # road is a few pixels, under one stride-8 cell (session 22)
    input: str = "features"
    image_hw: tuple[int, int] | None = None  # "pixels": the image's (H, W) (training sets it from the rig)
    pixel_channels: tuple[int, ...] = (24, 32, 48, 64)  # "pixels": the stride-2 convolutions' widths
    pixel_mean: float = 0.45  # "pixels": the image's normalisation (of values in [0, 1]) ...
    pixel_std: float = 0.25
    pixel_diff_scale: float = 0.1  # ... and of its difference with the earlier image

    def __post_init__(self):
        if self.input not in INPUTS:
            raise ValueError(f"yield head input must be one of {INPUTS}, got {self.input!r}")
        if self.input == "pixels" and not self.pixel_channels:
            raise ValueError("a yield head on pixels needs at least one convolution (pixel_channels)")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "YieldHeadConfig":
        """The config as saved in a checkpoint (JSON lists back to tuples; older heads: features)."""
        d = dict(d)
        for k in ("feature_hw", "image_hw", "pixel_channels"):
            if d.get(k) is not None:
                d[k] = tuple(d[k])
        return cls(**d)


class YieldHead(nn.Module):
    """A yield decision from one image (and optionally the one history_lag_s earlier).

    input "features": stride-8 features (B, C8, h, w) float; "pixels": the images (B, H, W, 3)
    uint8 RGB. With command ids (B,), ego speed (B,) m/s[, the same input for the earlier image or
    None] -> (yield logits (B,), stop distances (B,) m, >= 0)."""

    def __init__(self, in_channels: int, config: YieldHeadConfig = YieldHeadConfig()):
        super().__init__()
        self.config = config
        c = config.channels
        lag = config.history_lag_s
        if lag is not None and not (math.isfinite(lag) and lag > 0):
            raise ValueError(f"history_lag_s must be a time > 0 s or None, got {lag!r}")
        k_in = 1 if lag is None else 2
        if config.input == "pixels":
            if config.image_hw is None or len(config.image_hw) != 2 or min(config.image_hw) < 1:
                raise ValueError(f"a yield head on pixels needs image_hw (H, W), got {config.image_hw!r}")
            layers, n_in = [], 3 * k_in
            for i, co in enumerate(config.pixel_channels):  # stride 2 each; the first 5 x 5
                ks = 5 if i == 0 else 3
                layers += [nn.Conv2d(n_in, co, ks, stride=2, padding=ks // 2), nn.BatchNorm2d(co),
                           nn.ReLU(inplace=True)]
                n_in = co
            self.conv = nn.Sequential(*layers, nn.Conv2d(n_in, c, 1), nn.ReLU(inplace=True))
            h, w = config.image_hw
            for _ in config.pixel_channels:
                h, w = (h + 1) // 2, (w + 1) // 2
            n = c * h * w
        else:
            self.conv = nn.Sequential(nn.Conv2d(in_channels * k_in, c, 1), nn.ReLU(inplace=True),
                                      nn.Conv2d(c, c, 3, stride=2, padding=1), nn.ReLU(inplace=True))
            h, w = config.feature_hw
            n = c * ((h + 1) // 2) * ((w + 1) // 2)
        self.mlp = nn.Sequential(nn.Linear(n + len(COMMANDS) + 1, config.hidden), nn.ReLU(inplace=True),
                                 nn.Dropout(config.dropout), nn.Linear(config.hidden, 2))

    def _check(self, x: torch.Tensor, what: str) -> None:
        cfg = self.config
        if cfg.input == "pixels":
            if x.dtype != torch.uint8 or x.ndim != 4 or tuple(x.shape[1:]) != (*cfg.image_hw, 3):
                raise ValueError(f"yield head on pixels: {what} must be (B, {cfg.image_hw[0]}, {cfg.image_hw[1]}, 3) "
                                 f"uint8, got {tuple(x.shape)} {x.dtype}")
        elif tuple(x.shape[-2:]) != tuple(cfg.feature_hw):
            raise ValueError(f"yield head: {what} are {tuple(x.shape[-2:])}, the head was built for "
                             f"{tuple(cfg.feature_hw)}")

    def _pixels(self, x: torch.Tensor, prev: torch.Tensor | None) -> torch.Tensor:
        cfg = self.config
        a = x.permute(0, 3, 1, 2).float() / 255.0
        z = (a - cfg.pixel_mean) / cfg.pixel_std
        if prev is None:
            return z
        b = prev.permute(0, 3, 1, 2).float() / 255.0
        return torch.cat([z, (a - b) / cfg.pixel_diff_scale], 1)

    def forward(self, x: torch.Tensor, command: torch.Tensor, speed: torch.Tensor,
                x_prev: torch.Tensor | None = None):
        cfg = self.config
        self._check(x, "features" if cfg.input == "features" else "images")
        prev = None
        if cfg.history_lag_s is not None:
            prev = x if x_prev is None else x_prev
            if prev.shape != x.shape:
                raise ValueError(f"yield head: the earlier input is {tuple(prev.shape)}, the image's {tuple(x.shape)}")
        elif x_prev is not None:
            raise ValueError("this yield head sees one image (history_lag_s None); got an earlier input")
        if cfg.input == "pixels":
            z = self._pixels(x, prev)
        else:
            z = x if prev is None else torch.cat([x, x - prev.to(x.dtype)], 1)
        z = self.conv(z).flatten(1)
        onehot = F.one_hot(command.long().clamp(0, len(COMMANDS) - 1), len(COMMANDS)).to(z.dtype)
        v = (speed.to(z.dtype) / cfg.speed_scale_mps)[:, None]
        if not cfg.use_speed:
            v = torch.zeros_like(v)
        o = self.mlp(torch.cat([z, onehot, v], 1))
        return o[:, 0], F.softplus(o[:, 1]) * cfg.stop_scale_m


def head_from_tensors(extra: dict[str, torch.Tensor], config: dict, in_channels: int, key: str = "yield_head",
                      prefix: str = PREFIX) -> YieldHead | None:
    """The head stored in a checkpoint (extra tensors `prefix*`, config[key]; by default the yield
    head, `yield_head.*` and config["yield_head"]; a standing head: "yield_head_standing",
    STANDING_PREFIX), or None."""
    if key not in config:
        return None
    head = YieldHead(in_channels, YieldHeadConfig.from_dict(config[key]["config"]))
    sd = {k[len(prefix):]: v for k, v in extra.items() if k.startswith(prefix)}
    if not sd:
        raise ValueError(f"config.json names a {key} but the weights file has no {prefix}* tensors")
    head.load_state_dict(sd)
    return head.eval()


def decision_scores(prob: np.ndarray, target: np.ndarray, threshold: float = 0.5) -> dict:
    """prob (F,) yield probabilities, target (F,) bool -> accuracy, precision, recall, balanced
    accuracy and the share of positives (NaN where undefined)."""
    pred = np.asarray(prob) > threshold
    t = np.asarray(target, bool)
    tp, fp, fn, tn = (int(np.sum(pred & t)), int(np.sum(pred & ~t)), int(np.sum(~pred & t)), int(np.sum(~pred & ~t)))
    nan = float("nan")
    rec = tp / (tp + fn) if tp + fn else nan
    spec = tn / (tn + fp) if tn + fp else nan
    return {"accuracy": (tp + tn) / max(len(t), 1), "precision": tp / (tp + fp) if tp + fp else nan,
            "recall": rec, "balanced_accuracy": 0.5 * (rec + spec), "positives": float(t.mean()) if len(t) else nan}


def roc_auc(prob: np.ndarray, target: np.ndarray) -> float:
    """prob (F,) scores, target (F,) bool -> the area under the ROC curve: the chance that a random
    positive frame scores above a random negative one (ties count half); NaN without both."""
    from scipy.stats import rankdata

    p = np.asarray(prob, np.float64)
    t = np.asarray(target, bool)
    n_pos, n_neg = int(t.sum()), int((~t).sum())
    if not n_pos or not n_neg:
        return float("nan")
    ranks = rankdata(p, method="average")  # the Mann-Whitney U statistic over n_pos * n_neg
    return float((ranks[t].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


# ---------------------------------------------------------------------------------------------- training
@dataclass(frozen=True)
class YieldTrainConfig:
    iters: int = 3000
    batch: int = 128
    lr: float = 1e-3
    weight_decay: float = 1e-3
    stop_weight: float = 1.0  # weight of the stop distance's L1 loss (in units of stop_scale_m)
    # perception.train's split: episode e is validation when e % n == n - 1 (the last one when no e is)
    val_every_nth_episode: int = 12
    # "per_command": every n-th episode of each command (perception.data.validation_episodes_by_group);
    # "every_nth": every n-th episode of the folder, perception.train's split (until session 21: with
    # collect's round-robin commands, all go_straight)
    val_split: str = "per_command"
    val_interval: int = 500
    ckpt_interval: int = 500
    encode_batch: int = 64
    seed: int = 0
    threads: int = 2
    # the head also sees the image history_lag_steps before each frame (the data's prev_image; its
    # lag, in seconds, from the data: every folder must have the same)
    history: bool = False
    # weigh the two decisions alike within the standing frames (speed < standing_mps) and within
    # the moving ones, each group as a whole by its share of frames (False: alike over all frames).
    # A car waiting at the line is mostly told to wait (71 % of session 19's DAgger standing frames)
    standing_balance: bool = False
    standing_mps: float = 0.5
    # ... and within each command (with standing_balance: within each command's standing and
    # moving frames). Right turns are told to wait on 13 % of their frames, the other junction
    # commands on 32-36 % (session 19's expert frames): with one balance over all frames the head
    # scores right-turn waits low (recall 0.45 on them at its threshold)
    command_balance: bool = False
    # the junction commands whose frames train (and validate) the head
    commands: tuple[str, ...] = JUNCTION_COMMANDS
    # start from the source checkpoint's own yield head (fine-tune; its config is kept) instead of
    # a fresh one
    finetune: bool = False
    # store the head as the checkpoint's standing head (STANDING_PREFIX, config["yield_head_standing"]
    # with below_mps = standing_mps) beside its own yield head, which stays and must exist: the
    # policy decides from it while the ego is slower than standing_mps
    as_standing_head: bool = False
    # ... and from standing_mps up to this speed (m/s; None: no band) the policy's yield probability
    # is the mean of both heads' (config["yield_head_standing"]["blend_below_mps"])
    standing_blend_mps: float | None = None
    # train (and validate) on the frames slower than this only (m/s; None: every speed). A standing
    # head decides below its blend band's top speed; the moving frames above it are most of the
    # data and teach it what it is never asked (session 29)
    max_speed_mps: float | None = None
    head: YieldHeadConfig = field(default_factory=YieldHeadConfig)

    def to_dict(self) -> dict:
        return asdict(self)


def _episode_command(path) -> str:
    """An episode file's commanded command (its meta's "command"; the first frame's when absent)."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        if "command" in meta:
            return str(meta["command"])
        return COMMANDS[int(z["command"][0])]


def _episodes(data_dirs, cfg: YieldTrainConfig):
    """Yield (split, images (T, H, W, 3) uint8, commands (T,), speeds (T,) m/s, yield stops (T,) m
    (NaN: go), earlier images (T, H, W, 3) uint8 or None, their lag s or None) per episode with yield
    labels, junction commands in intersection scenes only (earlier images with cfg.history), slower
    than cfg.max_speed_mps when set."""
    from perception.data import EPISODE_GLOB, validation_episodes, validation_episodes_by_group

    if cfg.val_split not in ("per_command", "every_nth"):
        raise ValueError(f"unknown val_split {cfg.val_split!r}; expected 'per_command' or 'every_nth'")
    for d in data_dirs:
        files = sorted(Path(d).glob(EPISODE_GLOB))
        if not files:
            raise FileNotFoundError(f"no episode files in {d}")
        if cfg.val_split == "every_nth":
            val = validation_episodes(len(files), cfg.val_every_nth_episode)
        else:
            val = validation_episodes_by_group([_episode_command(f) for f in files], cfg.val_every_nth_episode)
        for e, f in enumerate(files):
            with np.load(f, allow_pickle=False) as z:
                if "yield_stop_m" not in z.files:
                    continue
                meta = json.loads(str(z["meta"]))
                if meta.get("scenario_class") != "intersection":
                    continue
                cmd = z["command"]
                keep = np.isin(cmd, [command_id(c) for c in cfg.commands])
                if cfg.max_speed_mps is not None:
                    keep &= z["ego_speed"] < cfg.max_speed_mps
                if not keep.any():
                    continue
                prev, lag = None, None
                if cfg.history:
                    steps = int(meta.get("history_lag_steps", 0))
                    if "prev_image" not in z.files or steps <= 0:
                        raise ValueError(f"{f}: no earlier images (prev_image) for a yield head with history; "
                                         f"collect the data with --history-lag STEPS")
                    prev, lag = z["prev_image"][keep], round(steps * float(meta["dt"]), 6)
                yield (("val" if e in val else "train"), z["image"][keep], cmd[keep], z["ego_speed"][keep],
                       z["yield_stop_m"][keep], prev, lag)


@torch.inference_mode()
def precompute(policy, data_dirs, cfg: YieldTrainConfig, progress: bool = True) -> dict:
    """The head's inputs and labels of every frame, split by episode: the frozen stride-8 features
    (float16) for a head on features, the images themselves (uint8) for one on pixels.
    -> {"train"/"val": {"x": (F, C, h, w) features or (F, H, W, 3) images, "command": (F,),
    "speed": (F,), "stop": (F,) (NaN: go)[, "x_prev": the same for the earlier images
    (cfg.history)]}, "history_lag_s": s or None}."""
    net = policy._net
    pixels = cfg.head.input == "pixels"
    keys = ("x", "command", "speed", "stop") + (("x_prev",) if cfg.history else ())
    out = {p: {k: [] for k in keys} for p in ("train", "val")}
    lags = set()
    bar = tqdm(desc="images" if pixels else "features", unit="fr", disable=not progress, file=sys.stderr,
               mininterval=2)
    for part, img, cmd, speed, stop, prev, lag in _episodes(data_dirs, cfg):
        lags.add(lag)
        if len(lags) > 1:
            raise ValueError(f"the data's earlier images have different lags: {sorted(lags)} s")
        for name, arr in (("x", img), ("x_prev", prev)):
            if arr is None:
                continue
            if pixels:
                out[part][name].append(torch.from_numpy(np.ascontiguousarray(arr)))
                continue
            for i in range(0, len(arr), cfg.encode_batch):
                x = torch.from_numpy(np.ascontiguousarray(arr[i:i + cfg.encode_batch]))
                out[part][name].append(net.encode(x).f8.half())
        bar.update(len(img))
        out[part]["command"].append(torch.from_numpy(cmd.astype(np.int64)))
        out[part]["speed"].append(torch.from_numpy(speed.astype(np.float32)))
        out[part]["stop"].append(torch.from_numpy(stop.astype(np.float32)))
    bar.close()
    res = {}
    for p, d in out.items():
        if not d["x"]:
            raise ValueError(f"no {p} frames with yield labels (junction episodes written with yield_stop_m; need at "
                             f"least {cfg.val_every_nth_episode} episodes per folder for a validation split)")
        res[p] = {k: torch.cat(v) for k, v in d.items()}
    res["history_lag_s"] = lags.pop() if lags else None
    return res


def _head_input(x: torch.Tensor) -> torch.Tensor:
    """Stored inputs as the head takes them: float16 features to float32, uint8 images as they are."""
    return x if x.dtype == torch.uint8 else x.float()


def decision_weights(wait: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """Per-frame BCE weights (F,) that weigh "wait" and "go" alike within each group (group ids
    (F,)), every group keeping its share of the total weight; mean 1. A group with one decision
    only keeps weight 1 per frame."""
    w = torch.ones(len(wait), dtype=torch.float32)
    for g in torch.unique(group):
        m = group == g
        p = float(wait[m].float().mean())
        if 0.0 < p < 1.0:
            w[m & wait] = 0.5 / p
            w[m & ~wait] = 0.5 / (1.0 - p)
    return w / w.mean()


def loss_fn(logit, stop_pred, target_stop, pos_weight: float, stop_weight: float, stop_scale: float,
            weight: torch.Tensor | None = None):
    """BCE (positives: a finite target stop, weighted by pos_weight; or per-frame weights `weight`
    instead) + stop_weight * L1 of the stop distance on the positives (in units of stop_scale metres)."""
    y = torch.isfinite(target_stop)
    if weight is not None:
        bce = F.binary_cross_entropy_with_logits(logit, y.to(logit.dtype), weight=weight.to(logit.dtype))
    else:
        bce = F.binary_cross_entropy_with_logits(logit, y.to(logit.dtype),
                                                 pos_weight=torch.tensor(pos_weight, dtype=logit.dtype))
    if y.any():
        l1 = (stop_pred[y] - target_stop[y]).abs().mean() / stop_scale
    else:
        l1 = logit.new_zeros(())
    return bce + stop_weight * l1


@torch.inference_mode()
def validate(head: YieldHead, val: dict, threshold: float, batch: int = 256) -> dict:
    probs, stops = [], []
    for i in range(0, len(val["x"]), batch):
        prev = _head_input(val["x_prev"][i:i + batch]) if "x_prev" in val else None
        lg, st = head(_head_input(val["x"][i:i + batch]), val["command"][i:i + batch], val["speed"][i:i + batch], prev)
        probs.append(torch.sigmoid(lg).numpy())
        stops.append(st.numpy())
    p, s = np.concatenate(probs), np.concatenate(stops)
    t = val["stop"].numpy()
    y = np.isfinite(t)
    out = {f"val_{k}": v for k, v in decision_scores(p, y, threshold).items()}
    out["val_stop_mae_m"] = float(np.mean(np.abs(s[y] - t[y]))) if y.any() else float("nan")
    return out


def train_yield_head(checkpoint: str | None, data_dirs, out: str, cfg: YieldTrainConfig = YieldTrainConfig(),
                     progress: bool = True, stop_at: int | None = None) -> dict | None:
    """Train the head on the frozen features of `checkpoint` (None: the shipped one); write
    out/checkpoint (the checkpoint's files plus the head) and return its config["yield_head"].
    Resumes from out/state.* when present. stop_at: stop after that step with the state saved and
    no checkpoint written, returning None (what a kill leaves; tests)."""
    from perception.checkpoint import (load_tensors, optimizer_from_tensors, optimizer_to_tensors,
                                       save_checkpoint_with_head, save_tensors)
    from perception.data import atomic_write_json
    from perception.policy import DEFAULT_CHECKPOINT, ContourDiffPolicy
    from perception.train import append_metrics_row

    torch.set_num_threads(cfg.threads)
    run = Path(out)
    run.mkdir(parents=True, exist_ok=True)
    src = Path(checkpoint) if checkpoint is not None else DEFAULT_CHECKPOINT
    dirs = [str(d) for d in ([data_dirs] if isinstance(data_dirs, (str, Path)) else data_dirs)]
    policy = ContourDiffPolicy.from_checkpoint(src)
    bad = [c for c in cfg.commands if c not in JUNCTION_COMMANDS]
    if bad or not cfg.commands:
        raise ValueError(f"yield head commands must be junction commands ({', '.join(JUNCTION_COMMANDS)}), "
                         f"got {list(cfg.commands)}")
    H, W = policy.image_hw
    if cfg.max_speed_mps is not None and not (math.isfinite(cfg.max_speed_mps) and cfg.max_speed_mps > 0):
        raise ValueError(f"max_speed_mps must be a speed > 0 m/s or None, got {cfg.max_speed_mps!r}")
    if cfg.standing_blend_mps is not None and not (
            cfg.as_standing_head and math.isfinite(cfg.standing_blend_mps) and cfg.standing_blend_mps > cfg.standing_mps):
        raise ValueError(f"standing_blend_mps needs as_standing_head and a speed above standing_mps "
                         f"({cfg.standing_mps} m/s), got {cfg.standing_blend_mps!r}")
    if cfg.as_standing_head:
        if policy.yield_head is None:
            raise ValueError(f"--as-standing-head: {src} has no yield head to keep for the moving ego")
        if cfg.finetune:
            raise ValueError("--as-standing-head trains a new head; it cannot --finetune")
        main_lag = policy.yield_head.config.history_lag_s
        if main_lag is not None and cfg.history:
            raise ValueError("--as-standing-head with --history: the checkpoint's own yield head already has history")
        if cfg.head.input != policy.yield_head.config.input:
            raise ValueError(f"--as-standing-head: the head must read what the checkpoint's yield head reads "
                             f"({policy.yield_head.config.input!r})")
    if cfg.finetune:
        if policy.yield_head is None:
            raise ValueError(f"--finetune: {src} has no yield head to start from")
        cfg = replace(cfg, head=policy.yield_head.config, history=policy.yield_head.config.history_lag_s is not None)
    hcfg = YieldHeadConfig(**{**cfg.head.to_dict(), "feature_hw": (math.ceil(H / 8), math.ceil(W / 8)),
                              "image_hw": (H, W) if cfg.head.input == "pixels" else None})
    cfg = YieldTrainConfig(**{**{k: getattr(cfg, k) for k in cfg.__dataclass_fields__}, "head": hcfg})
    run_cfg = json.loads(json.dumps({"checkpoint": str(src), "data": dirs, "train": cfg.to_dict()}))
    state_json = run / "state.json"
    if state_json.exists():
        old = json.loads(state_json.read_text())
        if old["run"] != run_cfg:
            raise ValueError(f"{run} holds a run with another configuration; use another --out")
    data = precompute(policy, dirs, cfg, progress)
    if cfg.history:
        hcfg = YieldHeadConfig(**{**hcfg.to_dict(), "history_lag_s": data["history_lag_s"]})
    torch.manual_seed(cfg.seed)
    head = YieldHead(policy.model.encoder.out_channels[0], hcfg)
    if cfg.finetune:
        head.load_state_dict(policy.yield_head.state_dict())
    got = tuple(data["train"]["x"].shape[1:3] if hcfg.input == "pixels" else data["train"]["x"].shape[-2:])
    want = hcfg.image_hw if hcfg.input == "pixels" else hcfg.feature_hw
    if got != tuple(want):
        raise ValueError(f"the head's inputs are {got}, expected {tuple(want)}")
    opt = torch.optim.AdamW(head.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=cfg.lr, total_steps=cfg.iters, pct_start=0.1)
    g = torch.Generator().manual_seed(cfg.seed)
    step = 0
    if state_json.exists():
        st = json.loads(state_json.read_text())
        t = load_tensors(run / "state.safetensors")
        head.load_state_dict({k[len(PREFIX):]: v for k, v in t.items() if k.startswith(PREFIX)})
        optimizer_from_tensors(opt, t, st["optimizer"])
        sched.load_state_dict(st["scheduler"])
        g.set_state(t["rng.generator"])
        torch.set_rng_state(t["rng.torch"])
        step = int(st["step"])
    tr = data["train"]
    n = len(tr["x"])
    pos = float(torch.isfinite(tr["stop"]).float().mean())
    pos_weight = (1.0 - pos) / max(pos, 1e-6)  # the two decisions weigh alike
    frame_w = None
    if cfg.standing_balance or cfg.command_balance:  # ... within the standing / moving frames, commands
        group = torch.zeros(n, dtype=torch.long)
        if cfg.standing_balance:
            group += (tr["speed"] < cfg.standing_mps).long()
        if cfg.command_balance:
            group += 2 * tr["command"].long()
        frame_w = decision_weights(torch.isfinite(tr["stop"]), group)

    def save_state():
        ot, ometa = optimizer_to_tensors(opt)
        tensors = {**{PREFIX + k: v for k, v in head.state_dict().items()}, **ot, "rng.generator": g.get_state(),
                   "rng.torch": torch.get_rng_state()}
        save_tensors(run / "state.safetensors", tensors)
        atomic_write_json(state_json, {"run": run_cfg, "step": step, "optimizer": ometa,
                                       "scheduler": sched.state_dict()})

    metrics_csv = run / "metrics.csv"
    t0 = time.time()
    last = {}
    bar = tqdm(total=cfg.iters, initial=step, desc="train yield head", unit="it", disable=not progress,
               file=sys.stderr, mininterval=2)
    head.train()
    while step < cfg.iters:
        idx = torch.randint(0, n, (cfg.batch,), generator=g)
        prev = _head_input(tr["x_prev"][idx]) if cfg.history else None
        lg, sp = head(_head_input(tr["x"][idx]), tr["command"][idx], tr["speed"][idx], prev)
        loss = loss_fn(lg, sp, tr["stop"][idx], pos_weight, cfg.stop_weight, hcfg.stop_scale_m,
                       None if frame_w is None else frame_w[idx])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        step += 1
        bar.update(1)
        if step % cfg.val_interval == 0 or step == cfg.iters:
            head.eval()
            last = {"step": step, "loss": float(loss.detach()), **validate(head, data["val"], hcfg.threshold),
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
    record = {"config": hcfg.to_dict(), "train": cfg.to_dict(), "data": dirs, "frames_train": int(n),
              "frames_val": int(len(data["val"]["x"])), "positives_train": pos, "val": last,
              "source_checkpoint": str(src)}
    if cfg.as_standing_head:
        record["below_mps"] = float(cfg.standing_mps)
        if cfg.standing_blend_mps is not None:
            record["blend_below_mps"] = float(cfg.standing_blend_mps)
        save_checkpoint_with_head(src, run / "checkpoint", STANDING_PREFIX, "yield_head_standing",
                                  head.state_dict(), record)
    else:
        save_checkpoint_with_head(src, run / "checkpoint", PREFIX, "yield_head", head.state_dict(), record)
    return record


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="train the yield head on a frozen ContourDiff checkpoint")
    ap.add_argument("--checkpoint", default=None, help="ContourDiff checkpoint folder (default: the shipped one)")
    ap.add_argument("--data", nargs="+", required=True, help="dataset folder(s) made by collect / dagger")
    ap.add_argument("--out", required=True, help="run folder (metrics.csv, state, checkpoint/)")
    ap.add_argument("--iters", type=int, default=YieldTrainConfig.iters)
    ap.add_argument("--batch", type=int, default=YieldTrainConfig.batch)
    ap.add_argument("--lr", type=float, default=YieldTrainConfig.lr)
    ap.add_argument("--seed", type=int, default=YieldTrainConfig.seed)
    ap.add_argument("--threads", type=int, default=YieldTrainConfig.threads)
    ap.add_argument("--no-speed", action="store_true", help="the head does not see the ego's speed")
    ap.add_argument("--history", action="store_true",
                    help="the head also sees the earlier image of each frame (data from collect / dagger --history-lag)")
    ap.add_argument("--standing-balance", action="store_true",
                    help="weigh wait and go alike within the standing frames and within the moving ones")
    ap.add_argument("--command-balance", action="store_true",
                    help="weigh wait and go alike within each command (with --standing-balance: within "
                         "each command's standing and moving frames)")
    ap.add_argument("--commands", nargs="+", default=list(JUNCTION_COMMANDS), choices=list(JUNCTION_COMMANDS),
                    help="train on these junction commands' frames only (default: all three)")
    ap.add_argument("--finetune", action="store_true",
                    help="start from the checkpoint's own yield head (its configuration) instead of a new one")
    ap.add_argument("--input", choices=INPUTS, default=YieldHeadConfig.input,
                    help="what the head reads: the encoder's stride-8 features, or the image's pixels through a "
                         "CNN of its own (finer: far cars are a few pixels)")
    ap.add_argument("--weight-decay", type=float, default=YieldTrainConfig.weight_decay)
    ap.add_argument("--as-standing-head", action="store_true",
                    help="store the head beside the checkpoint's own yield head, as the one that decides while "
                         "the ego stands (slower than --standing-mps)")
    ap.add_argument("--standing-mps", type=float, default=YieldTrainConfig.standing_mps,
                    help="standing: slower than this (m/s; --standing-balance and --as-standing-head)")
    ap.add_argument("--standing-blend-mps", type=float, default=None,
                    help="--as-standing-head: from --standing-mps up to this speed (m/s) the yield probability is "
                         "the mean of both heads' (default: no such band)")
    ap.add_argument("--max-speed", type=float, default=None, metavar="MPS",
                    help="train and validate on the frames slower than this only (m/s; default: every speed)")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    if not (a.standing_mps > 0 and math.isfinite(a.standing_mps)):
        ap.error("--standing-mps must be a speed > 0 m/s")
    if a.max_speed is not None and not (a.max_speed > 0 and math.isfinite(a.max_speed)):
        ap.error("--max-speed must be a speed > 0 m/s")
    cfg = YieldTrainConfig(iters=a.iters, batch=a.batch, lr=a.lr, seed=a.seed, threads=a.threads,
                           weight_decay=a.weight_decay,
                           history=a.history, standing_balance=a.standing_balance,
                           command_balance=a.command_balance, commands=tuple(a.commands), finetune=a.finetune,
                           as_standing_head=a.as_standing_head, standing_mps=a.standing_mps,
                           standing_blend_mps=a.standing_blend_mps, max_speed_mps=a.max_speed,
                           head=YieldHeadConfig(use_speed=not a.no_speed, input=a.input))
    res = train_yield_head(a.checkpoint, a.data, a.out, cfg, progress=not a.no_progress)
    print(json.dumps(res["val"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
