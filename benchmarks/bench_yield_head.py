"""The yield head against its labels on held-out driving logs: one JSON object.

    python benchmarks/bench_yield_head.py --data DIR [DIR ...] [--checkpoint CKPT] [--threshold P] [--split all|val]

Every junction-command frame of an intersection scene with a `yield_stop_m` label (written by
`closed_loop.collect` / `closed_loop.dagger`: the oracle gap check's stop line, NaN: go) is scored:
accuracy, precision, recall and balanced accuracy of "wait" (probability > threshold), the ROC
AUC of the probability, the mean absolute error of the stop distance on the frames that should
wait, and the same per command and per ego-speed bin (`per_speed_mps`: standing frames, v < 0.5
m/s, are where one image cannot show whether the cross traffic moves). `--split val` scores only
the episodes that `perception.yield_head` holds out for validation (its default split: every
`--val-every`-th episode of each command, 12), to compare heads trained on those folders on the
same unseen episodes.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from perception.commands import COMMANDS  # noqa: E402
from perception.policy import DEFAULT_CHECKPOINT, ContourDiffPolicy  # noqa: E402
from perception.yield_head import YieldTrainConfig, _episodes, decision_scores, roc_auc  # noqa: E402


# ego speed bins (m/s): standing (the yield gate's standstill), creeping, slowing, driving
SPEED_BINS = ((-1.0, 0.5), (0.5, 3.0), (3.0, 6.0), (6.0, 60.0))


def bench(data_dirs, checkpoint=None, threshold: float | None = None, batch: int = 64, split: str = "all",
          val_every: int = YieldTrainConfig.val_every_nth_episode) -> dict:
    pol = ContourDiffPolicy.from_checkpoint(checkpoint or DEFAULT_CHECKPOINT)
    if not pol.has_yield_head:
        raise ValueError(f"{checkpoint or DEFAULT_CHECKPOINT} has no yield head")
    thr = float(pol.yield_head.config.threshold if threshold is None else threshold)
    if split not in ("all", "val"):
        raise ValueError(f"unknown split {split!r}; expected 'all' or 'val'")
    # "all": every episode is scored; "val": only the training split's held-out episodes (a head
    # with an earlier image gets the data's prev_image, whose lag must be the head's)
    lag = pol.yield_history_lag_s
    cfg = YieldTrainConfig(history=lag is not None, val_every_nth_episode=val_every)
    probs, stops, targets, cmds, speeds = [], [], [], [], []
    for part, img, cmd, speed, stop, prev, data_lag in _episodes(data_dirs, cfg):
        if split == "val" and part != "val":
            continue
        if lag is not None and abs(data_lag - lag) > 1e-6:
            raise ValueError(f"the data's earlier images are {data_lag} s before, the head's {lag} s")
        for i in range(0, len(img), batch):
            p, s = pol.predict_yield(img[i:i + batch], [int(c) for c in cmd[i:i + batch]], speed[i:i + batch],
                                     None if prev is None else prev[i:i + batch])
            probs.append(p)
            stops.append(s)
        targets.append(stop)
        cmds.append(cmd)
        speeds.append(speed)
    if not probs:
        raise ValueError("no junction frames with yield labels in the data")
    p, s, t, c, v = (np.concatenate(x) for x in (probs, stops, targets, cmds, speeds))
    y = np.isfinite(t)

    def scores(m):
        out = decision_scores(p[m], y[m], thr)
        out["frames"] = int(m.sum())
        out["auc"] = roc_auc(p[m], y[m])
        out["stop_mae_m"] = float(np.mean(np.abs(s[m & y] - t[m & y]))) if (m & y).any() else float("nan")
        return out

    res = {"checkpoint": str(checkpoint or DEFAULT_CHECKPOINT), "data": [str(d) for d in data_dirs],
           "split": split if split == "all" else f"val (every {val_every}th episode of each command)",
           "threshold": thr,
           "all": scores(np.ones(len(p), bool)),
           "per_command": {COMMANDS[k]: scores(c == k) for k in sorted(set(c.tolist()))},
           "per_speed_mps": {f"{lo:g}-{hi:g}": scores((v >= lo) & (v < hi)) for lo, hi in SPEED_BINS},
           "head": pol.meta.get("yield_head", {}).get("config")}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--threshold", type=float, default=None)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--split", choices=("all", "val"), default="all",
                    help="all episodes, or only those perception.yield_head holds out for validation")
    ap.add_argument("--val-every", type=int, default=YieldTrainConfig.val_every_nth_episode,
                    help="--split val: every n-th episode of each command (the training's val_every_nth_episode)")
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    print(json.dumps(bench(a.data, a.checkpoint, a.threshold, split=a.split, val_every=a.val_every), indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
