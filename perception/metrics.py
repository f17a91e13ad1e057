"""The metrics of every table (DESIGN.md "Metrics"). Masks are (H, W) bool in the rig image.

- IoU: |pred & gt| / |pred | gt| (1.0 when both are empty); per image the mean over K samples
  (the paper's number) and the best of K.
- obstacle overlap: |pred & obstacles| / |pred|; off-road overlap: |pred & ~road| / |pred|;
  both 0 for an empty prediction (empty predictions are counted separately by callers).
- directional deviation: a sample's centre line is the mean column of its pixels in each image row;
  its direction is the angle (degrees) of the segment from its first (lowest) to its last (highest)
  point, 90 = straight up the image, > 90 = to the left; per image the mean, std and extent
  (max - min) over the samples.
Predicted contours are rasterised with perception.contour.contour_to_mask, like the labels.
"""
from __future__ import annotations

import math

import numpy as np

from perception.contour import contour_to_mask


def _check(a: np.ndarray, b: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape:
        raise ValueError(f"{what}: shapes differ, {a.shape} vs {b.shape}")
    return a, b


def iou(pred: np.ndarray, gt: np.ndarray) -> float:
    pred, gt = _check(pred, gt, "iou")
    union = np.logical_or(pred, gt).sum()
    if union == 0:
        return 1.0
    return float(np.logical_and(pred, gt).sum() / union)


def iou_over_samples(preds: np.ndarray, gt: np.ndarray) -> tuple[float, float]:
    """preds: (K, H, W) bool samples for one image -> (mean IoU over K, best-of-K IoU)."""
    vals = [iou(p, gt) for p in np.asarray(preds, dtype=bool)]
    if not vals:
        raise ValueError("iou_over_samples needs at least one sample")
    return float(np.mean(vals)), float(np.max(vals))


def obstacle_overlap(pred: np.ndarray, obstacle_mask: np.ndarray) -> float:
    pred, obs = _check(pred, obstacle_mask, "obstacle_overlap")
    n = pred.sum()
    return 0.0 if n == 0 else float(np.logical_and(pred, obs).sum() / n)


def offroad_overlap(pred: np.ndarray, road_mask: np.ndarray) -> float:
    pred, road = _check(pred, road_mask, "offroad_overlap")
    n = pred.sum()
    return 0.0 if n == 0 else float(np.logical_and(pred, ~road).sum() / n)


def centre_line(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (R, 2) pixels (u, v): the mean column of each non-empty row, bottom row first."""
    m = np.asarray(mask, dtype=bool)
    rows = np.nonzero(m.any(1))[0][::-1]
    if len(rows) == 0:
        return np.zeros((0, 2))
    cols = np.arange(m.shape[1], dtype=np.float64)
    u = (m[rows] * cols).sum(1) / m[rows].sum(1)
    return np.stack([u, rows.astype(np.float64)], 1)


def direction_deg(mask: np.ndarray) -> float:
    """Angle of the centre line's first-to-last segment, degrees (90 = straight ahead); NaN if < 2 rows."""
    c = centre_line(mask)
    if len(c) < 2:
        return float("nan")
    du, dv = c[-1, 0] - c[0, 0], c[0, 1] - c[-1, 1]
    return math.degrees(math.atan2(dv, du))


def directional_deviation(masks: np.ndarray) -> dict[str, float]:
    """masks: (K, H, W) samples of one image -> {'dd_mean', 'dd_std', 'dd_extent'} in degrees
    (NaN when fewer than one sample has a direction)."""
    a = np.array([direction_deg(m) for m in np.asarray(masks, dtype=bool)])
    a = a[np.isfinite(a)]
    if len(a) == 0:
        return {"dd_mean": float("nan"), "dd_std": float("nan"), "dd_extent": float("nan")}
    return {"dd_mean": float(a.mean()), "dd_std": float(a.std()), "dd_extent": float(a.max() - a.min())}


def contours_to_masks(contours: np.ndarray, height: int, width: int) -> np.ndarray:
    """(K, N, 2) normalized contours -> (K, H, W) bool, rasterised like the labels."""
    return np.stack([contour_to_mask(c, height, width) for c in np.asarray(contours)], 0)


def image_metrics(pred_masks: np.ndarray, gt: np.ndarray, obstacle_mask: np.ndarray,
                  road_mask: np.ndarray) -> dict[str, float]:
    """All per-image figures for K predicted masks (K, H, W) against one label."""
    preds = np.asarray(pred_masks, dtype=bool)
    m, b = iou_over_samples(preds, gt)
    out = {
        "iou": m,
        "best_of_k_iou": b,
        "obstacle_overlap": float(np.mean([obstacle_overlap(p, obstacle_mask) for p in preds])),
        "offroad_overlap": float(np.mean([offroad_overlap(p, road_mask) for p in preds])),
        "empty": int(sum(int(not p.any()) for p in preds)),
    }
    out.update(directional_deviation(preds))
    return out
