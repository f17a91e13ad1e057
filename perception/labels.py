"""Self-supervised corridor labels from future ego poses (paper §III-A, DESIGN.md "Label").

For a frame at time t:
1. footprints M_{t+k}: the ego's rectangle at each future pose, in the ego frame at t
   (P_t^{t+k} = R(alpha_k) P_{t+k} + c_k, perception.geometry.box_corners);
2. cut in the ground plane at the first future footprint that overlaps another vehicle's
   footprint at t (the paper's code); with a conflict window w > 0 (not the paper's; off by
   default) also at the first future footprint, at time t_k, that another vehicle will reach within
   w seconds after the ego is there (its footprint at a time in [t_k, t_k + w]): a crossing or
   oncoming vehicle the ego would cut in front of. A vehicle driving the ego's way where it reaches
   the ego's path (a follower, also after a merge) does not count;
3. F_t = union of the remaining footprints, projected through the rig (near-plane clipped) -> K_t;
4. cut in the image: every pixel of an obstacle and everything it hides (in its image column, above
   its lowest pixel, i.e. farther away along the same rays) is removed, with a small dilation, so the
   label never covers an obstacle's pixels, not even those of a vehicle beside the path;
5. the connected part nearest the ego (lowest in the image) -> canonical contour (50 points);
   the label mask is that contour rasterised (the same rasteriser as predictions).
Invalid frames keep a reason.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
import shapely

from perception.camera import CameraRig
from perception.contour import N_POINTS, canonical_contour, contour_to_mask, rasterize_ego_polygons
from perception.geometry import box_corners

EGO_LENGTH, EGO_WIDTH = 5.0, 2.0


@dataclass(frozen=True)
class LabelConfig:
    horizon_s: float = 4.0  # future horizon of footprints
    max_distance_m: float = 50.0  # footprints whose centre is farther than this (path length) are dropped
    ego_length_m: float = EGO_LENGTH
    ego_width_m: float = EGO_WIDTH
    obstacle_dilate_px: int = 1
    min_area_px: float = 30.0
    n_points: int = N_POINTS
    # conflict cut (see the module docstring): 0 = the paper's label (other vehicles as they are at t)
    conflict_window_s: float = 0.0
    conflict_range_m: float = 80.0  # vehicles farther than this from the ego at t are not followed
    follower_yaw_rad: float = 0.7854  # another vehicle within this of the ego's heading where both pass: a follower

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Label:
    contour: np.ndarray | None  # (N, 2) float32, normalized image coordinates
    mask: np.ndarray  # (H, W) bool: the rasterised contour (all False when invalid)
    raw_mask: np.ndarray  # (H, W) bool: projected footprints after both cuts, before the contour
    valid: bool
    reason: str
    n_footprints: int  # footprints kept after the ground-plane cut
    cut_at: int  # index of the first footprint overlapping a vehicle (-1: none)


def future_footprints(future_rel: np.ndarray, cfg: LabelConfig, dt: float) -> np.ndarray:
    """future_rel: (K, 3) future ego poses in the ego frame at t (x, y m, yaw rad), sampled every dt s
    starting at t + dt -> (K', 4, 2) footprint corners, ego frame, m, within horizon and distance."""
    fr = np.asarray(future_rel, dtype=np.float64).reshape(-1, 3)
    if not np.isfinite(fr).all():
        raise ValueError("future poses contain NaN/inf")
    k = min(len(fr), int(round(cfg.horizon_s / dt)))
    fr = fr[:k]
    if len(fr):
        path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(fr[:, :2], axis=0), axis=1))])
        path += np.linalg.norm(fr[0, :2])
        fr = fr[path <= cfg.max_distance_m]
    return box_corners(fr, cfg.ego_length_m, cfg.ego_width_m)


def first_overlap(footprints: np.ndarray, obstacles: np.ndarray) -> int:
    """Index of the first footprint (K, 4, 2) that intersects any obstacle (M, 4, 2) (-1: none)."""
    if len(footprints) == 0 or len(obstacles) == 0:
        return -1
    a = shapely.polygons(footprints)
    b = shapely.polygons(obstacles)
    hit = shapely.intersects(a[:, None], b[None, :]).any(1)
    idx = np.nonzero(hit)[0]
    return int(idx[0]) if len(idx) else -1


