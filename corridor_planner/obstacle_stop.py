"""The obstacle stop line: a corridor ends before the first place where the car would meet an
obstacle that the image shows.

This is the label's own rule (perception.labels: the future footprints are cut at the first one
that overlaps another vehicle, and nothing an obstacle hides is kept) applied to a candidate
corridor at planning time, with the obstacles taken from an obstacle mask of the image (at
deployment the model's obstacle head, `ContourDiffPolicy.predict(..., return_obstacles=True)`;
in tests and with ground truth, the simulator's mask). The diffusion samples learn that rule from
the labels but miss it in scenes the training data rarely shows (a car turning left in front of
an oncoming one); the mask is a second, direct look at the same pixels.

The car's footprint (vehicle_length x vehicle_width) is placed at stations every `step_m` along the
corridor's centre line (the vehicle's centre at arc length s, heading the centre line's) and sampled
on a grid of ground points. A station is *covered* when at least `cover_fraction` of its visible
sample points project onto obstacle pixels (a point on the ground that a vehicle occupies or hides
projects onto the vehicle's pixels, so this is "overlaps or is hidden by an obstacle"). The stop
line is `margin_m` (plus `margin_px` image rows' worth of ground at that range) before the nearest
covered sample point of the first covered station (its arc length along the path), in the front-bumper arc length that the MPC's `usable_length` uses
(`corridor_planner.modes.capped`).

Frames and units: ego frame (ISO 8855: x forward, y left), metres; the mask is the stitched rig
image's (H, W) bool.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from perception.camera import CameraRig
from perception.labels import EGO_LENGTH, EGO_WIDTH

__all__ = ["ObstacleStopConfig", "obstacle_stop_lengths"]


@dataclass(frozen=True)
class ObstacleStopConfig:
    enabled: bool = True  # plan() uses the model's obstacle head when the checkpoint has one
    threshold: float | None = None  # the head's probability threshold for the mask (None: the head's own)
    step_m: float = 1.0  # station spacing along the centre line
    cover_fraction: float = 0.25  # share of a footprint's visible points on obstacle pixels that covers it
    margin_m: float = 1.0  # the stop line lies this far before the nearest covered point ...
    # ... plus this many image rows' worth of ground at its range d (d^2 / (f h): f the focal
    # length in px, h the camera height; 2.2 m at 20 m for the default rig): a mask is only as exact
    # as its pixels, and far away one row spans metres
    margin_px: float = 1.0
    min_visible_points: int = 4  # stations with fewer visible sample points are not judged
    grid_length: int = 5  # sample points along the footprint
    grid_width: int = 3  # ... and across it
    vehicle_length_m: float = EGO_LENGTH
    vehicle_width_m: float = EGO_WIDTH
    max_range_m: float = 60.0  # stations beyond this arc length are not judged (a few pixels far away)
    # in these planner contexts the tested footprint is widened by side_margin_m on each side (and
    # lengthened by as much ahead): a vehicle about to enter the path, not only one in it, stops
    # the car (crossing traffic at a junction); on a multi-lane road a margin would stop it for the
    # cars in the next lane
    side_margin_m: float = 0.0
    side_margin_contexts: tuple[str, ...] = ("intersection",)

    def to_dict(self) -> dict:
        return asdict(self)


def _grid(cfg: ObstacleStopConfig, margin: float = 0.0) -> np.ndarray:
    """(G, 2) sample offsets inside the footprint (widened by `margin` each side and ahead),
    vehicle frame (x forward, y left), m."""
    hl, hw = 0.5 * cfg.vehicle_length_m, 0.5 * cfg.vehicle_width_m
    # the footprint's own spacing, continued into the margin
    dx, dy = cfg.vehicle_length_m / (cfg.grid_length + 1), cfg.vehicle_width_m / (cfg.grid_width + 1)
    nx, ny = int(np.ceil(margin / dx - 1e-9)), int(np.ceil(margin / dy - 1e-9))
    xs = -hl + dx * np.arange(1, cfg.grid_length + 1 + nx)
    ys = -hw + dy * np.arange(1 - ny, cfg.grid_width + 1 + ny)
    return np.stack(np.meshgrid(xs, ys, indexing="ij"), -1).reshape(-1, 2)


def obstacle_stop_lengths(corridors, obstacle_mask: np.ndarray, rig: CameraRig,
                          cfg: ObstacleStopConfig = ObstacleStopConfig(), context: str | None = None) -> list[float | None]:
    """Per corridor (corridor_planner.corridor.Corridor, or None): the stop line (front-bumper arc
    length, m) before the first covered station up to its usable length, or None when no station
    is covered (or no corridor). obstacle_mask: (H, W) bool, the rig's stitched image; context:
    the planner's ("intersection", ...), which decides whether `side_margin_m` applies."""
    om = np.asarray(obstacle_mask)
    if om.ndim != 2 or om.shape != (rig.height, rig.width):
        raise ValueError(f"obstacle_mask must be the rig's (H, W) = {(rig.height, rig.width)}, got {om.shape}")
    if om.dtype != bool:
        raise ValueError(f"obstacle_mask must be bool (threshold a probability map first), got dtype {om.dtype}")
    out: list[float | None] = [None] * len(corridors)
    if not om.any():
        return out
    grid = _grid(cfg, cfg.side_margin_m if context in cfg.side_margin_contexts else 0.0)
    G = len(grid)
    pts, owner, stations = [], [], []
    for i, cor in enumerate(corridors):
        if cor is None or len(cor.s) < 2:
            continue
        end = min(float(cor.usable_length), float(cor.s[-1]), cfg.max_range_m)
        s = np.arange(0.0, end + 1e-9, cfg.step_m)
        if len(s) == 0:
            continue
        q = cor.interp(s)
        c, sn = np.cos(q["heading"]), np.sin(q["heading"])
        px = q["centre"][:, None, 0] + c[:, None] * grid[None, :, 0] - sn[:, None] * grid[None, :, 1]
        py = q["centre"][:, None, 1] + sn[:, None] * grid[None, :, 0] + c[:, None] * grid[None, :, 1]
        pts.append(np.stack([px, py], -1).reshape(-1, 2))
        owner.append(np.full(len(s), i))
        stations.append(s)
    if not pts:
        return out
    P = np.concatenate(pts)
    uv, ok = rig.project(P)
    H, W = om.shape
    u = np.rint(np.nan_to_num(uv[:, 0], nan=-1.0)).astype(np.int64)
    v = np.rint(np.nan_to_num(uv[:, 1], nan=-1.0)).astype(np.int64)
    ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
    hit = np.zeros(len(P), bool)
    hit[ok] = om[v[ok], u[ok]]
    ok, hit = ok.reshape(-1, G), hit.reshape(-1, G)
    n_vis, n_hit = ok.sum(1), hit.sum(1)
    # a widened footprint needs as many covered points as the footprint alone would
    need = cfg.cover_fraction * np.maximum(n_vis, 1) * (cfg.grid_length * cfg.grid_width) / G
    covered = (n_vis >= cfg.min_visible_points) & (n_hit >= need)
    owner_all, s_all = np.concatenate(owner), np.concatenate(stations)
    f = max(c.intrinsics.fy for c in rig.cameras)
    h_cam = max(min(c.mount.z for c in rig.cameras), 0.1)
    for i in np.unique(owner_all[covered]):
        k = np.nonzero(covered & (owner_all == i))[0][0]
        j = int(np.argmin(np.where(hit[k], grid[:, 0], np.inf)))
        first = float(s_all[k] + grid[j, 0])  # the nearest covered point, along the path
        d = float(np.hypot(*P[k * G + j]))  # its range: one pixel row there spans ~ d^2 / (f h) metres
        out[int(i)] = max(0.0, first - cfg.margin_m - cfg.margin_px * d * d / (f * h_cam))
    return out
