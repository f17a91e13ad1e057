"""The paper's tables on held-out data (Tables I, II, III and command accuracy).

    python -m perception.evaluate --data DIR --checkpoint CKPT --json OUT.json
           [--segmentation CKPT] [--mask-diffusion CKPT] [--max-frames N] [--k 6] [--seed 0]

Writes OUT.json (config + figures), OUT.md (the tables as Markdown) and OUT_grid.png (images with
six sampled corridors). Without --checkpoint the shipped ContourDiff checkpoint is used; the
baselines default to the shipped baseline checkpoints when they exist.

- methods.<m>: Table I (ContourDiff base sampler vs the baselines): iou (mean over K samples),
  best_of_k_iou, obstacle_overlap, offroad_overlap, empty (empty predictions), frames, and
  scenarios.<class>.iou (with frames) for the same comparison per scenario class.
- variants.<v>: Table II, the same keys, and variants.<v>.scenarios.<class>: Table III
  (iou, dd_mean, dd_std, dd_extent).
  base: unconditioned, from noise; obstacle_guidance: + guidance by the frame's obstacle mask;
  class_conditioned: the frame's command; noise_templates: unconditioned, from the templates of
  the frame's command family (2 samples per template); obstacle_guidance_class_conditioned: both;
  with a checkpoint that has an obstacle head (perception.obstacles) also
  obstacle_guidance_predicted: guidance by the head's mask of the image (what a deployed model has).
- obstacle_head (such a checkpoint only): iou, precision and recall of the head's mask against
  the frames' obstacle masks (pixels pooled over all frames).
- command_accuracy: with the command-conditioned sampler, the share of samples whose manoeuvre
  (perception.manoeuvre) is the command, over frames whose label shows that manoeuvre (the
  command is only visible once it is within the label's horizon); command_accuracy_all_frames
  over every frame; per command as well.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from perception.commands import COMMANDS, INTERSECTION_COMMANDS, MULTILANE_COMMANDS
from perception.data import CorridorDataset, atomic_write_bytes, atomic_write_json, manifest_hash
from perception.manoeuvre import classify_contour, family_of
from perception.metrics import contours_to_masks, image_metrics
from perception.obstacles import mask_counts, scores_from_counts
from perception.policy import DEFAULT_CHECKPOINT, ContourDiffPolicy

SHIPPED = DEFAULT_CHECKPOINT.parent
VARIANTS = ("base", "obstacle_guidance", "class_conditioned", "noise_templates",
            "obstacle_guidance_class_conditioned")
KEYS = ("iou", "best_of_k_iou", "obstacle_overlap", "offroad_overlap")


def _mean(rows: list[dict], key: str) -> float:
    v = [r[key] for r in rows if np.isfinite(r[key])]
    return float(np.mean(v)) if v else float("nan")


def summarize(rows: list[dict]) -> dict:
    out = {k: _mean(rows, k) for k in KEYS}
    out["empty"] = int(sum(r["empty"] for r in rows))
    out["frames"] = len(rows)
    by_sc = defaultdict(list)
    for r in rows:
        by_sc[r["scenario"]].append(r)
    out["scenarios"] = {s: {"iou": _mean(v, "iou"), "dd_mean": _mean(v, "dd_mean"), "dd_std": _mean(v, "dd_std"),
                            "dd_extent": _mean(v, "dd_extent"), "frames": len(v)} for s, v in sorted(by_sc.items())}
    by_cmd = defaultdict(list)  # the episode's command (the frame's label may not show it yet)
    for r in rows:
        by_cmd[r["command"]].append(r)
    out["commands"] = {c: {"iou": _mean(by_cmd[c], "iou"), "frames": len(by_cmd[c])} for c in COMMANDS if by_cmd[c]}
    return out


def pick_frames(ds: CorridorDataset, max_frames: int | None) -> list[int]:
    """Indices of `max_frames` frames spread evenly over the dataset (all of them if None)."""
    n = len(ds)
    if max_frames is None or max_frames >= n:
        return list(range(n))
    return np.linspace(0, n - 1, max_frames).round().astype(int).tolist()


def markdown(res: dict) -> str:
    f = lambda x: "n/a" if x is None or (isinstance(x, float) and not np.isfinite(x)) else f"{x:.3f}"
    lines = [f"# Evaluation on `{res['data']['dir']}` ({res['frames']} frames, K = {res['config']['k']})", "",
             "## Table I: methods", "", "| method | IoU | best-of-K IoU | obstacle overlap | off-road overlap | empty |",
             "|---|---|---|---|---|---|"]
    for m, r in res["methods"].items():
        lines.append(f"| {m} | {f(r['iou'])} | {f(r['best_of_k_iou'])} | {f(r['obstacle_overlap'])} | "
                     f"{f(r['offroad_overlap'])} | {r['empty']} |")
    scm = sorted({s for r in res["methods"].values() for s in r.get("scenarios", {})})
    if scm:
        lines += ["", "IoU per scenario class (frames):", "",
                  "| method | " + " | ".join(scm) + " |", "|---|" + "---|" * len(scm)]
        for m, r in res["methods"].items():
            sc = r.get("scenarios", {})
            lines.append(f"| {m} | " + " | ".join(
                f"{f(sc[s]['iou'])} ({sc[s]['frames']})" if s in sc else "n/a" for s in scm) + " |")
    cmm = [c for c in COMMANDS if any(c in r.get("commands", {}) for r in res["methods"].values())]
    if cmm:
        lines += ["", "IoU per episode command (frames; a lane-change episode's frames include the wait for a "
                      "gap and the lane after):", "",
                  "| method | " + " | ".join(cmm) + " |", "|---|" + "---|" * len(cmm)]
        for m, r in res["methods"].items():
            cc = r.get("commands", {})
            lines.append(f"| {m} | " + " | ".join(
                f"{f(cc[c]['iou'])} ({cc[c]['frames']})" if c in cc else "n/a" for c in cmm) + " |")
    lines += ["", "## Table II: ContourDiff sampling variants", "",
              "| variant | IoU | best-of-K IoU | obstacle overlap | off-road overlap | empty |", "|---|---|---|---|---|---|"]
    for v, r in res["variants"].items():
        lines.append(f"| {v} | {f(r['iou'])} | {f(r['best_of_k_iou'])} | {f(r['obstacle_overlap'])} | "
                     f"{f(r['offroad_overlap'])} | {r['empty']} |")
    scs = sorted({s for r in res["variants"].values() for s in r["scenarios"]})
    lines += ["", "## Table III: IoU and directional deviation (degrees) per scenario class", "",
              "| variant | " + " | ".join(f"{s} IoU | {s} DD mean | {s} DD std | {s} DD extent" for s in scs) + " |",
              "|---|" + "---|" * (4 * len(scs))]
    for v, r in res["variants"].items():
        cells = []
        for s in scs:
            x = r["scenarios"].get(s, {})
            cells += [f(x.get("iou")), f(x.get("dd_mean")), f(x.get("dd_std")), f(x.get("dd_extent"))]
        lines.append(f"| {v} | " + " | ".join(cells) + " |")
    if "obstacle_head" in res:
        o = res["obstacle_head"]
        lines += ["", f"Obstacle head (its mask against the frames' obstacle masks, threshold {o['threshold']}): "
                      f"IoU {f(o['iou'])}, precision {f(o['precision'])}, recall {f(o['recall'])}"]
    ca = res["command_accuracy_per_command"]
    lines += ["", f"## Command accuracy (class-conditioned sampler): {f(res['command_accuracy'])} "
                  f"(all frames: {f(res['command_accuracy_all_frames'])})", "",
              "| command | accuracy (label shows it) | frames | accuracy (all frames) | frames |", "|---|---|---|---|---|"]
    for c in COMMANDS:
        x = ca.get(c, {})
        lines.append(f"| {c} | {f(x.get('accuracy'))} | {x.get('frames', 0)} | {f(x.get('accuracy_all'))} | "
                     f"{x.get('frames_all', 0)} |")
    return "\n".join(lines) + "\n"


def evaluate(data_dir: str, out_json: str, checkpoint: str | None = None, segmentation: str | None = None,
             mask_diffusion: str | None = None, max_frames: int | None = 600, k: int = 6, seed: int = 0,
             progress: bool = True, threads: int = 2) -> dict:
    from perception.baselines import load_baseline, masks_via_contour
    from perception.viz import grid, overlay

    torch.set_num_threads(threads)  # 1 when the machine is shared (OpenMP threads spin when oversubscribed)
    policy = ContourDiffPolicy.from_checkpoint(checkpoint)
    rig = policy.rig
    variants_run = VARIANTS + (("obstacle_guidance_predicted",) if policy.has_obstacle_head else ())
    oh_counts = np.zeros(3)  # tp, fp, fn of the obstacle head
    baselines = {}
    for name, path in (("segmentation", segmentation), ("mask_diffusion", mask_diffusion)):
        p = Path(path) if path else SHIPPED / name
        if (p / "config.json").exists():
            baselines[name] = load_baseline(p)[0]
        elif path:
            raise FileNotFoundError(f"no {name} checkpoint at {p}")
    ds = CorridorDataset(data_dir, only_valid=True, cache_episodes=2)
    if len(ds) == 0:
        raise ValueError(f"{data_dir} has no valid frames")
    frames = pick_frames(ds, max_frames)
    H, W = rig.height, rig.width
    rows = {v: [] for v in variants_run}
    mrows = {m: [] for m in baselines}
    acc = defaultdict(lambda: [0, 0, 0, 0])  # hits (label shows), n, hits_all, n_all
    grid_tiles = []
    grid_every = max(1, len(frames) // 8)
    t0 = time.time()
    for n, i in enumerate(tqdm(frames, desc="evaluate", unit="fr", disable=not progress, file=sys.stderr)):
        d = ds[i]
        img, cmd, sc = d["image"][None], COMMANDS[d["command"]], d["scenario"]
        fam = family_of(cmd)
        fam_cmds = INTERSECTION_COMMANDS if fam == "intersection" else MULTILANE_COMMANDS
        om = d["obstacle_mask"][None]
        s = seed + n
        outs = {
            "base": policy.predict(img, None, k=k, seed=s),
            "obstacle_guidance": policy.predict(img, None, k=k, seed=s, obstacle_masks=om),
            "class_conditioned": policy.predict(img, cmd, k=k, seed=s),
            "noise_templates": policy.predict(img, None, k=k, seed=s, templates=fam_cmds),
            "obstacle_guidance_class_conditioned": policy.predict(img, cmd, k=k, seed=s, obstacle_masks=om),
        }
        if policy.has_obstacle_head:
            outs["obstacle_guidance_predicted"], prob = policy.predict(img, None, k=k, seed=s, obstacle_masks="predicted",
                                                                       return_obstacles=True)
            oh_counts += mask_counts(prob[0] > policy.obstacle_head.config.threshold, d["obstacle_mask"])
        for v, cs in outs.items():
            r = image_metrics(contours_to_masks(cs[0], H, W), d["mask"], d["obstacle_mask"], d["road_mask"])
            r["scenario"], r["command"] = sc, cmd
            rows[v].append(r)
        label_m = classify_contour(d["contour"], rig, fam).command
        hits = sum(classify_contour(c, rig, fam).command == cmd for c in outs["class_conditioned"][0])
        a = acc[cmd]
        a[2] += hits
        a[3] += k
        if label_m == cmd:
            a[0] += hits
            a[1] += k
        for m, net in baselines.items():
            masks = masks_via_contour(net.predict_masks(torch.from_numpy(img), k=k, seed=s))[0]
            r = image_metrics(masks, d["mask"], d["obstacle_mask"], d["road_mask"])
            r["scenario"], r["command"] = sc, cmd
            mrows[m].append(r)
        if n % grid_every == 0 and len(grid_tiles) < 8:
            grid_tiles.append(overlay(d["image"], None, list(outs["base"][0]) + [d["contour"]], None,
                                      f"{cmd} | {sc} | base sampler (6) + label (white)",
                                      colours=[(255, 60, 60), (60, 160, 255), (255, 220, 0), (255, 0, 255),
                                               (0, 255, 160), (255, 140, 0), (255, 255, 255)]))
    variants = {v: summarize(r) for v, r in rows.items()}
    methods = {"contourdiff": dict(variants["base"])}
    for m, r in mrows.items():
        methods[m] = summarize(r)
    per_cmd = {c: {"accuracy": a[0] / a[1] if a[1] else float("nan"), "frames": a[1] // k,
                   "accuracy_all": a[2] / a[3] if a[3] else float("nan"), "frames_all": a[3] // k}
               for c, a in acc.items()}
    tot = np.array(list(acc.values())).sum(0) if acc else np.zeros(4)
    res = {
        "config": {"k": k, "seed": seed, "max_frames": max_frames, "checkpoint": str(checkpoint or DEFAULT_CHECKPOINT),
                   "sampling": policy.sampling.to_dict(), "baselines": sorted(baselines),
                   "checkpoint_config": policy.meta},
        "data": {"dir": str(data_dir), "manifest_sha256": manifest_hash(data_dir)
                 if (Path(data_dir) / "manifest.json").exists() else None, "valid_frames": len(ds)},
        "frames": len(frames),
        "methods": methods,
        "variants": variants,
        "command_accuracy": float(tot[0] / tot[1]) if tot[1] else float("nan"),
        "command_accuracy_all_frames": float(tot[2] / tot[3]) if tot[3] else float("nan"),
        "command_accuracy_per_command": per_cmd,
        "seconds": time.time() - t0,
    }
    if policy.has_obstacle_head:
        res["obstacle_head"] = {**scores_from_counts(oh_counts), "threshold": policy.obstacle_head.config.threshold}
    out = Path(out_json)
    atomic_write_json(out, json.loads(json.dumps(res, default=float).replace("NaN", "null")))
    atomic_write_bytes(out.with_suffix(".md"), lambda f: f.write(markdown(res).encode()))
    if grid_tiles:
        import cv2
        ok, png = cv2.imencode(".png", grid(grid_tiles, 2)[..., ::-1])
        atomic_write_bytes(out.with_name(out.stem + "_grid.png"), lambda f: f.write(png.tobytes()))
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perception.evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--segmentation", default=None)
    ap.add_argument("--mask-diffusion", default=None)
    ap.add_argument("--json", required=True)
    ap.add_argument("--max-frames", type=int, default=600)
    ap.add_argument("--k", type=int, default=6)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2, help="torch threads")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    try:
        res = evaluate(args.data, args.json, args.checkpoint, args.segmentation, args.mask_diffusion,
                       args.max_frames, args.k, args.seed, not args.quiet, args.threads)
    except (ValueError, FileNotFoundError) as e:
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 2
    print(markdown(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
