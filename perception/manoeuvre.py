"""The one manoeuvre classifier: a corridor -> the command it carries out.

Shared by the planner's mode selection (corridor_planner.modes imports it) and by
`perception.evaluate` (command accuracy). perception never imports corridor_planner: the
geometry both need (the centre-line march through a ground polygon) lives here and
corridor_planner.corridor builds its corridors with the same march.

Frames and units: ego frame (ISO 8855: x forward, y left, yaw CCW positive), metres, degrees in
the reported features. Commands (perception.commands): 0 turn_left, 1 turn_right, 2 go_straight,
3 follow_lane, 4 change_lane_left, 5 change_lane_right.

Pipeline for a contour (`classify_contour`): the normalized contour is back-projected through the
rig onto the ground (`ground_polygon`: rays above the horizon or past `max_range_m` are clipped
along their azimuth), the blind zone between the ego and the visible ground is filled, a centre
line is marched from the ego along the direction of travel (`centre_line`, the planner's corridor
march) and classified (`classify_centre_line`). The planner classifies the centre line of the
corridor it already built (the same march, cut at the corridor's usable length).

Features of a centre line over its first `eval_length_m`:
- heading change dpsi: end heading (a chord over the last `end_window_m`) minus the start heading
  (the ego's own heading, 0, when the line starts at the ego; else a chord over `start_window_m`);
- lateral offset: offset of the end point from the line through the start along the mean of the
  start and end headings (~0 for a constant-curvature bend or turn, ~a lane width for a completed
  lane change); end bearing: direction of the end point seen from the start.
Labels: |dpsi| >= turn_deg: a turn; a small net heading change with a lateral shift (and an S-shaped
heading profile) a lane change; a small heading change: go_straight / follow_lane (by family).
`compatible` lists every command the geometry allows (a straight corridor: go_straight and
follow_lane; the tail of a turn: the turn; a lane change begun before the corridor starts: the lane
change towards the side the ego points to).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import asdict, dataclass

import numba
import numpy as np

from perception.camera import CameraRig
from perception.commands import COMMANDS, INTERSECTION_COMMANDS, MULTILANE_COMMANDS, command_name
from perception.contour import to_pixels
from perception.labels import EGO_LENGTH, EGO_WIDTH

# families (context) -> the labels allowed. "road" and "multi_lane" are the same family.
FAMILIES = {None: COMMANDS, "intersection": INTERSECTION_COMMANDS, "multi_lane": MULTILANE_COMMANDS,
            "road": MULTILANE_COMMANDS}
CONTEXTS = FAMILIES  # the planner's name

# the bicycle's largest path curvature: sin(atan(0.5 tan(pi/4))) / (L/2) (DESIGN.md's model)
KAPPA_MAX = float(np.sin(np.arctan(0.5)) / (EGO_LENGTH / 2))


@dataclass(frozen=True)
class ManoeuvreConfig:
    """Thresholds of the classifier (metres, degrees) and of the contour -> centre-line step."""

    eval_length_m: float = 40.0  # features are measured over the first this-many metres of path
    end_window_m: float = 6.0  # end heading: chord over this length
    start_window_m: float = 4.0  # start heading when the line does not start at the ego
    ego_start_tol_m: float = 1.0  # a line starting this close to the ego starts at its heading (0)
    min_length_m: float = 6.0  # shorter centre lines are unknown (command None, compatible with all)
    turn_deg: float = 40.0  # |heading change| for a turn (primary label)
    turn_min_deg: float = 10.0  # ... still compatible with a turn above this (the tail of a turn)
    turn_bearing_deg: float = 15.0  # intersection family: |end bearing| beyond this is a turn
    straight_max_deg: float = 20.0  # go_straight compatible below this
    follow_max_deg: float = 45.0  # follow_lane compatible below this (roads curve)
    lane_change_m: float = 1.5  # |lateral offset| for a lane change (primary label)
    lane_change_min_m: float = 0.8  # ... still compatible with a lane change above this
    lane_keep_max_m: float = 1.5  # go_straight / follow_lane compatible below this
    lane_change_max_deg: float = 9.0  # lane changes have a small net heading change
    lane_change_straight_deg: float = 3.0  # ... below this the heading profile is not checked
    lane_change_overshoot_deg: float = 3.0  # ... else the heading must swing back by this much
    lane_change_tail_deg: float = 16.0  # a lane change under way: the ego points up to this far off
    # contour -> ground polygon -> centre line (classify_contour)
    max_range_m: float = 60.0
    densify_px: float = 2.0
    march_step_m: float = 1.0
    march_step_far_m: float = 2.0
    march_far_from_m: float = 15.0
    max_length_m: float = 120.0
    max_half_width_m: float = 25.0
    end_width_m: float = 0.6
    smooth_m: float = 3.0
    kappa_max: float = KAPPA_MAX
    min_width_m: float = EGO_WIDTH - 0.1  # the line ends where the corridor gets narrower than this

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Manoeuvre:
    """Classification of one centre line.

    command: the primary label (a command name), None when the corridor is unusable (reason says
    why: too_short, bad_contour, ...); compatible: every command the geometry allows (all of the
    family when unknown); heading_change_deg: end heading minus start heading (left +);
    lateral_offset_m: see the module docstring (left +); end_bearing_deg: direction of the end point
    from the start, relative to the start heading (left +); length_m: evaluated length;
    centre_line: the (K, 2) ego-frame line classified (near to far).
    """

    command: str | None
    compatible: tuple[str, ...]
    heading_change_deg: float
    lateral_offset_m: float
    length_m: float
    end_bearing_deg: float = float("nan")
    reason: str = "ok"
    centre_line: np.ndarray | None = None

    @property
    def end_heading_deg(self) -> float:  # the former perception name
        return self.heading_change_deg

    def to_dict(self) -> dict:
        d = asdict(self)
        d.pop("centre_line")
        return d


def _family(family):
    if family not in FAMILIES:
        raise ValueError(f"unknown manoeuvre family/context {family!r}; expected one of {list(FAMILIES)}")
    return "multi_lane" if family == "road" else family


def family_of(command_or_scenario: str | int) -> str:
    """'intersection' for intersection commands or the intersection scenario class, else 'road'."""
    if command_or_scenario == "intersection":
        return "intersection"
    if isinstance(command_or_scenario, str) and command_or_scenario not in COMMANDS:
        return "road"
    return "intersection" if command_name(command_or_scenario) in INTERSECTION_COMMANDS else "road"


def _point_at(s: np.ndarray, pts: np.ndarray, q: float) -> np.ndarray:
    return np.array([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])])


def classify_centre_line(line: np.ndarray, family: str | None = None,
                         cfg: ManoeuvreConfig = ManoeuvreConfig()) -> Manoeuvre:
    """Ego-frame centre line (S, 2), m, ordered along the direction of travel -> Manoeuvre.

    family: None (all six commands), "intersection" (turn_left, turn_right, go_straight) or
    "road" / "multi_lane" (follow_lane, change_lane_left, change_lane_right): restricts the labels.
    Straight corridors are compatible with both go_straight and follow_lane (geometry alone cannot
    tell them apart); the primary label then follows the family (follow_lane without one).
    """
    context = _family(family)
    allowed = FAMILIES[context]
    c = np.asarray(line, dtype=np.float64).reshape(-1, 2)
    c = c[np.isfinite(c).all(1)]
    if len(c) >= 2:
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
    else:
        s = np.zeros(len(c))
    L = float(s[-1]) if len(s) else 0.0
    if L < cfg.min_length_m:
        return Manoeuvre(None, tuple(allowed), 0.0, 0.0, L, float("nan"), "too_short", c)
    D = min(L, cfg.eval_length_m)
    w = min(cfg.end_window_m, D / 2)
    w0 = min(cfg.start_window_m, D / 2)
    p0 = _point_at(s, c, 0.0)
    q0, q1 = _point_at(s, c, D - w), _point_at(s, c, D)
    if float(np.hypot(*p0)) <= cfg.ego_start_tol_m:
        h0 = 0.0  # the line starts at the ego: the ego's own heading
    else:
        p1 = _point_at(s, c, w0)
        h0 = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
    # headings along the path (unwrapped) so that turns beyond 180 deg stay signed
    qs = np.linspace(0.0, D, max(3, int(D / 1.0) + 1))
    pts = np.stack([np.interp(qs, s, c[:, 0]), np.interp(qs, s, c[:, 1])], 1)
    hh = np.unwrap(np.arctan2(np.diff(pts[:, 1]), np.diff(pts[:, 0])))
    h_end_chord = math.atan2(q1[1] - q0[1], q1[0] - q0[0])
    h1 = hh[-1] + ((h_end_chord - hh[-1] + math.pi) % (2 * math.pi) - math.pi)
    h0u = hh[0] + ((h0 - hh[0] + math.pi) % (2 * math.pi) - math.pi)
    dpsi = h1 - h0u
    mid = h0u + 0.5 * dpsi
    d = q1 - p0
    lateral = math.cos(mid) * d[1] - math.sin(mid) * d[0]
    bearing = math.atan2(d[1], d[0]) - h0u
    bearing = (bearing + math.pi) % (2 * math.pi) - math.pi
    dd = abs(math.degrees(dpsi))
    left_turn, lat_left = dpsi > 0, lateral > 0
    # a lane change's heading swings out towards its side and comes back (or, half done, only
    # comes back); the tail of a turn only keeps turning towards its side
    sgn = 1.0 if lat_left else -1.0
    overshoot = math.degrees(float(np.max(sgn * (hh - h0u))) - sgn * dpsi) if len(hh) else 0.0
    s_shape = (sgn * dpsi <= 0) or dd < cfg.lane_change_straight_deg or overshoot >= cfg.lane_change_overshoot_deg
    is_lc = abs(lateral) >= cfg.lane_change_min_m and dd < cfg.lane_change_max_deg and s_shape
    comp = []
    if dd >= cfg.turn_min_deg:
        comp.append("turn_left" if left_turn else "turn_right")
    if dd < cfg.straight_max_deg and abs(lateral) < cfg.lane_keep_max_m:
        comp.append("go_straight")
    if dd < cfg.follow_max_deg and abs(lateral) < cfg.lane_keep_max_m:
        comp.append("follow_lane")
    if is_lc:
        comp.append("change_lane_left" if lat_left else "change_lane_right")
    # a lane change under way when the corridor starts: the ego points towards the target lane and
    # the corridor bends back to the road's direction (then runs straight); in the ego frame this
    # looks like a gentle bend the other way, so it is only added to the compatible set
    if 1.0 <= dd < cfg.lane_change_tail_deg:
        tail = hh[int(0.6 * len(hh)):]
        if len(tail) and float(np.max(np.abs(tail - h1))) < math.radians(3.0):
            comp.append("change_lane_right" if left_turn else "change_lane_left")
    bturn = context == "intersection" and abs(math.degrees(bearing)) >= cfg.turn_bearing_deg
    if dd >= cfg.turn_deg:
        primary = "turn_left" if left_turn else "turn_right"
    elif bturn:
        primary = "turn_left" if bearing > 0 else "turn_right"
        comp.append(primary)
    elif is_lc and abs(lateral) >= cfg.lane_change_m:
        primary = "change_lane_left" if lat_left else "change_lane_right"
    elif dd < cfg.straight_max_deg:
        primary = "go_straight" if context == "intersection" else "follow_lane"
    elif dd >= cfg.turn_min_deg and (context == "intersection" or sgn * dpsi > 0):
        primary = "turn_left" if left_turn else "turn_right"
    else:
        primary = "follow_lane" if context != "intersection" else "go_straight"
    comp_allowed = tuple(x for x in COMMANDS if x in comp and x in allowed)
    if primary not in allowed:
        primary = comp_allowed[0] if comp_allowed else allowed[0]
    if primary not in comp_allowed:
        comp_allowed = tuple(x for x in COMMANDS if x in comp_allowed or x == primary)
    return Manoeuvre(primary, comp_allowed, math.degrees(dpsi), float(lateral), D, math.degrees(bearing), "ok", c)


def classify_manoeuvre(centre: np.ndarray, context: str | None = None,
                       cfg: ManoeuvreConfig = ManoeuvreConfig()) -> Manoeuvre:
    """The planner's name for classify_centre_line(centre, family=context, cfg)."""
    return classify_centre_line(centre, context, cfg)


