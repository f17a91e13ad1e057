"""Moving obstacles from successive obstacle masks: a crossing-traffic stop line.

The obstacle stop line (corridor_planner.obstacle_stop) stops a corridor at a vehicle that is in
it *now*. At a junction the dangerous vehicle is the one about to enter it: a car from the left
crossing the exit lane of a right turn, an oncoming car on a left turn. One image does not show
speed; two do. `ObstacleTracker` follows the obstacle mask's blobs across planning calls:

1. detections: the mask's connected components (OpenCV, 8-connected, at least `min_pixels`);
   each component's bottom edge (the lowest pixel of each of its columns, at the pixel's lower
   border) is back-projected onto the ground (perception.camera.CameraRig.backproject) and the
   median of those points within `max_range_m` is the detection: a point on the vehicle's near
   side, ego frame (m). The bottom edge is where a vehicle meets the ground, so its back-projection
   is the vehicle's position, not the ground behind it;
2. tracks are carried into the current ego frame by the odometry (dx, dy, dyaw: the current pose
   in the previous call's ego frame) and matched to detections greedily, nearest first, within
   `gate_m` of their predicted position; unmatched detections start tracks, tracks unmatched for
   more than `max_missed` calls are dropped;
3. a track's velocity (over the ground: the odometry is compensated) is the least-squares slope
   of its last `history` positions against time, once it has `min_hits` of them.

`crossing_stop_lengths` then predicts each moving track (speed >= `min_speed_mps`) at constant
velocity over `horizon_s` and stops a candidate corridor `margin_m` before the first centre-line
point (within its usable length) that a predicted position comes within `clearance_m` of. It is
time-agnostic on purpose: where the car and the obstacle would *both* be is uncertain with one
camera's range resolution (one pixel row spans ~2 m at 20 m), so the car yields to anything whose
next `horizon_s` seconds cross its path.

Frames and units: ego frame (ISO 8855: x forward, y left), metres, seconds; the mask is the
stitched rig image's (H, W) bool.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from perception.camera import CameraRig
from perception.geometry import world_to_ego

__all__ = ["ObstacleTrackConfig", "ObstacleTracker", "Track", "detect_obstacles", "crossing_stop_lengths"]


@dataclass(frozen=True)
class ObstacleTrackConfig:
    enabled: bool = False
    contexts: tuple[str, ...] = ("intersection",)  # planner contexts in which tracks stop corridors
    min_pixels: int = 6  # smaller mask components are not detections
    max_range_m: float = 35.0  # detections farther than this (horizontal, from the ego) are ignored
    gate_m: float = 3.0  # a detection matches a track within this of its predicted position
    max_missed: int = 2  # calls a track survives without a detection
    history: int = 6  # positions in the velocity fit
    min_hits: int = 3  # positions a track needs before it has a velocity
    min_speed_mps: float = 1.5  # slower tracks are not predicted (the obstacle stop line has them)
    max_speed_mps: float = 25.0  # faster estimates are noise and are not predicted
    horizon_s: float = 3.0  # prediction horizon
    step_s: float = 0.25  # prediction step
    # a predicted position this close to the centre line blocks it: the ego's half width, an
    # obstacle's (the detection is the middle of its near side) and 0.3 m
    clearance_m: float = 2.3
    margin_m: float = 2.0  # the stop line lies this far (front-bumper arc length) before the block

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Track:
    """One followed obstacle: its positions (ego frame of the current call, m) and their times (s,
    the tracker's clock), newest last; velocity (2,) m/s over the ground or None."""

    id: int
    times: list[float] = field(default_factory=list)
    points: list[np.ndarray] = field(default_factory=list)
    missed: int = 0
    velocity: np.ndarray | None = None

    @property
    def position(self) -> np.ndarray:
        return self.points[-1]


def detect_obstacles(mask: np.ndarray, rig: CameraRig, cfg: ObstacleTrackConfig = ObstacleTrackConfig()) -> np.ndarray:
    """(D, 2) detections, ego frame (m): per connected component of the (H, W) bool mask, the median
    ground point of its bottom edge (see the module docstring)."""
    m = np.asarray(mask)
    if m.ndim != 2 or m.shape != (rig.height, rig.width) or m.dtype != bool:
        raise ValueError(f"mask must be bool of the rig's (H, W) = {(rig.height, rig.width)}, got "
                         f"{m.dtype} {m.shape}")
    if not m.any():
        return np.zeros((0, 2))
    n, lab, stats, _ = cv2.connectedComponentsWithStats(m.astype(np.uint8), connectivity=8)
    keep = [i for i in range(1, n) if stats[i, cv2.CC_STAT_AREA] >= cfg.min_pixels]
    if not keep:
        return np.zeros((0, 2))
    H = m.shape[0]
    rows = np.arange(H)[:, None]
    pix, owner = [], []
    for i in keep:
        comp = lab == i
        cols = np.nonzero(comp.any(0))[0]
        bottom = np.max(np.where(comp[:, cols], rows, -1), axis=0)
        # pixel (column centre, lower border of the lowest pixel), stitched-image pixel coordinates
        pix.append(np.stack([cols.astype(np.float64), bottom + 0.5], 1))
        owner.append(np.full(len(cols), i))
    px, own = np.concatenate(pix), np.concatenate(owner)
    g, ok = rig.backproject(px, max_range=cfg.max_range_m, clip=False)
    ok &= np.isfinite(g).all(1)
    ok[ok] &= np.hypot(g[ok, 0], g[ok, 1]) <= cfg.max_range_m
    out = [np.median(g[ok & (own == i)], axis=0) for i in keep if (ok & (own == i)).any()]
    return np.array(out).reshape(-1, 2)


class ObstacleTracker:
    """Tracks of the obstacle mask's blobs across planning calls (see the module docstring)."""

    def __init__(self, cfg: ObstacleTrackConfig = ObstacleTrackConfig()):
        self.cfg = cfg
        self.tracks: list[Track] = []
        self.time = 0.0
        self._next_id = 0

    def reset(self):
        self.tracks = []
        self.time = 0.0

    def update(self, detections: np.ndarray, motion, elapsed_s: float) -> list[Track]:
        """Advance by elapsed_s (s), carry the tracks by motion (None: odometry unknown, the tracks
        are dropped) and fold in this call's detections (D, 2), ego frame, m. Returns the tracks."""
        cfg = self.cfg
        if motion is None:
            self.tracks = []
        self.time += float(elapsed_s)
        for tr in self.tracks:  # the previous call's ego frame -> this one (motion: the pose in it)
            tr.points = list(world_to_ego(np.array(tr.points), motion))
        det = np.asarray(detections, float).reshape(-1, 2)
        pred = np.array([tr.position + (0.0 if tr.velocity is None else tr.velocity * elapsed_s)
                         for tr in self.tracks]).reshape(-1, 2)
        used_t, used_d = set(), set()
        if len(det) and len(pred):
            dist = np.linalg.norm(pred[:, None] - det[None], axis=2)
            for flat in np.argsort(dist, axis=None):
                ti, di = np.unravel_index(flat, dist.shape)
                if dist[ti, di] > cfg.gate_m:
                    break
                if ti in used_t or di in used_d:
                    continue
                used_t.add(ti), used_d.add(di)
                tr = self.tracks[ti]
                tr.times.append(self.time), tr.points.append(det[di])
                tr.times, tr.points = tr.times[-cfg.history:], tr.points[-cfg.history:]
                tr.missed = 0
        for ti, tr in enumerate(self.tracks):
            if ti not in used_t:
                tr.missed += 1
        self.tracks = [tr for tr in self.tracks if tr.missed <= cfg.max_missed]
        for di in range(len(det)):
            if di not in used_d:
                self.tracks.append(Track(self._next_id, [self.time], [det[di]]))
                self._next_id += 1
        for tr in self.tracks:
            tr.velocity = self._velocity(tr)
        return self.tracks

    def _velocity(self, tr: Track) -> np.ndarray | None:
        if len(tr.points) < self.cfg.min_hits:
            return None
        t = np.asarray(tr.times) - tr.times[-1]
        P = np.asarray(tr.points)
        tc = t - t.mean()
        den = float(tc @ tc)
        if den <= 1e-9:
            return None
        return (tc @ (P - P.mean(0))) / den

    def moving(self) -> list[Track]:
        """Tracks with a velocity between min_speed_mps and max_speed_mps."""
        out = []
        for tr in self.tracks:
            if tr.velocity is None or tr.missed:
                continue
            sp = float(np.hypot(*tr.velocity))
            if self.cfg.min_speed_mps <= sp <= self.cfg.max_speed_mps:
                out.append(tr)
        return out


def crossing_stop_lengths(corridors, tracks: list[Track], cfg: ObstacleTrackConfig = ObstacleTrackConfig()
                          ) -> list[float | None]:
    """Per corridor (Corridor or None): the stop line (front-bumper arc length, m) `margin_m` before
    the first centre-line point within its usable length that a moving track's predicted positions
    (constant velocity, 0 .. horizon_s) come within clearance_m of; None when none does."""
    out: list[float | None] = [None] * len(corridors)
    if not tracks:
        return out
    tau = np.arange(0.0, cfg.horizon_s + 1e-9, cfg.step_s)
    Q = np.concatenate([tr.position[None] + tau[:, None] * tr.velocity[None] for tr in tracks])  # (Q, 2)
    for i, cor in enumerate(corridors):
        if cor is None or len(cor.s) < 2:
            continue
        keep = cor.s <= cor.usable_length
        if not keep.any():
            continue
        C, s = cor.centre[keep], cor.s[keep]
        d = np.min(np.linalg.norm(C[:, None] - Q[None], axis=2), axis=1)
        hit = np.nonzero(d < cfg.clearance_m)[0]
        if len(hit):
            out[i] = max(0.0, float(s[hit[0]]) - cfg.margin_m)
    return out
