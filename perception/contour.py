"""Masks, polygons and the canonical contour (DESIGN.md).

Normalized image coordinates follow F.grid_sample(align_corners=False):
u_n = (u + 0.5) / W * 2 - 1, v_n = (v + 0.5) / H * 2 - 1, with pixel centres at integers.
Every mask in the project (labels, predictions, metrics) is rasterised by `fill_polygons`
(vertices rounded to the nearest pixel, cv2.fillPoly), so labels and predictions compare fairly.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from perception.camera import NEAR_PLANE_M, CameraRig

N_POINTS = 50


def to_normalized(pixels: np.ndarray, height: int, width: int) -> np.ndarray:
    """pixels (..., 2) (u, v) -> normalized (..., 2) in [-1, 1]."""
    p = np.asarray(pixels, dtype=np.float64)
    return np.stack([(p[..., 0] + 0.5) / width * 2 - 1, (p[..., 1] + 0.5) / height * 2 - 1], -1)


def to_pixels(normalized: np.ndarray, height: int, width: int) -> np.ndarray:
    """normalized (..., 2) -> pixels (..., 2) (u, v)."""
    p = np.asarray(normalized, dtype=np.float64)
    return np.stack([(p[..., 0] + 1) * width / 2 - 0.5, (p[..., 1] + 1) * height / 2 - 0.5], -1)


def fill_polygons(polygons_px, height: int, width: int, mask: np.ndarray | None = None) -> np.ndarray:
    """Fill polygons given in pixels (each (K, 2), K >= 3) into a bool (H, W) mask.

    Vertices are rounded to the nearest pixel (not truncated). Polygons may extend past the image.
    """
    out = np.zeros((height, width), np.uint8) if mask is None else mask.astype(np.uint8)
    pts = []
    for p in polygons_px:
        p = np.asarray(p, dtype=np.float64)
        if len(p) >= 3 and np.isfinite(p).all():
            pts.append(np.clip(np.rint(p), -1e6, 1e6).astype(np.int32))
    for p in pts:  # one call per polygon: fillPoly would XOR overlapping polygons' winding
        cv2.fillPoly(out, [p], 1)
    return out.astype(bool)


def clip_polygon_near(poly_cam: np.ndarray, near: float = NEAR_PLANE_M) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon (K, 3) in the camera frame to z >= near -> (M, 3)."""
    poly = np.asarray(poly_cam, dtype=np.float64)
    z = poly[:, 2]
    if (z >= near).all():
        return poly
    if (z < near).all():
        return poly[:0]
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= near, b[2] >= near
        if ina:
            out.append(a)
        if ina != inb:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.asarray(out)


def project_polygon(rig: CameraRig, polygon_ego: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """A planar polygon (K, 2) on the ground or (K, 3) in the ego frame, m -> [(camera index,
    pixel polygon (M, 2) in that camera's own image)], clipped to the near plane of each camera."""
    poly = np.asarray(polygon_ego, dtype=np.float64)
    if poly.shape[-1] == 2:
        poly = np.concatenate([poly, np.zeros((len(poly), 1))], 1)
    out = []
    for i, cam in enumerate(rig.cameras):
        pc = clip_polygon_near(cam.ego_to_camera(poly))
        if len(pc) >= 3:
            out.append((i, cam.camera_to_pixels(pc)))
    return out


def rasterize_ego_polygons(rig: CameraRig, polygons_ego) -> np.ndarray:
    """Union of ego-frame polygons ((K, 2) on the ground or (K, 3)) as seen by the rig -> (H, W) bool."""
    per_cam: list[list[np.ndarray]] = [[] for _ in rig.cameras]
    for poly in polygons_ego:
        for i, px in project_polygon(rig, poly):
            per_cam[i].append(px)
    parts = [fill_polygons(p, cam.intrinsics.height, cam.intrinsics.width)
             for p, cam in zip(per_cam, rig.cameras)]
    return np.concatenate(parts, axis=1)


@dataclass(frozen=True)
class ContourResult:
    contour: np.ndarray | None  # (N, 2) normalized, float32, or None
    valid: bool
    reason: str  # "ok" or why not


def _resample_closed(poly: np.ndarray, n: int, start: np.ndarray) -> np.ndarray:
    """Resample a closed polyline (K, 2) to n points equally spaced by arc length, starting at the
    point of the polyline nearest `start` (2,)."""
    nxt = np.roll(poly, -1, axis=0)
    seg = nxt - poly
    seglen = np.linalg.norm(seg, axis=1)
    # nearest point on each segment to `start`
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.clip(np.einsum("ij,ij->i", start - poly, seg) / np.maximum(seglen ** 2, 1e-12), 0, 1)
    near = poly + t[:, None] * seg
    j = int(np.argmin(np.linalg.norm(near - start, axis=1)))
    cum = np.concatenate([[0.0], np.cumsum(seglen)])
    total = cum[-1]
    s0 = cum[j] + t[j] * seglen[j]
    s = (s0 + np.arange(n) * total / n) % total
    k = np.clip(np.searchsorted(cum, s, side="right") - 1, 0, len(poly) - 1)
    frac = (s - cum[k]) / np.maximum(seglen[k], 1e-12)
    return poly[k] + frac[:, None] * seg[k]


def canonical_contour(mask: np.ndarray, n: int = N_POINTS, min_area_px: float = 20.0) -> ContourResult:
    """Canonical contour of a (H, W) bool mask (DESIGN.md): the largest external contour by area,
    resampled to n points equally spaced by arc length, no repeated closing point, oriented with a
    positive shoelace area in (u, v) (clockwise as seen on screen), starting at the point nearest
    the bottom centre of the image. Returns normalized coordinates (N, 2) float32."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {m.shape}")
    H, W = m.shape
    if not m.any():
        return ContourResult(None, False, "empty_mask")
    cs, _ = cv2.findContours(m.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    if not cs:
        return ContourResult(None, False, "no_contour")
    c = max(cs, key=cv2.contourArea)
    area = cv2.contourArea(c)
    if area < min_area_px:
        return ContourResult(None, False, "too_small")
    poly = c[:, 0, :].astype(np.float64)
    if len(poly) < 3:
        return ContourResult(None, False, "degenerate")
    x, y = poly[:, 0], poly[:, 1]
    if (x * np.roll(y, -1) - np.roll(x, -1) * y).sum() < 0:
        poly = poly[::-1]
    pts = _resample_closed(poly, n, np.array([(W - 1) / 2.0, H - 1.0]))
    return ContourResult(to_normalized(pts, H, W).astype(np.float32), True, "ok")


def contour_to_mask(contour: np.ndarray, height: int, width: int) -> np.ndarray:
    """Normalized contour (N, 2) -> (H, W) bool mask, rasterised like every label (fill_polygons)."""
    c = np.asarray(contour, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"contour must be (N, 2), got shape {c.shape}")
    if not np.isfinite(c).all():
        return np.zeros((height, width), bool)
    return fill_polygons([to_pixels(c, height, width)], height, width)