# ----------------------------------------------------------------------------------------------
# centre-line geometry (shared with corridor_planner.corridor)
@numba.njit("Tuple((float64, float64, boolean))(float64[:], float64[:], float64[:], float64[:], float64, float64, "
            "float64, float64, float64)", cache=True)
def _cast_line(ax, ay, bx, by, ox, oy, nx, ny, max_t):
    """One line o + t n against the edges (a, b): the nearest crossings below / above t = 0
    (clipped to +-max_t) and whether o is inside; `Caster.__call__`'s loop, compiled (the
    centre-line march casts ~25 lines per corridor). Elementary arithmetic only, in the order of
    the numpy formulation, so the results are the same to the bit."""
    tp, tm = np.inf, -np.inf
    n_pos = 0
    nn = nx * nx + ny * ny
    for i in range(ax.shape[0]):
        da = nx * (ay[i] - oy) - ny * (ax[i] - ox)
        db = nx * (by[i] - oy) - ny * (bx[i] - ox)
        if (da > 0.0) == (db > 0.0):
            continue
        u = da / (da - db)
        px = ax[i] + u * (bx[i] - ax[i]) - ox
        py = ay[i] + u * (by[i] - ay[i]) - oy
        th = (px * nx + py * ny) / nn
        if th > 0:
            n_pos += 1
            if th < tp:
                tp = th
        elif th > tm:
            tm = th
    return max(tm, -max_t), min(tp, max_t), (n_pos % 2) == 1


