"""How precise a ContourDiff checkpoint's contours are, and where the precision is lost. Prints ONE JSON object.

    .venv/bin/python benchmarks/bench_contour_precision.py --data DIR [--checkpoint CKPT] [--frames 80]
                                                           [--schedules "49,0" "49,10,0"] [--k 6] [--out FILE.json]

On the held-out frames of DIR (perception.evaluate's frame pick, the first --frames of it):
- `x0_iou_at_t`: the denoiser's x0 prediction from the *label* contour forward-noised to t (one
  model call, the null command), as IoU against the label's mask. At t = 0 this is the model given
  (almost) the answer: what it loses there is the precision of its contour regression itself.
  `noised_label_iou_at_t`: the noised label itself (the model's input) against the label, for
  reference: a model that only passed its input through would score this.
- `schedules.<t1,t2,...>`: the DDIM sampler over those timesteps, k samples per frame: the mean IoU
  of the unconditioned samples (`base`), of the command-conditioned ones (`class_conditioned`), and
  `command_accuracy` (perception.evaluate's: the share of commanded samples whose manoeuvre is the
  command, on the frames whose label shows it).
- `commanded_templates` (a checkpoint with noise templates): on the frames whose label shows their
  command, the commanded samples of the default sampler (the token alone) and those started from
  the command's own template (templates=True): IoU and command accuracy.
- `lane_changes`: up to --lane-change-frames frames of the whole set whose label shows a lane change
  (its manoeuvre is the frame's change_lane_* command), evenly spaced: per frame the label's and the
  k commanded samples' lateral offset (m), heading change (deg), reach (the ground polygon's far
  x, m) and top image row (px), and the ranges over all of them (the median lateral shift towards
  the target lane too); with templates also the samples started from the command's template.
Seeds are fixed (the noise of frame n is seeded with n), so a run is deterministic for one machine.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from perception.commands import COMMANDS  # noqa: E402
from perception.data import CorridorDataset, atomic_write_bytes  # noqa: E402
from perception.diffusion import DDIMScheduler, SchedulerConfig  # noqa: E402
from perception.evaluate import pick_frames  # noqa: E402
from perception.manoeuvre import classify_contour, family_of, ground_polygon  # noqa: E402
from perception.metrics import contours_to_masks, image_metrics  # noqa: E402
from perception.policy import ContourDiffPolicy  # noqa: E402

NOISE_TIMESTEPS = (0, 10, 25, 49)


def parse_schedule(text: str) -> list[int]:
    """"49,10,0" -> [49, 10, 0], checked by the scheduler's own rule (DDIMScheduler.set_timesteps)."""
    try:
        ts = [int(v) for v in text.replace(" ", "").split(",") if v]
        DDIMScheduler(SchedulerConfig()).set_timesteps(timesteps=ts)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e}") from None
    return ts


def _iou(contours: np.ndarray, d: dict) -> float:
    H, W = d["mask"].shape
    return image_metrics(contours_to_masks(contours, H, W), d["mask"], d["obstacle_mask"], d["road_mask"])["iou"]


def x0_precision(policy: ContourDiffPolicy, ds: CorridorDataset, frames: list[int]) -> dict:
    """-> ({t: mean IoU of the x0 predicted from the label noised to t}, {t: mean IoU of that noised
    label itself}) (null command, seed 0)."""
    net, sch = policy._net, policy.ddim
    if max(NOISE_TIMESTEPS) >= sch.num_train_timesteps:
        raise ValueError(f"the checkpoint has {sch.num_train_timesteps} timesteps")
    g = torch.Generator().manual_seed(0)
    ious = {t: [] for t in NOISE_TIMESTEPS}
    inputs = {t: [] for t in NOISE_TIMESTEPS}
    with torch.no_grad():
        for i in frames:
            d = ds[i]
            ctx = net.encode(torch.from_numpy(d["image"][None]))
            x0 = net.normalizer.normalize(torch.from_numpy(d["contour"][None]).float())
            for t in NOISE_TIMESTEPS:
                xt = sch.add_noise(x0, torch.randn(x0.shape, generator=g), torch.tensor([t]))
                pred, _ = sch.split(net.denoise(xt, torch.tensor([t]), ctx), t, xt)
                ious[t].append(_iou(net.normalizer.unnormalize(pred).numpy(), d))
                inputs[t].append(_iou(net.normalizer.unnormalize(xt).numpy(), d))
    return ({str(t): float(np.mean(v)) for t, v in ious.items()},
            {str(t): float(np.mean(v)) for t, v in inputs.items()})


