"""A corridor: ground polygon + centre line + lateral bounds, the form the MPC constrains against.

Frames and units: everything in the ego frame (ISO 8855: x forward, y left, metres, yaw rad CCW),
the ego at the origin heading along +x.

Centre line: marched from the ego's position along the direction of travel. At each step a
cross-section perpendicular to the current heading is cast one step ahead; its midpoint is the next
centre point (heading changes limited by the vehicle's curvature limit). The march ends where the
cross-section leaves the polygon or becomes narrower than `end_width_m`. The points are smoothed,
resampled every `ds_m` by arc length and the cross-sections are cast again along the final normals:
`lo[i] < 0 < hi[i]` are the signed lateral distances (left +) from centre point i to the polygon
boundary along its left normal, so the chord [lo, hi] is inside the polygon. A point at arc length s
and lateral offset e is inside the polygon when lo(s) <= e <= hi(s) (exact on the cross-section).

`length` is the arc length of the far end (the stop line for the MPC); `usable_length` also stops
where the corridor first gets narrower than the vehicle (`vehicle_width_m - width_tolerance_m`).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import math

import numpy as np
from scipy.ndimage import maximum_filter1d, minimum_filter1d
import shapely
from shapely.geometry import Polygon

from corridor_planner import kernels
from perception.labels import EGO_LENGTH, EGO_WIDTH
from perception.manoeuvre import (KAPPA_MAX, Caster as _Caster, cast_cross_sections, march_centre_line,  # noqa: F401
                                  resample_polyline, smooth_centre_line)
from perception.manoeuvre import smooth_polyline as _smooth

_NO_GUESS = np.zeros(0)  # project_global without a guess



@dataclass(frozen=True)
class CorridorConfig:
    """Centre-line extraction and width checks (metres, radians)."""

    march_step_m: float = 1.0
    march_step_far_m: float = 2.0  # step beyond march_far_from_m (the far image is coarse anyway)
    march_far_from_m: float = 15.0
    ds_m: float = 0.5  # resampling step of the centre line
    max_length_m: float = 120.0
    max_half_width_m: float = 25.0  # cross-sections are cast this far each way
    end_width_m: float = 0.6  # the march stops where a cross-section is narrower than this
    smooth_m: float = 3.0  # moving-average window of the centre points
    kappa_max: float = KAPPA_MAX  # heading change per metre the march may follow (1/m)
    vehicle_width_m: float = EGO_WIDTH
    vehicle_length_m: float = EGO_LENGTH
    width_tolerance_m: float = 0.02  # narrower than vehicle_width - tolerance: not passable
    # width repair: corridors of the paper's labels are the car's own swept footprint, i.e. as wide
    # as the car (+- a pixel); sections at most repair_max_deficit_m narrower than the car are
    # widened symmetrically about the centre line to vehicle_width + 2 * repair_clearance_m
    repair_width: bool = True
    repair_clearance_m: float = 0.15
    repair_max_deficit_m: float = 0.10
    # ... plus this much per metre of range from the ego (m/m): a contour point e px off in the
    # image is ~e * d / f m off on the ground at range d (f: the focal length in px), so a corridor
    # predicted from an image is, far away, only as exact as its pixels. 0: a fixed tolerance (ground
    # truth); the planner sets it from its camera (PlannerConfig.repair_px)
    repair_deficit_per_m: float = 0.0
    repair_max_swing_m: float = 1.0  # cap of the curve allowance (see _turn_extents)
    min_usable_length_m: float = 4.0  # shorter usable corridors fail the feasibility check
    back_extension_m: float = 2.0  # centre line continued straight behind the ego (s < 0)

    def to_dict(self) -> dict:
        return asdict(self)


def polygon_edges(poly: Polygon) -> tuple[np.ndarray, np.ndarray]:
    """All ring edges of a polygon (exterior and holes) -> (a (M, 2), b (M, 2)) segment ends."""
    rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
    a = np.concatenate([r[:-1] for r in rings], 0)
    b = np.concatenate([r[1:] for r in rings], 0)
    return a, b


@dataclass
class Corridor:
    """Centre line and lateral bounds of a corridor polygon, ego frame (m, rad).

    s (S,): arc length from the ego; centre (S, 2); heading (S,) unwrapped; curvature (S,) 1/m;
    lo (S,) <= 0 <= hi (S,): right/left chord ends (m, left positive) along the left normal;
    length: arc length of the far end (stop line); usable_length: also stops at the first section
    narrower than the vehicle; ok / reason: the feasibility check.
    """

    polygon: Polygon
    s: np.ndarray
    centre: np.ndarray
    heading: np.ndarray
    curvature: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    length: float
    usable_length: float
    ok: bool
    reason: str
    config: CorridorConfig = field(default_factory=CorridorConfig)
    _edges: tuple | None = field(default=None, repr=False)
    raw_polygon: Polygon | None = None  # the polygon before the width repair

    def __post_init__(self):
        if self.raw_polygon is None:
            self.raw_polygon = self.polygon

    @property
    def width(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def normal(self) -> np.ndarray:
        """(S, 2) left normals."""
        return np.stack([-np.sin(self.heading), np.cos(self.heading)], 1)

    @property
    def tangent(self) -> np.ndarray:
        return np.stack([np.cos(self.heading), np.sin(self.heading)], 1)

    def windowed_bounds(self, window_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) where each section takes the tightest bounds within +-window_m of it (cached)."""
        k = int(round(window_m / max(self.config.ds_m, 1e-9)))
        if k <= 0:
            return self.lo, self.hi
        cache = self.__dict__.setdefault("_win_cache", {})
        if k not in cache:
            # sections beyond the usable length (narrow or past the end) do not tighten the window:
            # the stop line keeps the car before them
            n = int(np.searchsorted(self.s, self.usable_length + 1e-9, side="right"))
            n = max(1, min(n, len(self.s)))
            lo_u, hi_u = self.lo[:n], self.hi[:n]
            lo = maximum_filter1d(lo_u, 2 * k + 1, mode="nearest")  # = edge padding, sliding max
            hi = minimum_filter1d(hi_u, 2 * k + 1, mode="nearest")
            lo = np.concatenate([lo, self.lo[n:]])
            hi = np.concatenate([hi, self.hi[n:]])
            cache[k] = (lo, hi)
        return cache[k]

    def min_width(self, s_max: float | None = None) -> float:
        """Narrowest cross-section up to arc length s_max (default: the whole centre line)."""
        m = self.s <= (self.length if s_max is None else s_max)
        return float(self.width[m].min()) if m.any() else 0.0

    def interp(self, s: np.ndarray) -> dict[str, np.ndarray]:
        """Centre-line quantities at arc lengths s (clamped to [0, s[-1]])."""
        s = np.clip(np.asarray(s, dtype=np.float64), self.s[0], self.s[-1])
        return {
            "centre": np.stack([np.interp(s, self.s, self.centre[:, 0]), np.interp(s, self.s, self.centre[:, 1])], -1),
            "heading": np.interp(s, self.s, self.heading),
            "curvature": np.interp(s, self.s, self.curvature),
            "lo": np.interp(s, self.s, self.lo),
            "hi": np.interp(s, self.s, self.hi),
        }

    def project(self, points: np.ndarray, s_guess: np.ndarray | None = None,
                window_m: float = 8.0) -> tuple[np.ndarray, np.ndarray]:
        """Points (N, 2) -> (s (N,), lateral offset e (N,), left +) of their nearest centre-line point.

        With s_guess (N,), only segments within window_m of the guess are searched (keeps the
        projection on the right branch of a curved path). Beyond the ends, s is extrapolated
        along the end tangents (s < 0 or s > s[-1]).
        """
        p = np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 2)
        if s_guess is None:
            return kernels.project_global(p, self.centre, self.s, _NO_GUESS, False, float(window_m))
        sg = np.ascontiguousarray(s_guess, dtype=np.float64).reshape(-1)
        if len(sg) != len(p):
            raise ValueError(f"s_guess has {len(sg)} values for {len(p)} points")
        return kernels.project_global(p, self.centre, self.s, sg, True, float(window_m))

    def fields(self) -> tuple[np.ndarray, np.ndarray]:
        """(S, 6) samples of (centre x, centre y, heading, curvature, lo, hi) and (S-1, 6) their
        slopes per metre (cached): the data of `interp_fields`."""
        cache = self.__dict__.get("_fields_cache")
        if cache is None:
            M = np.stack([self.centre[:, 0], self.centre[:, 1], self.heading, self.curvature, self.lo, self.hi], 1)
            ds = np.maximum(np.diff(self.s), 1e-12)
            cache = (M, np.diff(M, axis=0) / ds[:, None])
            self.__dict__["_fields_cache"] = cache
        return cache

    def interp_fields(self, s: np.ndarray) -> np.ndarray:
        """(N,) arc lengths (clamped to [s[0], s[-1]]) -> (N, 6) centre x, y, heading, curvature, lo,
        hi by linear interpolation (np.interp semantics, all fields at once)."""
        M, D = self.fields()
        sc = np.minimum(np.maximum(s, self.s[0]), self.s[-1])
        i = np.minimum(np.maximum(np.searchsorted(self.s, sc, side="right") - 1, 0), len(self.s) - 2)
        return M[i] + (sc - self.s[i])[:, None] * D[i]

    def segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The centre line's segments as `kernels.project_local` takes them (cached): D (S-1, 2)
        = diff(centre) m, their squared lengths, and the foot parameter's limits per segment
        (0..1, the end segments open: beyond the ends along the end tangents)."""
        segs = self.__dict__.get("_seg_cache")
        if segs is None:
            D = np.diff(self.centre, axis=0)
            lo_t = np.zeros(len(D))
            hi_t = np.ones(len(D))
            lo_t[0], hi_t[-1] = -np.inf, np.inf  # beyond the ends: along the end tangents
            segs = self.__dict__["_seg_cache"] = (D, np.maximum((D * D).sum(1), 1e-12), lo_t, hi_t)
        return segs

    def project_local(self, points: np.ndarray, s0: np.ndarray, iters: int = 24,
                      k: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Like `project`, from an estimate s0 (N,) of each point's arc length: the foot point is
        searched on the 2k+1 segments around s0, and again around the new foot while it lies on the
        first or last of them (at most `iters` passes), so it follows the centre line from the
        estimate to the nearest local foot point. Beyond the ends s is extrapolated along the end
        tangents."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        C, S = self.centre, self.s
        D, L2s, LOT, HIT = self.segments()
        s0 = np.asarray(s0, dtype=np.float64).reshape(-1)
        # the search per point, compiled (corridor_planner.kernels): it runs every SQP iteration
        return kernels.project_local(np.ascontiguousarray(p), np.ascontiguousarray(s0), C, S, D, L2s, LOT, HIT,
                                     int(iters), int(k))

    def contains(self, points: np.ndarray) -> np.ndarray:
        p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
        return shapely.contains_xy(self.polygon, p[:, 0], p[:, 1])

    def exterior(self) -> np.ndarray:
        from corridor_planner.backproject import polygon_exterior
        return polygon_exterior(self.polygon)

    def transformed(self, dx: float, dy: float, dyaw: float) -> "Corridor":
        """This corridor seen from a new ego pose (dx, dy, dyaw) given in this corridor's frame.

        The centre line is re-extracted from the moved polygon (so s starts at the new pose)."""
        c, s = np.cos(dyaw), np.sin(dyaw)
        poly = shapely.affinity.affine_transform(self.polygon, [c, s, -s, c, -(c * dx + s * dy), s * dx - c * dy])
        return build_corridor(poly, self.config)


def build_corridor(polygon, cfg: CorridorConfig = CorridorConfig(), start=(0.0, 0.0, 0.0)) -> Corridor:
    """Ground polygon (shapely Polygon or (M, 2), ego frame m) -> Corridor.

    start: (x, y, yaw) where the centre line begins (the ego: the origin heading +x). Never raises
    for a bad polygon: returns a corridor with ok=False and a reason ("start_outside",
    "too_short", "too_narrow", ...); its arrays then hold at least the start point.
    """
    poly = polygon if isinstance(polygon, Polygon) else Polygon(np.asarray(polygon, dtype=np.float64))
    if not poly.is_valid:
        from corridor_planner.backproject import _repair
        poly = _repair(poly, np.asarray(start[:2], dtype=np.float64)) or Polygon()
    p = np.array(start[:2], dtype=np.float64)
    h = float(start[2])
    if poly.is_empty:
        return _degenerate(poly, p, h, cfg, "empty_polygon")
    a, b = polygon_edges(poly)
    W = cfg.max_half_width_m
    # the centre-line march is perception.manoeuvre's (the manoeuvre classifier uses the same line)
    pts_a, h = march_centre_line(a, b, (p[0], p[1], h), step_m=cfg.march_step_m, step_far_m=cfg.march_step_far_m,
                                 far_from_m=cfg.march_far_from_m, max_length_m=cfg.max_length_m,
                                 max_half_width_m=W, end_width_m=cfg.end_width_m, kappa_max=cfg.kappa_max)
    if pts_a is None:
        return _degenerate(poly, p, h, cfg, "start_outside", (a, b))
    if len(pts_a) < 2:
        return _degenerate(poly, pts_a[0], h, cfg, "too_short", (a, b))
    ss, cen = smooth_centre_line(pts_a, cfg.smooth_m, cfg.ds_m)
    if len(ss) < 2:
        return _degenerate(poly, pts_a[0], h, cfg, "too_short", (a, b))
    d = np.gradient(cen, ss, axis=0)
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    heading[0] = heading[1] if len(heading) > 2 else heading[0]
    k = int(round(cfg.smooth_m / cfg.ds_m)) | 1
    curv = np.gradient(heading, ss)
    curv = _smooth(np.stack([curv, curv], 1), k)[:, 0]
    curv[0] = curv[1] if len(curv) > 1 else 0.0
    # extend the centre line straight back over the vehicle (s < 0): the bounds of the rear body
    # points in the first stages come from the ground beside and behind the ego
    n_back = int(math.floor(cfg.back_extension_m / cfg.ds_m + 1e-9))
    if n_back > 0:
        sb = -cfg.ds_m * np.arange(n_back, 0, -1)
        t0 = np.array([math.cos(heading[0]), math.sin(heading[0])])
        cen = np.vstack([cen[0] + sb[:, None] * t0, cen])
        ss = np.concatenate([sb, ss])
        heading = np.concatenate([np.full(n_back, heading[0]), heading])
        curv = np.concatenate([np.zeros(n_back), curv])
    normals = np.stack([-np.sin(heading), np.cos(heading)], 1)
    lo, hi, ins = cast_cross_sections(a, b, cen, normals, W)
    # a smoothed point outside the polygon: fall back to a zero-width section (not passable)
    lo = np.where(ins, lo, 0.0)
    hi = np.where(ins, hi, 0.0)
    raw = poly
    if cfg.repair_width:
        # sections at most `repair_max_deficit_m` narrower than the car are widened to the repaired
        # width (a tube along the centre line); narrower ones end the usable corridor
        deficit = cfg.repair_max_deficit_m + cfg.repair_deficit_per_m * np.hypot(cen[:, 0] - p[0], cen[:, 1] - p[1])
        narrow0 = ((hi - lo) < cfg.vehicle_width_m - deficit) & (ss >= 0)
        n_rep = int(np.argmax(narrow0)) if narrow0.any() else len(ss)
        half = cfg.vehicle_width_m / 2 + cfg.repair_clearance_m
        # on a curve the rear swings in and the front swings out (kinematic bicycle)
        # (the body spans +-L/2 along the path: use the curvature over that window)
        kw = max(1, int(round(cfg.vehicle_length_m / 2 / cfg.ds_m)))
        kpad = np.pad(curv, kw, mode="edge")
        win = np.lib.stride_tricks.sliding_window_view(kpad, 2 * kw + 1)
        k_left = np.maximum(win.max(1), 0.0)  # left-hand curvature in the window
        k_right = np.maximum(-win.min(1), 0.0)
        ext_in_l, ext_out_l = _turn_extents(k_left, cfg)
        ext_in_r, ext_out_r = _turn_extents(k_right, cfg)
        # left-hand curve: the left side is inside; right-hand curve: the left side is outside
        need_l = half + np.minimum(np.maximum(ext_in_l, ext_out_r), cfg.repair_max_swing_m)
        need_r = half + np.minimum(np.maximum(ext_out_l, ext_in_r), cfg.repair_max_swing_m)
        if n_rep >= 2 and np.any((hi[:n_rep] < need_l[:n_rep]) | (-lo[:n_rep] < need_r[:n_rep])):
            # tube vertices half-way between the sections, so no section passes through a vertex
            # (and its ends a quarter step beyond the first and last section for the same reason)
            q = 0.25 * cfg.ds_m
            sm_ = np.concatenate([[ss[0] - q], 0.5 * (ss[:n_rep - 1] + ss[1:n_rep]), [ss[n_rep - 1] + q]])
            cm = np.stack([np.interp(sm_, ss, cen[:, 0]), np.interp(sm_, ss, cen[:, 1])], 1)
            hm = np.interp(sm_, ss, heading)
            cm[0] -= q * np.array([np.cos(hm[0]), np.sin(hm[0])])  # np.interp does not extrapolate
            cm[-1] += q * np.array([np.cos(hm[-1]), np.sin(hm[-1])])
            nm = np.stack([-np.sin(hm), np.cos(hm)], 1)
            wl = np.interp(sm_, ss, need_l)[:, None]
            wr = np.interp(sm_, ss, need_r)[:, None]
            tube = Polygon(np.vstack([cm + wl * nm, (cm - wr * nm)[::-1]]))
            if not tube.is_valid:
                tube = shapely.make_valid(tube)
            from corridor_planner.backproject import _repair
            merged = _repair(shapely.union(poly, tube), cen[0])
            if merged is not None and merged.contains(shapely.points(cen[0])):
                poly = merged
                a, b = polygon_edges(poly)
                lo, hi, ins = cast_cross_sections(a, b, cen, normals, W)
                lo = np.where(ins, lo, 0.0)
                hi = np.where(ins, hi, 0.0)
    length = float(ss[-1])
    narrow = ((hi - lo) < cfg.vehicle_width_m - cfg.width_tolerance_m) & (ss >= 0)
    # the last passable section (the narrowing may start anywhere after it)
    usable = max(0.0, float(ss[max(int(np.argmax(narrow)) - 1, 0)])) if narrow.any() else length
    ok, reason = True, "ok"
    if usable < cfg.min_usable_length_m:
        ok, reason = False, ("too_narrow" if narrow.any() and usable < length else "too_short")
    return Corridor(poly, ss, cen, heading, curv, lo, hi, length, usable, ok, reason, cfg, (a, b), raw)


def _turn_extents(kappa: np.ndarray, cfg: CorridorConfig) -> tuple[np.ndarray, np.ndarray]:
    """Extra room (m) beyond half the vehicle width that the kinematic bicycle (rear axle at the
    rear bumper, centre of rotation on the rear-axle line) needs inside and outside of its centre's
    path on a curve of curvature kappa >= 0: the rear inner corner runs at R_rear - W/2 and the front
    outer corner at sqrt((R_rear + W/2)^2 + L^2), with R_rear = sqrt(R^2 - (L/2)^2)."""
    L, W = cfg.vehicle_length_m, cfg.vehicle_width_m
    R = 1.0 / np.maximum(np.abs(kappa), 1e-6)
    R = np.maximum(R, L / 2 + 0.5)
    Rr = np.sqrt(R ** 2 - (L / 2) ** 2)
    ext_in = R - Rr
    ext_out = np.sqrt((Rr + W / 2) ** 2 + L ** 2) - R - W / 2
    return ext_in, ext_out


def _degenerate(poly, p, h, cfg, reason, edges=None) -> Corridor:
    return Corridor(poly, np.array([0.0, 1e-3]), np.array([p, p + 1e-3 * np.array([np.cos(h), np.sin(h)])]),
                    np.array([h, h]), np.zeros(2), np.zeros(2), np.zeros(2), 0.0, 0.0, False, reason, cfg, edges)