@numba.njit("Tuple((float64[:, :], float64, float64))(float64[:], float64[:], float64[:], float64[:], float64, float64, "
            "float64, float64, float64, float64, float64, float64, float64, float64)", cache=True)
def _march(ax, ay, bx, by, px, py, h, step_m, step_far_m, far_from_m, max_length_m, W, end_width_m, kappa_max):
    """`march_centre_line`'s loop, compiled: the march's points (K, 2) from (px, py) (inside),
    its last heading and the straight extra length to the boundary at the far end. The same
    elementary operations in the same order as the Python loop it replaced (the tests compare
    them on recorded corridors, to the bit)."""
    out = np.empty((int(max_length_m / min(step_m, step_far_m)) + 8, 2))
    out[0, 0], out[0, 1] = px, py
    k = 1
    s = 0.0
    end_extra = 0.0
    two_pi = 2 * np.pi
    while s < max_length_m:
        step = step_m if s < far_from_m else step_far_m
        max_dh = kappa_max * step * 1.5
        dx, dy = math.cos(h), math.sin(h)
        nx, ny = -dy, dx
        qx, qy = px + step * dx, py + step * dy
        tm, tp, inside = _cast_line(ax, ay, bx, by, qx, qy, nx, ny, W)
        if not inside or tp - tm < end_width_m or tm <= -W + 1e-9 or tp >= W - 1e-9:
            _, tf, _ = _cast_line(ax, ay, bx, by, px, py, dx, dy, 2 * step)  # far end: straight to the boundary
            end_extra = min(tf, step)
            break
        c = 0.5 * (tm + tp)
        mx, my = qx + c * nx, qy + c * ny
        hn = math.atan2(my - py, mx - px)
        dh = (hn - h + np.pi) % two_pi - np.pi
        ox, oy = px, py
        if abs(dh) <= max_dh:
            h, px, py = hn, mx, my
        else:
            h = h + min(max(dh, -max_dh), max_dh)
            px, py = px + step * math.cos(h), py + step * math.sin(h)
        ex, ey = ox - px, oy - py
        s += math.sqrt(ex * ex + ey * ey)
        if k == out.shape[0]:  # cannot happen with the steps >= their minimum; grow anyway
            bigger = np.empty((2 * k, 2))
            bigger[:k] = out
            out = bigger
        out[k, 0], out[k, 1] = px, py
        k += 1
    return out[:k].copy(), h, end_extra