def conflict_footprints(poses_rel: np.ndarray, sizes: np.ndarray, dt: float,
                        cfg: LabelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Other vehicles' future footprints for the conflict cut.

    poses_rel: (S, M, 3) the poses of M vehicles at t, t + dt, ..., t + (S-1) dt in the ego frame at
    t (x, y m, yaw rad; NaN where a vehicle is gone); sizes: (M, 2) length, width m ->
    (footprints (N, 4, 2) m, times (N,) s after t, headings (N,) rad) of every vehicle within
    conflict_range_m of the ego at t, up to horizon_s + conflict_window_s."""
    P = np.asarray(poses_rel, dtype=np.float64)
    if P.ndim != 3 or P.shape[-1] != 3:
        raise ValueError(f"poses_rel must be (S, M, 3), got {P.shape}")
    S, M = P.shape[:2]
    sz = np.asarray(sizes, dtype=np.float64).reshape(M, 2)
    if S == 0 or M == 0:
        return np.zeros((0, 4, 2)), np.zeros(0), np.zeros(0)
    keep = np.isfinite(P[0, :, 0]) & (np.hypot(P[0, :, 0], P[0, :, 1]) <= cfg.conflict_range_m)
    n_t = min(S, int(round((cfg.horizon_s + cfg.conflict_window_s) / dt)) + 1)
    tt, mm = np.nonzero(np.isfinite(P[:n_t, :, 0]) & keep[None, :])
    if len(tt) == 0:
        return np.zeros((0, 4, 2)), np.zeros(0), np.zeros(0)
    fps = box_corners(P[tt, mm], sz[mm, 0], sz[mm, 1])
    return fps, tt * float(dt), P[tt, mm, 2]


def first_conflict(footprints: np.ndarray, times: np.ndarray, headings: np.ndarray, others: np.ndarray,
                   other_times: np.ndarray, other_headings: np.ndarray, window_s: float,
                   follower_yaw_rad: float = LabelConfig.follower_yaw_rad) -> int:
    """Index of the first ego footprint (K, 4, 2) at times (K,) s with headings (K,) rad that
    overlaps another vehicle's footprint (N, 4, 2) at a time in [t_k, t_k + window_s], where that
    vehicle does not drive the ego's way there (headings more than follower_yaw_rad apart: crossing
    or oncoming; one driving the same way reaches the spot behind the ego, a follower) (-1: none)."""
    if len(footprints) == 0 or len(others) == 0 or window_s <= 0:
        return -1
    tree = shapely.STRtree(shapely.polygons(others))
    k_idx, o_idx = tree.query(shapely.polygons(footprints), predicate="intersects")
    if len(k_idx) == 0:
        return -1
    lag = np.asarray(other_times)[o_idx] - np.asarray(times)[k_idx]
    dh = np.asarray(other_headings)[o_idx] - np.asarray(headings)[k_idx]
    dh = np.abs((dh + np.pi) % (2 * np.pi) - np.pi)
    hit = k_idx[(lag >= -1e-9) & (lag <= window_s + 1e-9) & (dh > follower_yaw_rad)]
    return int(hit.min()) if len(hit) else -1


def occlusion_shadow(obstacle_mask: np.ndarray, dilate_px: int = 1) -> np.ndarray:
    """(H, W) bool -> (H, W) bool: obstacle pixels and every pixel above one in the same column."""
    m = obstacle_mask.astype(np.uint8)
    if dilate_px > 0:
        m = cv2.dilate(m, np.ones((2 * dilate_px + 1, 2 * dilate_px + 1), np.uint8))
    return np.flip(np.maximum.accumulate(np.flip(m, 0), axis=0), 0).astype(bool)


def nearest_component(mask: np.ndarray) -> np.ndarray:
    """Keep the 8-connected component of `mask` that reaches lowest in the image (nearest the ego);
    ties go to the larger one."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if n <= 2:
        return mask.astype(bool)
    bottoms = stats[1:, cv2.CC_STAT_TOP] + stats[1:, cv2.CC_STAT_HEIGHT]
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = 1 + int(np.lexsort((areas, bottoms))[-1])
    return lab == best


def make_label(rig: CameraRig, future_rel: np.ndarray, obstacle_footprints: np.ndarray,
               obstacle_mask: np.ndarray, dt: float, cfg: LabelConfig = LabelConfig(),
               others_future: tuple[np.ndarray, np.ndarray] | None = None) -> Label:
    """The paper's label for one frame.

    future_rel: (K, 3) future ego poses, ego frame at t (x, y m, yaw rad), every dt s from t + dt.
    obstacle_footprints: (M, 4, 2) other vehicles' corners at t, ego frame, m.
    obstacle_mask: (H, W) bool, the rig image's vehicle pixels.
    others_future: (poses (S, M', 3), sizes (M', 2)) the other vehicles from t on, every dt s, ego
    frame at t (see conflict_footprints); used when cfg.conflict_window_s > 0, and then required.
    """
    H, W = rig.height, rig.width
    om = np.asarray(obstacle_mask, dtype=bool)
    if om.shape != (H, W):
        raise ValueError(f"obstacle_mask has shape {om.shape}, the rig's image is {(H, W)}")
    empty = np.zeros((H, W), bool)
    fps = future_footprints(future_rel, cfg, dt)
    if len(fps) == 0:
        return Label(None, empty, empty, False, "no_future", 0, -1)
    obs = np.asarray(obstacle_footprints, dtype=np.float64).reshape(-1, 4, 2)
    cut = first_overlap(fps, obs)
    if cfg.conflict_window_s > 0:
        if others_future is None:
            raise ValueError("LabelConfig.conflict_window_s > 0 needs others_future (the other vehicles' future poses)")
        o_fps, o_t, o_h = conflict_footprints(others_future[0], others_future[1], dt, cfg)
        fr = np.asarray(future_rel, dtype=np.float64).reshape(-1, 3)[:len(fps)]
        c = first_conflict(fps, dt * np.arange(1, len(fps) + 1), fr[:, 2], o_fps, o_t, o_h,
                           cfg.conflict_window_s, cfg.follower_yaw_rad)
        if c >= 0 and (cut < 0 or c < cut):
            cut = c
    kept = fps if cut < 0 else fps[:cut]
    if len(kept) == 0:
        return Label(None, empty, empty, False, "obstacle_at_start", 0, cut)
    raw = rasterize_ego_polygons(rig, list(kept))
    if not raw.any():
        return Label(None, empty, raw, False, "footprint_not_visible", len(kept), cut)
    raw &= ~occlusion_shadow(om, cfg.obstacle_dilate_px)
    if not raw.any():
        return Label(None, empty, raw, False, "hidden_by_obstacle", len(kept), cut)
    raw = nearest_component(raw)
    res = canonical_contour(raw, cfg.n_points, cfg.min_area_px)
    if not res.valid:
        return Label(None, empty, raw, False, res.reason, len(kept), cut)
    return Label(res.contour, contour_to_mask(res.contour, H, W), raw, True, "ok", len(kept), cut)
