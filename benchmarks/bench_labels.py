"""Label quality of a dataset made by `closed_loop.collect`, recomputed from the files.

    python benchmarks/bench_labels.py --data DIR

Prints one JSON object: episodes, frames, valid fraction, invalid reasons, frames per command
(and the max/min ratio), mean label obstacle overlap and off-road overlap (over valid frames,
perception.metrics), mask -> contour -> mask IoU (the projected cut footprints vs the rasterised
canonical contour), and the expert's dropped (crashed) episodes from the manifest.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from perception.commands import COMMANDS
from perception.data import CorridorDataset
from perception.metrics import iou, obstacle_overlap, offroad_overlap


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    args = ap.parse_args()
    ds = CorridorDataset(args.data, cache_episodes=1)
    per_cmd, per_sc, reasons = Counter(), Counter(), Counter()
    obs, off, rt = [], [], []
    for i in range(len(ds)):
        d = ds[i]
        per_cmd[COMMANDS[d["command"]]] += 1
        per_sc[d["scenario"]] += 1
        reasons[d["reason"]] += 1
        if d["valid"]:
            obs.append(obstacle_overlap(d["mask"], d["obstacle_mask"]))
            off.append(offroad_overlap(d["mask"], d["road_mask"]))
            rt.append(iou(d["mask"], d["raw_mask"]))
    man_path = Path(args.data) / "manifest.json"
    man = json.loads(man_path.read_text()) if man_path.exists() else {}
    counts = [per_cmd.get(c, 0) for c in COMMANDS]
    out = {
        "benchmark": "labels", "data": str(args.data), "episodes": len(ds.files), "frames": len(ds),
        "valid_fraction": float(len(obs) / max(len(ds), 1)),
        "invalid_reasons": {k: v for k, v in reasons.items() if k != "ok"},
        "frames_per_command": {c: per_cmd.get(c, 0) for c in COMMANDS},
        "frames_per_command_max_over_min": float(max(counts) / max(min(counts), 1)),
        "frames_per_scenario": dict(per_sc),
        "mean_label_obstacle_overlap": float(np.mean(obs)) if obs else None,
        "mean_label_offroad_overlap": float(np.mean(off)) if off else None,
        "mean_mask_contour_mask_iou": float(np.mean(rt)) if rt else None,
        "min_mask_contour_mask_iou": float(np.min(rt)) if rt else None,
        "expert_episodes_dropped_collision": man.get("episodes_dropped_collision"),
        "expert_dropped_per_command": {c: v.get("dropped_collisions") for c, v in man.get("per_command", {}).items()},
        "collect_config": man.get("config"),
    }
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