class Caster:
    """Casts single lines o + t n against a polygon's edges (a, b) (prepared once).

    Same rule as `cast_cross_sections`: an edge crosses the line where its two ends lie on
    different sides of it, each vertex's side decided once (robust where the line passes
    through a vertex)."""

    def __init__(self, a: np.ndarray, b: np.ndarray):
        self.ax, self.ay = np.ascontiguousarray(a[:, 0], dtype=np.float64), np.ascontiguousarray(a[:, 1], dtype=np.float64)
        self.bx, self.by = np.ascontiguousarray(b[:, 0], dtype=np.float64), np.ascontiguousarray(b[:, 1], dtype=np.float64)

    def __call__(self, o: np.ndarray, n: np.ndarray, max_t: float):
        """-> (t_minus, t_plus, inside): the nearest crossings below/above t = 0 (clipped to
        +-max_t) and whether o is inside (odd number of crossings for t > 0)."""
        return _cast_line(self.ax, self.ay, self.bx, self.by, float(o[0]), float(o[1]), float(n[0]), float(n[1]),
                          float(max_t))


@numba.njit("float64[:, :](Array(float64, 2, 'A', readonly=True), float64)", cache=True)
def densify_ring(ring: np.ndarray, step: float) -> np.ndarray:
    """Closed ring (K, 2) without its closing point -> the same ring with every edge (the last one
    back to the start included) cut into ceil(length / step) equal pieces (at least one), pixels or
    metres alike. Used before a back-projection so that the ground outline follows the seams
    between cameras and the horizon."""
    K = ring.shape[0]
    n = np.empty(K, dtype=np.int64)
    for k in range(K):
        j = k + 1 if k + 1 < K else 0
        dx, dy = ring[j, 0] - ring[k, 0], ring[j, 1] - ring[k, 1]
        n[k] = int(max(1.0, math.ceil(math.sqrt(dx * dx + dy * dy) / step)))
    out = np.empty((int(n.sum()), 2))
    q = 0
    for k in range(K):
        j = k + 1 if k + 1 < K else 0
        ax, ay = ring[k, 0], ring[k, 1]
        dx, dy = ring[j, 0] - ax, ring[j, 1] - ay
        for i in range(n[k]):
            f = i / n[k]
            out[q, 0], out[q, 1] = ax + f * dx, ay + f * dy
            q += 1
    return out