def sampled_precision(policy: ContourDiffPolicy, ds: CorridorDataset, frames: list[int], schedule: list[int],
                      k: int) -> dict:
    """The DDIM sampler over `schedule`: base / class-conditioned IoU and the command accuracy."""
    base, cond, hits, total = [], [], 0, 0
    for n, i in enumerate(frames):
        d = ds[i]
        cmd = COMMANDS[d["command"]]
        fam = family_of(cmd)
        base.append(_iou(policy.predict(d["image"][None], None, k=k, seed=n, timesteps=schedule)[0], d))
        cs = policy.predict(d["image"][None], cmd, k=k, seed=n, timesteps=schedule)[0]
        cond.append(_iou(cs, d))
        if classify_contour(d["contour"], policy.rig, fam).command == cmd:
            hits += sum(classify_contour(c, policy.rig, fam).command == cmd for c in cs)
            total += k
    return {"base": float(np.mean(base)), "class_conditioned": float(np.mean(cond)),
            "command_accuracy": hits / total if total else float("nan"), "command_frames": total // k}


def commanded_template_precision(policy: ContourDiffPolicy, ds: CorridorDataset, frames: list[int], k: int) -> dict:
    """Commanded samples started from their own command's noise template (templates=True, the
    checkpoint's t0 and few-step sampler), on the frames whose label shows the command: IoU and
    command accuracy, beside the token alone (default sampler) on the same frames."""
    tok, tpl, hit_tok, hit_tpl, n_fr = [], [], 0, 0, 0
    for n, i in enumerate(frames):
        d = ds[i]
        cmd = COMMANDS[d["command"]]
        fam = family_of(cmd)
        if classify_contour(d["contour"], policy.rig, fam).command != cmd:
            continue
        a = policy.predict(d["image"][None], cmd, k=k, seed=n)[0]
        b = policy.predict(d["image"][None], cmd, k=k, seed=n, templates=True)[0]
        tok.append(_iou(a, d))
        tpl.append(_iou(b, d))
        hit_tok += sum(classify_contour(c, policy.rig, fam).command == cmd for c in a)
        hit_tpl += sum(classify_contour(c, policy.rig, fam).command == cmd for c in b)
        n_fr += 1
    nan = float("nan")
    return {"frames": n_fr, "token_iou": float(np.mean(tok)) if tok else nan,
            "token_command_accuracy": hit_tok / (k * n_fr) if n_fr else nan,
            "token_template_iou": float(np.mean(tpl)) if tpl else nan,
            "token_template_command_accuracy": hit_tpl / (k * n_fr) if n_fr else nan}


def _shape(contour: np.ndarray, rig, H: int) -> dict:
    m = classify_contour(contour, rig, "road")
    g = ground_polygon(contour, rig, 60.0, 2.0)
    return {"command": m.command, "lateral_m": m.lateral_offset_m, "heading_deg": m.heading_change_deg,
            "reach_m": float(g.bounds[2]) if g is not None and not g.is_empty else float("nan"),
            "top_row_px": float((contour[:, 1].min() + 1.0) / 2.0 * H - 0.5)}


def lane_change_shapes(policy: ContourDiffPolicy, ds: CorridorDataset, n_frames: int, k: int) -> dict:
    """Frames whose label shows its lane change: the label's and the commanded samples' shapes."""
    pick = []
    for i in range(len(ds)):
        d = ds[i]
        cmd = COMMANDS[d["command"]]
        if cmd.startswith("change_lane") and classify_contour(d["contour"], policy.rig, "road").command == cmd:
            pick.append(i)
    if n_frames and len(pick) > n_frames:
        pick = [pick[j] for j in np.linspace(0, len(pick) - 1, n_frames).round().astype(int)]
    rows = []
    for i in pick:
        d = ds[i]
        H = d["mask"].shape[0]
        cmd = COMMANDS[d["command"]]
        cs = policy.predict(d["image"][None], cmd, k=k, seed=i)[0]
        row = {"frame": int(i), "command": cmd, "label": _shape(d["contour"], policy.rig, H),
               "samples": [_shape(c, policy.rig, H) for c in cs]}
        if policy.templates is not None:  # the same, each sample from its command's template
            ts = policy.predict(d["image"][None], cmd, k=k, seed=i, templates=True)[0]
            row["template_samples"] = [_shape(c, policy.rig, H) for c in ts]
        rows.append(row)
    def rng(vals):
        v = np.asarray([x for x in vals if np.isfinite(x)])
        return [float(v.min()), float(v.max())] if len(v) else None
    smp = [s for r in rows for s in r["samples"]]
    sign = {r["frame"]: (1.0 if r["command"] == "change_lane_left" else -1.0) for r in rows}
    side = [sign[r["frame"]] * s["lateral_m"] for r in rows for s in r["samples"]]
    return {"frames": len(rows),
            "label_reach_m": rng([r["label"]["reach_m"] for r in rows]),
            "label_top_row_px": rng([r["label"]["top_row_px"] for r in rows]),
            "label_lateral_towards_side_m": rng([sign[r["frame"]] * r["label"]["lateral_m"] for r in rows]),
            "sample_reach_m": rng([s["reach_m"] for s in smp]),
            "sample_top_row_px": rng([s["top_row_px"] for s in smp]),
            "sample_lateral_towards_side_m": rng(side),
            "sample_heading_towards_side_deg": rng([sign[r["frame"]] * s["heading_deg"] for r in rows for s in r["samples"]]),
            "sample_lateral_towards_side_median_m": float(np.median(side)) if side else float("nan"),
            "samples_classified_as_the_command": float(np.mean([s["command"] == r["command"] for r in rows for s in r["samples"]]))
            if rows else float("nan"),
            **({"template_sample_lateral_towards_side_median_m": float(np.median(
                [sign[r["frame"]] * s["lateral_m"] for r in rows for s in r["template_samples"]])),
                "template_samples_classified_as_the_command": float(np.mean(
                    [s["command"] == r["command"] for r in rows for s in r["template_samples"]]))}
               if rows and "template_samples" in rows[0] else {}),
            "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=None, help="ContourDiff checkpoint folder (default: shipped)")
    ap.add_argument("--frames", type=int, default=80)
    ap.add_argument("--k", type=int, default=6)
    ap.add_argument("--schedules", nargs="+", type=parse_schedule, default=[[49, 0]])
    ap.add_argument("--lane-change-frames", type=int, default=20, help="0: skip the lane-change shapes")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=None, help="also write the JSON here (atomically)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    t0 = time.time()
    policy = ContourDiffPolicy.from_checkpoint(args.checkpoint)
    if policy.rig is None:
        print("bench_contour_precision: the checkpoint has no camera rig", file=sys.stderr)
        return 2
    ds = CorridorDataset(args.data, only_valid=True)
    frames = pick_frames(ds, args.frames)
    res = {
        "config": {"data": args.data, "checkpoint": args.checkpoint or "shipped", "frames": len(frames), "k": args.k,
                   "model": policy.meta.get("model"), "scheduler": policy.meta.get("scheduler")},
    }
    res["x0_iou_at_t"], res["noised_label_iou_at_t"] = x0_precision(policy, ds, frames)
    res |= {
        "schedules": {",".join(map(str, s)): sampled_precision(policy, ds, frames, s, args.k) for s in args.schedules},
    }
    if policy.templates is not None:
        res["commanded_templates"] = commanded_template_precision(policy, ds, frames, args.k)
    if args.lane_change_frames:
        res["lane_changes"] = lane_change_shapes(policy, ds, args.lane_change_frames, args.k)
    res["seconds"] = time.time() - t0
    text = json.dumps(res, indent=1)
    if args.out:
        atomic_write_bytes(Path(args.out), lambda f: f.write((text + "\n").encode()))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
