"""ContourDiff sampling speed and quality: 6 corridors for one image, full DDPM vs the default sampler.

    python benchmarks/bench_sampling.py --data DIR [--checkpoint CKPT] [--frames 100] [--repeats 30] [--threads 2] [--torch-kernels]

Prints one JSON object: ms_ddpm / ms_default (median wall-clock ms to produce 6 corridors for one
image, the image encoder included, after warm-up), their p95, and the IoU of each sampler (mean
over the 6 samples, unconditioned) on `--frames` valid frames of DIR. Torch threads: 2 (the
machine's two cores, as `plan()` uses them) unless --threads says otherwise; on this VM one thread
was as fast in its fast states and up to 1.5x slower in its slow ones. --torch-kernels: torch's
default CPU kernels instead of the policy's oneDNN ones (SamplingConfig.fast_inference).
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from perception.data import CorridorDataset
from perception.metrics import contours_to_masks, iou_over_samples
from perception.policy import ContourDiffPolicy


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--data", required=True)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--torch-kernels", action="store_true", help="torch's default kernels (fast_inference off)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pol = ContourDiffPolicy.from_checkpoint(args.checkpoint)
    if args.torch_kernels:
        from dataclasses import replace

        pol.sampling = replace(pol.sampling, fast_inference=False)
    ds = CorridorDataset(args.data, only_valid=True)
    idx = np.linspace(0, len(ds) - 1, min(args.frames, len(ds))).round().astype(int)
    H, W = pol.rig.height, pol.rig.width
    s = pol.sampling
    samplers = {"ddpm": dict(sampler="ddpm"), "default": dict(sampler=s.sampler, steps=s.steps)}
    out = {"benchmark": "sampling", "k": 6, "threads": args.threads, "frames": len(idx), "data": args.data,
           "sampling_config": s.to_dict(), "checkpoint_step": pol.meta.get("step"),
           "prediction_type": pol.scheduler_config.prediction_type}
    img0 = ds[int(idx[0])]["image"]
    for name, kw in samplers.items():
        for _ in range(3):
            pol.predict(img0, None, k=6, **kw)
        ts = []
        for r in range(args.repeats):
            t0 = time.perf_counter()
            pol.predict(img0, None, k=6, seed=r, **kw)
            ts.append((time.perf_counter() - t0) * 1e3)
        ious = []
        for i in idx:
            d = ds[int(i)]
            cs = pol.predict(d["image"], None, k=6, seed=int(i), **kw)
            ious.append(iou_over_samples(contours_to_masks(cs[0], H, W), d["mask"])[0])
        out[f"ms_{name}"] = float(np.median(ts))
        out[f"ms_{name}_p95"] = float(np.percentile(ts, 95))
        out[f"iou_{name}"] = float(np.mean(ious))
    out["iou_gap_default_vs_ddpm"] = out["iou_ddpm"] - out["iou_default"]
    print(json.dumps(out, sort_keys=True))


if __name__ == "__main__":
    main()