def smooth_polyline(pts: np.ndarray, window: int) -> np.ndarray:
    """Moving average along a polyline (K, 2), first point fixed, window shrinking at the ends."""
    if window <= 1 or len(pts) < 3:
        return pts
    return _smooth_kernel(np.ascontiguousarray(pts, dtype=np.float64), int(window) // 2)


@numba.njit("float64[:, :](Array(float64, 2, 'A', readonly=True), int64)", cache=True)
def _smooth_kernel(pts, half):
    """smooth_polyline's running sums (the same sums, in the same order, as a cumsum)."""
    K = pts.shape[0]
    c = np.zeros((K + 1, 2))
    for i in range(K):
        c[i + 1, 0] = c[i, 0] + pts[i, 0]
        c[i + 1, 1] = c[i, 1] + pts[i, 1]
    out = np.empty((K, 2))
    for i in range(K):
        h = min(half, min(i, K - 1 - i))
        out[i, 0] = (c[i + h + 1, 0] - c[i - h, 0]) / (2 * h + 1)
        out[i, 1] = (c[i + h + 1, 1] - c[i - h, 1]) / (2 * h + 1)
    out[0, 0], out[0, 1] = pts[0, 0], pts[0, 1]
    return out


def resample_polyline(pts: np.ndarray, ds: float) -> tuple[np.ndarray, np.ndarray]:
    """Polyline (K, 2) -> (s (S,), points (S, 2)) every ds metres of arc length (last point kept)."""
    p = np.ascontiguousarray(pts, dtype=np.float64).reshape(-1, 2)
    if len(p) == 0:
        raise ValueError("resample_polyline needs at least one point")
    return _resample_kernel(p, float(ds))


@numba.njit("Tuple((float64[:], float64[:, :]))(Array(float64, 2, 'A', readonly=True), float64)", cache=True)
def _resample_kernel(pts, ds):
    """resample_polyline: repeated points dropped, arc lengths summed in order, np.interp."""
    K = pts.shape[0]
    keep = np.ones(K, np.bool_)
    seg = np.empty(max(K - 1, 0))
    for i in range(K - 1):
        dx, dy = pts[i + 1, 0] - pts[i, 0], pts[i + 1, 1] - pts[i, 1]
        seg[i] = math.sqrt(dx * dx + dy * dy)
        keep[i + 1] = seg[i] > 1e-9
    n = int(keep.sum())
    P = np.empty((n, 2))
    cum = np.empty(n)
    j = 0
    acc = 0.0
    for i in range(K):
        if keep[i]:
            if j > 0:
                acc = acc + seg[i - 1]
            P[j, 0], P[j, 1] = pts[i, 0], pts[i, 1]
            cum[j] = acc
            j += 1
    if cum[n - 1] <= 0:
        return np.zeros(1), P[:1].copy()
    s = np.arange(0.0, cum[n - 1], ds)
    if cum[n - 1] - s[-1] > 1e-6:
        s2 = np.empty(len(s) + 1)
        s2[:-1] = s
        s2[-1] = cum[n - 1]
        s = s2
    out = np.empty((len(s), 2))
    out[:, 0] = np.interp(s, cum, P[:, 0])
    out[:, 1] = np.interp(s, cum, P[:, 1])
    return s, out


def march_centre_line(a: np.ndarray, b: np.ndarray, start=(0.0, 0.0, 0.0), *, step_m: float = 1.0,
                      step_far_m: float = 2.0, far_from_m: float = 15.0, max_length_m: float = 120.0,
                      max_half_width_m: float = 25.0, end_width_m: float = 0.6,
                      kappa_max: float = KAPPA_MAX) -> tuple[np.ndarray | None, float]:
    """March a centre line through the polygon with edges (a, b) from `start` (x, y, yaw).

    At each step a cross-section perpendicular to the current heading is cast one step ahead; its
    midpoint is the next point (heading changes limited by kappa_max). The march ends where the
    cross-section leaves the polygon or gets narrower than end_width_m; the last point is then
    continued straight to the boundary. Returns (points (K, 2) start first, end heading) or
    (None, yaw) when the start is outside the polygon.
    """
    p = np.array(start[:2], dtype=np.float64)
    h = float(start[2])
    W = max_half_width_m
    cast = Caster(a, b)
    if not cast(p, np.array([-np.sin(h), np.cos(h)]), W)[2]:
        return None, h
    pts_a, h, end_extra = _march(cast.ax, cast.ay, cast.bx, cast.by, float(p[0]), float(p[1]), h, float(step_m),
                                 float(step_far_m), float(far_from_m), float(max_length_m), float(W),
                                 float(end_width_m), float(kappa_max))
    if len(pts_a) >= 2 and end_extra > 1e-6:
        last_dir = pts_a[-1] - pts_a[-2]
        last_dir /= max(np.linalg.norm(last_dir), 1e-9)
        pts_a = np.vstack([pts_a, pts_a[-1] + end_extra * last_dir])
    elif len(pts_a) == 1 and end_extra > 1e-6:
        pts_a = np.vstack([pts_a, pts_a[-1] + end_extra * np.array([np.cos(h), np.sin(h)])])
    return pts_a, h


def smooth_centre_line(pts: np.ndarray, smooth_m: float, ds_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Raw march points -> (s (S,), centre (S, 2)): resampled every metre, moving-average smoothed
    over smooth_m (first point fixed), resampled every ds_m."""
    _, even = resample_polyline(pts, 1.0)
    sm = smooth_polyline(even, int(round(smooth_m / 1.0)) | 1)
    return resample_polyline(sm, ds_m)


def _edges(poly) -> tuple[np.ndarray, np.ndarray]:
    rings = [np.asarray(poly.exterior.coords)] + [np.asarray(r.coords) for r in poly.interiors]
    return (np.concatenate([r[:-1] for r in rings], 0), np.concatenate([r[1:] for r in rings], 0))


def _nearest_part(geom, point=(0.0, 0.0)):
    import shapely
    from shapely.geometry import Polygon

    parts = [g for g in shapely.get_parts(geom) if isinstance(g, Polygon) and not g.is_empty]
    if not parts:
        return None
    pt = shapely.points(point)
    return min(parts, key=lambda g: (round(float(g.distance(pt)), 6), -g.area))


def ground_polygon(contour: np.ndarray, rig: CameraRig, max_range_m: float = 60.0,
                   densify_px: float = 2.0, dilate_px: float = 0.5):
    """(N, 2) normalized contour in the rig image -> shapely Polygon on the ground (ego frame, m;
    None when unusable): in pixels the outline is repaired and grown by dilate_px (the contour
    runs through the centres of the boundary pixels) and densified to densify_px (so that it
    follows seams and the horizon); rays past the horizon or max range are clipped to max range
    along their azimuth (the planner's back-projection does the same, with more checks)."""
    import shapely
    from shapely.geometry import Polygon

    px = to_pixels(np.asarray(contour, dtype=np.float64), rig.height, rig.width)
    pp = Polygon(px)
    if dilate_px > 0:
        pp = pp.buffer(dilate_px, join_style="mitre", mitre_limit=2.0)
    elif not pp.is_valid:
        pp = shapely.make_valid(pp)
    pp = _nearest_part(pp, ((rig.width - 1) / 2.0, rig.height - 1.0))
    if pp is None:
        return None
    ring = np.asarray(shapely.geometry.polygon.orient(pp, 1.0).exterior.coords)[:-1]
    if densify_px > 0 and len(ring) >= 2:
        ring = densify_ring(ring, float(densify_px))
    ring[:, 0] = np.clip(ring[:, 0], -0.5, rig.width - 0.5)
    ring[:, 1] = np.clip(ring[:, 1], -0.5, rig.height - 0.5)
    pts, valid = rig.backproject(ring, max_range=max_range_m, clip=True)
    pts = pts[np.isfinite(pts).all(1)]
    if not valid.any() or len(pts) < 3:
        return None
    g = Polygon(pts)
    if not g.is_valid:
        g = _nearest_part(shapely.make_valid(g))
    return g


@numba.njit("Tuple((float64[:], float64[:], boolean[:]))(float64[:], float64[:], float64[:], float64[:], "
            "float64[:, :], float64[:, :], float64)", cache=True)
def _cast_lines(ax, ay, bx, by, origins, normals, max_t):
    S = origins.shape[0]
    tm, tp = np.empty(S), np.empty(S)
    inside = np.empty(S, dtype=np.bool_)
    for i in range(S):
        tm[i], tp[i], inside[i] = _cast_line(ax, ay, bx, by, origins[i, 0], origins[i, 1], normals[i, 0],
                                             normals[i, 1], max_t)
    return tm, tp, inside


def cast_cross_sections(a: np.ndarray, b: np.ndarray, origins: np.ndarray, normals: np.ndarray,
                        max_t: float = 1e3) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Intersect lines o + t n with the edges (a, b) of a polygon.

    origins, normals: (S, 2). Returns (t_minus (S,), t_plus (S,), inside (S,)): the nearest
    boundary crossings below and above t = 0 (clipped to +-max_t) and whether o is inside
    (odd number of crossings for t > 0).

    An edge crosses a line where its two ends lie on different sides of it (side > 0 against
    <= 0). Each vertex's side is computed once, so the two edges meeting at a vertex on the line
    agree: a line through a vertex (a cross-section through the corner of the ego's box, say)
    counts one crossing there where the boundary passes through and none or two where it only
    touches, never a spurious odd or even count from rounding an edge parameter near 0 or 1.
    The same compiled cast as `Caster`, one line after another.
    """
    c = Caster(a, b)
    return _cast_lines(c.ax, c.ay, c.bx, c.by, np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 2),
                       np.ascontiguousarray(normals, dtype=np.float64).reshape(-1, 2), float(max_t))


def centre_line(polygon_ego, cfg: ManoeuvreConfig = ManoeuvreConfig()) -> np.ndarray:
    """Ground polygon ((M, 2) or shapely, ego frame m) -> centre line (K, 2), near to far, marched
    from the ego along +x (the planner's corridor march). The unseen ground between the ego's
    footprint and the polygon (the blind zone in front of the bumper) is filled first. Empty
    (0, 2) when the polygon does not reach the ego."""
    import shapely
    from shapely.geometry import Polygon, box

    poly = polygon_ego if isinstance(polygon_ego, shapely.Geometry) else Polygon(np.asarray(polygon_ego))
    if not poly.is_valid:
        poly = shapely.make_valid(poly)
    poly = _nearest_part(poly)
    if poly is None or poly.area < 1e-3:
        return np.zeros((0, 2))
    x_blind = -math.inf  # the filled blind zone reaches up to here (no width check there)
    if not poly.contains(shapely.points(0.0, 0.0)):
        foot = box(-EGO_LENGTH / 2, -EGO_WIDTH / 2 - 0.1, EGO_LENGTH / 2, EGO_WIDTH / 2 + 0.1)
        x0 = poly.bounds[0]
        x_blind = x0 + 1.0
        band = poly.intersection(box(x0 - 1.0, -1e4, x0 + 1.0, 1e4))
        poly = _nearest_part(shapely.make_valid(shapely.union(poly, shapely.union(foot, band).convex_hull)))
        if poly is None:
            return np.zeros((0, 2))
    a, b = _edges(poly)
    pts, _ = march_centre_line(a, b, (0.0, 0.0, 0.0), step_m=cfg.march_step_m, step_far_m=cfg.march_step_far_m,
                               far_from_m=cfg.march_far_from_m, max_length_m=cfg.max_length_m,
                               max_half_width_m=cfg.max_half_width_m, end_width_m=cfg.end_width_m,
                               kappa_max=cfg.kappa_max)
    if pts is None or len(pts) < 2:
        return np.zeros((0, 2))
    ss, cen = smooth_centre_line(pts, cfg.smooth_m, 0.5)
    if cfg.min_width_m > 0 and len(ss) >= 2:
        # cut where the corridor first gets narrower than the car (the planner's usable length)
        d = np.gradient(cen, ss, axis=0)
        hd = np.arctan2(d[:, 1], d[:, 0])
        lo, hi, ins = cast_cross_sections(a, b, cen, np.stack([-np.sin(hd), np.cos(hd)], 1), cfg.max_half_width_m)
        out = ~ins & ~np.append(ins[1:], False)  # outside at two sections in a row (one may graze an edge)
        narrow = (ins & (hi - lo < cfg.min_width_m)) | out
        narrow[0] = False
        narrow[cen[:, 0] < x_blind] = False
        if narrow.any():
            cen = cen[:max(int(np.argmax(narrow)), 1)]
    return cen


def classify_contour(contour: np.ndarray, rig: CameraRig, family: str | None,
                     cfg: ManoeuvreConfig = ManoeuvreConfig()) -> Manoeuvre:
    """Normalized contour (N, 2) in the rig image -> Manoeuvre (see the module docstring).
    A NaN or malformed contour gives command None with reason "bad_contour"."""
    fam = _family(family)
    c = np.asarray(contour, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or len(c) < 3 or not np.isfinite(c).all():
        return Manoeuvre(None, FAMILIES[fam], 0.0, 0.0, 0.0, float("nan"), "bad_contour", np.zeros((0, 2)))
    try:
        g = ground_polygon(c, rig, cfg.max_range_m, cfg.densify_px)
        if g is None:
            return Manoeuvre(None, FAMILIES[fam], 0.0, 0.0, 0.0, float("nan"), "no_ground_polygon", np.zeros((0, 2)))
        line = centre_line(g, cfg)
    except Exception as e:  # a pathological sample must not stop an evaluation
        return Manoeuvre(None, FAMILIES[fam], 0.0, 0.0, 0.0, float("nan"), f"error:{type(e).__name__}",
                         np.zeros((0, 2)))
    return classify_centre_line(line, fam, cfg)


# ----------------------------------------------------------------------------------------------
def _visible(cmd: str, ego_pose: np.ndarray, future: np.ndarray, road_yaw: float, reach_m: float) -> bool | None:
    """Whether the logged manoeuvre lies within the label's reach (the first reach_m of the future
    path): a turn whose heading change there is >= 30 deg, a lane change whose lateral displacement
    across the road (road_yaw: the episode's initial heading; straight multi-lane roads) is >= 1.5 m.
    None for follow_lane / go_straight (always visible)."""
    if cmd in ("go_straight", "follow_lane"):
        return None
    p = np.vstack([ego_pose[None], future])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1))])
    p = p[s <= reach_m]
    if cmd.startswith("turn"):
        dyaw = np.unwrap(p[:, 2]) - p[0, 2]
        return bool(np.abs(dyaw).max() >= math.radians(30.0))
    n = np.array([-math.sin(road_yaw), math.cos(road_yaw)])
    return bool(np.abs((p[:, :2] - p[0, :2]) @ n).max() >= 1.5)


def label_confusion(data_dir, max_episodes: int | None = None, cfg: ManoeuvreConfig = ManoeuvreConfig(),
                    reach_m: float = 45.0) -> dict:
    """Confusion of the label contours' manoeuvres (classify_contour, family from the command)
    vs the logged commands over a dataset folder (perception.data format).

    confusion[command][label]: counts ("none": unusable label); split into "visible" /
    "not_visible" by whether the logged future poses carry the manoeuvre out within the label's
    reach (see _visible: early frames of a turn or a lane change legitimately look straight).
    """
    from pathlib import Path

    files = sorted(Path(data_dir).glob("ep_*.npz"))[:max_episodes]
    keys = ("all", "visible", "not_visible")
    conf = {k: {c: {} for c in COMMANDS} for k in keys}
    for f in files:
        with np.load(f, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            rig = CameraRig.from_dict(meta["rig"])
            pose, fut = z["ego_pose"], z["future_pose"]
            for t in np.nonzero(z["valid"])[0]:
                cmd = COMMANDS[int(z["command"][t])]
                p = classify_contour(z["contour"][t], rig, family_of(cmd), cfg).command or "none"
                vis = _visible(cmd, pose[t], fut[t], float(pose[0, 2]), reach_m)
                for k in ("all", None if vis is None else ("visible" if vis else "not_visible")):
                    if k is not None:
                        conf[k][cmd][p] = conf[k][cmd].get(p, 0) + 1
                if vis is None:
                    conf["visible"][cmd][p] = conf["visible"][cmd].get(p, 0) + 1
    out = {"episodes": len(files), "reach_m": reach_m}
    for k in keys:
        n = sum(sum(v.values()) for v in conf[k].values())
        hits = sum(v.get(c, 0) for c, v in conf[k].items())
        out[k] = {"frames": n, "agreement": hits / n if n else float("nan"),
                  "per_command": {c: {"frames": sum(v.values()), "recall": v.get(c, 0) / max(1, sum(v.values()))}
                                  for c, v in conf[k].items() if v},
                  "confusion": {c: v for c, v in conf[k].items() if v}}
    out["config"] = cfg.to_dict()
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description="Confusion of label manoeuvres vs commands on a dataset "
                                 "(python -m perception.manoeuvre --data DIR): prints one JSON object.")
    ap.add_argument("--data", required=True)
    ap.add_argument("--max-episodes", type=int, default=None)
    ap.add_argument("--out", default=None, help="also write the JSON here")
    args = ap.parse_args(argv)
    res = label_confusion(args.data, args.max_episodes)
    text = json.dumps(res)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(json.dumps(res, indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    sys.exit(main())
