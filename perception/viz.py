"""Pictures of logged frames with their labels overlaid.

    python -m perception.viz --data DIR --out grid.png [--frames 12] [--seed 0]

Each tile: the rig image, the label mask tinted green, its 50-point contour (start point marked),
obstacle pixels tinted red, the command and scenario; invalid frames show their reason.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import cv2
import numpy as np

from perception.commands import command_name
from perception.contour import to_pixels


def overlay(image: np.ndarray, mask: np.ndarray | None = None, contours=(), obstacle_mask: np.ndarray | None = None,
            text: str = "", scale: int = 2, colours=((40, 255, 40),)) -> np.ndarray:
    """A (H*scale, W*scale, 3) uint8 RGB picture: image, tinted mask/obstacles, contours (normalized)."""
    img = image.astype(np.float32).copy()
    H, W = image.shape[:2]
    if obstacle_mask is not None:
        img[obstacle_mask] = 0.5 * img[obstacle_mask] + 0.5 * np.array([255, 40, 40])
    if mask is not None:
        img[mask] = 0.6 * img[mask] + 0.4 * np.array([40, 255, 40])
    out = cv2.resize(np.clip(img, 0, 255).astype(np.uint8), (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)
    for k, c in enumerate(contours):
        if c is None or not np.isfinite(c).all():
            continue
        px = (to_pixels(np.asarray(c), H, W) + 0.5) * scale - 0.5
        col = tuple(int(x) for x in colours[k % len(colours)])
        cv2.polylines(out, [np.rint(px * 4).astype(np.int32)], True, col, 1, cv2.LINE_AA, shift=2)
        cv2.circle(out, tuple(int(round(v)) for v in px[0]), 3, (255, 255, 0), -1)
    if text:
        cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
        cv2.putText(out, text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def grid(tiles: list[np.ndarray], cols: int = 2) -> np.ndarray:
    h, w = tiles[0].shape[:2]
    rows = (len(tiles) + cols - 1) // cols
    out = np.full((rows * (h + 4), cols * (w + 4), 3), 255, np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        out[r * (h + 4):r * (h + 4) + h, c * (w + 4):c * (w + 4) + w] = t
    return out


def dataset_grid(data_dir: str, n: int = 12, seed: int = 0, cols: int = 2) -> np.ndarray:
    """A grid of n frames of the dataset, spread over commands (seeded)."""
    from perception.data import CorridorDataset

    ds = CorridorDataset(data_dir)
    rng = np.random.default_rng(seed)
    by_cmd: dict[int, list[int]] = {}
    for i, (e, t) in enumerate(ds.index):
        by_cmd.setdefault(ds.meta[e]["command"], []).append(i)
    picks: list[int] = []
    keys = sorted(by_cmd)
    while len(picks) < min(n, len(ds)):
        for k in keys:
            if len(picks) < n and by_cmd[k]:
                picks.append(by_cmd[k].pop(int(rng.integers(len(by_cmd[k])))))
    tiles = []
    for i in picks:
        d = ds[i]
        txt = f"{command_name(d['command'])} | {d['scenario']} | ep {d['episode']} t {d['frame']}"
        if not d["valid"]:
            txt += f" | INVALID: {d['reason']}"
        tiles.append(overlay(d["image"], d["mask"], [d["contour"]] if d["valid"] else [], d["obstacle_mask"], txt))
    return grid(tiles, cols)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m perception.viz", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--cols", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    if args.frames <= 0:
        print("viz: error: --frames must be positive", file=sys.stderr)
        return 2
    try:
        img = dataset_grid(args.data, args.frames, args.seed, args.cols)
    except FileNotFoundError as e:
        print(f"viz: error: {e}", file=sys.stderr)
        return 2
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), img[..., ::-1]):
        print(f"viz: error: could not write {args.out}", file=sys.stderr)
        return 2
    print(f"wrote {args.out} ({len(img)} px tall)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
