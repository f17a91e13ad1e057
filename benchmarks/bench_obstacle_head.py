"""How well the checkpoint's obstacle head sees vehicles, by range.

    python benchmarks/bench_obstacle_head.py --data DIR [--checkpoint CKPT] [--max-frames 300]

DIR is a dataset from `closed_loop.collect`. For every visible vehicle of the chosen frames
(perception.evaluate's frame choice), its pixels are the frame's obstacle mask inside its stored
box. The benchmark prints one JSON object:
- pixel iou / precision / recall over all frames (the head's mask at its threshold);
- per range bucket of the vehicle's centre from the ego (0-10, 10-20, 20-40, 40+ m): the vehicles,
  their pixel recall, and the share of them the head finds (at least half of their pixels).
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from perception.data import CorridorDataset
from perception.evaluate import pick_frames
from perception.obstacles import mask_scores
from perception.policy import ContourDiffPolicy

BUCKETS = ((0.0, 10.0), (10.0, 20.0), (20.0, 40.0), (40.0, float("inf")))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--max-frames", type=int, default=300)
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args(argv)
    torch.set_num_threads(a.threads)
    pol = ContourDiffPolicy.from_checkpoint(a.checkpoint)
    if not pol.has_obstacle_head:
        raise SystemExit("bench_obstacle_head: the checkpoint has no obstacle head")
    thr = pol.obstacle_head.config.threshold
    ds = CorridorDataset(a.data, only_valid=True, cache_episodes=2)
    frames = pick_frames(ds, a.max_frames)
    probs, masks = [], []
    per = {b: {"vehicles": 0, "pixels": 0, "hit_pixels": 0, "found": 0} for b in BUCKETS}
    for i in frames:
        d = ds[i]
        e, t = ds.index[i]
        with np.load(ds.files[e], allow_pickle=False) as z:
            boxes, feet = z["obstacle_box"][t], z["obstacle_footprint"][t]
        p = pol.predict_obstacles(d["image"][None])[0]
        pred, om = p > thr, d["obstacle_mask"]
        probs.append(p)
        masks.append(om)
        for box, foot in zip(boxes, feet):
            if not np.isfinite(box).all() or not np.isfinite(foot).all():
                continue
            u0, v0, u1, v1 = (int(round(x)) for x in box)
            sel = np.zeros_like(om)
            sel[max(v0, 0):v1 + 1, max(u0, 0):u1 + 1] = True
            px = om & sel
            n = int(px.sum())
            if n == 0:
                continue
            r = float(np.hypot(*foot.mean(0)))
            b = next(bb for bb in BUCKETS if bb[0] <= r < bb[1])
            hit = int((px & pred).sum())
            per[b]["vehicles"] += 1
            per[b]["pixels"] += n
            per[b]["hit_pixels"] += hit
            per[b]["found"] += int(hit >= 0.5 * n)
    out = {"data": a.data, "checkpoint": a.checkpoint, "frames": len(frames), "threshold": thr,
           **mask_scores(np.stack(probs), np.stack(masks), thr), "by_range": {}}
    for (lo, hi), x in per.items():
        key = f"{lo:g}-{hi:g}m" if np.isfinite(hi) else f"{lo:g}m+"
        out["by_range"][key] = {"vehicles": x["vehicles"],
                                "pixel_recall": x["hit_pixels"] / x["pixels"] if x["pixels"] else None,
                                "found_share": x["found"] / x["vehicles"] if x["vehicles"] else None}
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
