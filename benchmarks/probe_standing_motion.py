"""Can frame differences tell a standing car at the junction when to go? Prints ONE JSON object.

    python benchmarks/probe_standing_motion.py --data DIR [DIR ...] [--threshold 25] [--folds 5]

The yield head is weakest where the ego stands at the line (benchmarks/bench_yield_head.py,
`per_speed_mps`): one image does not show whether the cross traffic moves. With the ego standing
still, the camera does not move either, so the difference between a frame and the one
`history_lag_steps` before it (the logs' `prev_image`, written by `collect` / `dagger
--history-lag STEPS`) is the traffic's motion. This probe takes every standing junction frame
(speed < 0.5 m/s, a junction command in an intersection scene, an earlier image that is not the
frame itself), marks the pixels whose 3 x 3-blurred RGB changed by more than `--threshold` (the
appearance randomisation adds per-frame pixel noise), pools them into the stride-8 grid (12 x
48 cells), and fits a logistic regression (with the command one-hot) to the privileged gap check's
wait / go label, cross-validated over episodes. Reported: frames, episodes, the share that should
wait, and the ROC AUC of the probe, of the total moving area alone and of the command alone.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.commands import COMMANDS, command_id  # noqa: E402
from perception.data import EPISODE_GLOB  # noqa: E402
from perception.yield_head import JUNCTION_COMMANDS, roc_auc  # noqa: E402


def _blur(images: np.ndarray) -> np.ndarray:
    """(n, H, W, 3) uint8 -> the same 3 x 3 box-blurred, float32."""
    return np.stack([cv2.blur(x.astype(np.float32), (3, 3)) for x in images])


def standing_frames(data_dirs, threshold: float = 25.0, standstill_mps: float = 0.5):
    """-> (pooled motion (F, 12 * 48) share of moving pixels per cell, wait labels (F,) bool,
    command ids (F,), episode ids (F,))."""
    junction = [command_id(c) for c in JUNCTION_COMMANDS]
    X, Y, C, G = [], [], [], []
    n_ep = 0
    for d in data_dirs:
        for f in sorted(Path(d).glob(EPISODE_GLOB)):
            with np.load(f, allow_pickle=False) as z:
                if "prev_image" not in z.files or "yield_stop_m" not in z.files:
                    continue
                if json.loads(str(z["meta"])).get("scenario_class") != "intersection":
                    continue
                m = (z["ego_speed"] < standstill_mps) & np.isin(z["command"], junction) & (z["step"] != z["prev_step"])
                if not m.any():
                    continue
                moving = np.abs(_blur(z["image"][m]) - _blur(z["prev_image"][m])).max(-1) > threshold
                n, h, w = moving.shape
                X.append(moving.reshape(n, h // 8, 8, w // 8, 8).mean((2, 4)).reshape(n, -1))
                Y.append(np.isfinite(z["yield_stop_m"][m]))
                C.append(z["command"][m])
                G.append(np.full(n, n_ep))
            n_ep += 1
    if not X:
        raise ValueError("no standing junction frames with earlier images (collect with --history-lag)")
    return tuple(np.concatenate(v) for v in (X, Y, C, G))


def cross_validated_probe(x: np.ndarray, y: np.ndarray, groups: np.ndarray, folds: int = 5,
                          seed: int = 0, iters: int = 400, l2: float = 1e-3) -> np.ndarray:
    """Out-of-fold logits of an L2-regularised logistic regression, folds over whole episodes."""
    torch.manual_seed(seed)
    ug = np.unique(groups)
    np.random.default_rng(seed).shuffle(ug)
    out = np.zeros(len(y))
    for part in np.array_split(ug, folds):
        te = np.isin(groups, part)
        xt = torch.from_numpy(x[~te].astype(np.float32))
        yt = torch.from_numpy(y[~te].astype(np.float32))
        w = torch.zeros(x.shape[1], requires_grad=True)
        b = torch.zeros(1, requires_grad=True)
        opt = torch.optim.Adam([w, b], lr=0.05)
        for _ in range(iters):
            opt.zero_grad()
            loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt) + l2 * (w ** 2).sum()
            loss.backward()
            opt.step()
        with torch.no_grad():
            out[te] = (torch.from_numpy(x[te].astype(np.float32)) @ w + b).numpy()
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--threshold", type=float, default=25.0, help="RGB change (0-255) that marks a pixel moving")
    ap.add_argument("--folds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    x, y, c, g = standing_frames(a.data, a.threshold)
    feats = np.concatenate([x, np.eye(len(COMMANDS))[c]], 1)
    logits = cross_validated_probe(feats, y, g, a.folds, a.seed)
    cmd_rate = np.array([y[c == k].mean() for k in c])
    print(json.dumps({"data": a.data, "threshold": a.threshold, "folds": a.folds, "frames": int(len(y)),
                      "episodes": int(len(np.unique(g))), "wait_share": float(y.mean()),
                      "moving_pixel_share": float(x.mean()),
                      "auc_probe": roc_auc(logits, y), "auc_total_motion": roc_auc(x.sum(1), y),
                      "auc_command_only": roc_auc(cmd_rate, y)}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
