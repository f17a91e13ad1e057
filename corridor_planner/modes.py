"""Manoeuvre classification of corridors and the mode selector (command -> one corridor).

Frames and units: ego frame (ISO 8855: x forward, y left, yaw CCW positive), metres, radians.

`classify_manoeuvre` works on an ego-frame centre line (any source: a planner corridor, a label's
future poses, a predicted contour's centre line), so perception's metrics can use it as well.
Commands (perception.commands): 0 turn_left, 1 turn_right, 2 go_straight, 3 follow_lane,
4 change_lane_left, 5 change_lane_right.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import numpy as np

from perception.commands import COMMANDS, INTERSECTION_COMMANDS, MULTILANE_COMMANDS, command_id

CONTEXTS = {None: COMMANDS, "intersection": INTERSECTION_COMMANDS, "multi_lane": MULTILANE_COMMANDS}


@dataclass(frozen=True)
class ManoeuvreConfig:
    """Thresholds of the classifier (metres, degrees)."""

    eval_length_m: float = 40.0  # features are measured over the first this-many metres of path
    end_window_m: float = 4.0  # headings at the start and the end: chords over this length
    min_length_m: float = 6.0  # shorter centre lines are "unknown" (compatible with everything)
    turn_deg: float = 40.0  # |heading change| for a turn (primary label)
    turn_min_deg: float = 10.0  # ... still compatible with a turn above this (the tail of a turn)
    straight_max_deg: float = 20.0  # go_straight compatible below this
    follow_max_deg: float = 45.0  # follow_lane compatible below this (roads curve)
    lane_change_m: float = 1.5  # |lateral offset| for a lane change (primary label)
    lane_change_min_m: float = 0.8  # ... still compatible with a lane change above this
    lane_keep_max_m: float = 1.5  # go_straight / follow_lane compatible below this
    lane_change_max_deg: float = 12.0  # lane changes have a small net heading change
    lane_change_straight_deg: float = 3.0  # ... below this the heading profile is not checked
    lane_change_overshoot_deg: float = 3.0  # ... else the heading must swing back by this much

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass(frozen=True)
class Manoeuvre:
    """Classification of one centre line.

    command: the primary label (a command name); compatible: every command the geometry allows;
    heading_change_deg: end heading minus start heading (left +); lateral_offset_m: offset of the
    end point from the line through the start along the mean of the start and end headings (left +;
    ~0 for a constant-curvature turn, ~the lane width for a lane change); length_m: evaluated length.
    """

    command: str
    compatible: tuple[str, ...]
    heading_change_deg: float
    lateral_offset_m: float
    length_m: float

    def to_dict(self) -> dict:
        return asdict(self)


def _point_at(s: np.ndarray, pts: np.ndarray, q: float) -> np.ndarray:
    return np.array([np.interp(q, s, pts[:, 0]), np.interp(q, s, pts[:, 1])])


def classify_manoeuvre(centre: np.ndarray, context: str | None = None,
                       cfg: ManoeuvreConfig = ManoeuvreConfig()) -> Manoeuvre:
    """Ego-frame centre line (S, 2), m, ordered along the direction of travel -> Manoeuvre.

    context: None (all six commands), "intersection" (turn_left, turn_right, go_straight) or
    "multi_lane" (follow_lane, change_lane_left, change_lane_right): restricts the labels.
    Straight corridors are compatible with both go_straight and follow_lane (geometry alone cannot
    tell them apart); the primary label then follows the context (follow_lane without one).
    """
    if context not in CONTEXTS:
        raise ValueError(f"unknown context {context!r}; expected one of {list(CONTEXTS)}")
    allowed = CONTEXTS[context]
    c = np.asarray(centre, dtype=np.float64).reshape(-1, 2)
    c = c[np.isfinite(c).all(1)]
    if len(c) >= 2:
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
    else:
        s = np.zeros(len(c))
    L = float(s[-1]) if len(s) else 0.0
    if L < cfg.min_length_m:
        default = "go_straight" if context == "intersection" else "follow_lane"
        return Manoeuvre(default, tuple(allowed), 0.0, 0.0, L)
    D = min(L, cfg.eval_length_m)
    w = min(cfg.end_window_m, D / 2)
    p0, p1 = _point_at(s, c, 0.0), _point_at(s, c, w)
    q0, q1 = _point_at(s, c, D - w), _point_at(s, c, D)
    h0 = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
    # the end heading follows the path (unwrapped) so that turns beyond 180 deg stay signed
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
    if dd >= cfg.turn_deg:
        primary = "turn_left" if left_turn else "turn_right"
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
    return Manoeuvre(primary, comp_allowed, math.degrees(dpsi), float(lateral), D)


# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SelectorConfig:
    """Scoring and hysteresis of the mode selector (metres)."""

    min_usable_length_m: float = 6.0  # a candidate must be at least this long (usable)
    length_ref_m: float = 40.0  # usable length that scores 1
    width_ref_m: float = 0.5  # clearance (min width - vehicle width) that scores 1
    w_length: float = 1.0
    w_width: float = 0.3
    w_primary: float = 0.6  # bonus when the command is the candidate's primary label
    straight_is_compatible: bool = True  # straight corridors qualify for every command
    w_stay: float = 0.5  # hysteresis: bonus for the corridor chosen last frame
    similar_m: float = 0.8  # mean centre-line distance under which two corridors are "the same"
    compare_length_m: float = 25.0
    keep_max_frames: int = 30  # fallback: the previous corridor is kept at most this many frames
    keep_min_length_m: float = 4.0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class CandidateView:
    """What the selector needs of one candidate: its corridor (or None) and its manoeuvre."""

    corridor: object | None  # corridor_planner.corridor.Corridor
    manoeuvre: Manoeuvre | None
    ok: bool
    reason: str = "ok"


@dataclass
class Selection:
    """The selector's decision. index: chosen candidate (-1: none); mode: "selected",
    "fallback_keep" (the previous corridor, moved into this frame) or "fallback_brake";
    scores (K,): NaN for rejected candidates; reasons: why each candidate was rejected."""

    index: int
    mode: str
    corridor: object | None
    scores: np.ndarray
    reasons: list[str] = field(default_factory=list)
    kept_frames: int = 0


def centreline_distance(cor_a, cor_b, length_m: float = 25.0, motion=None) -> float:
    """Mean lateral distance (m) of corridor a's centre line from corridor b's over the first
    length_m metres. motion: the pose (dx, dy, dyaw) of a's ego frame in b's (None: the same frame)."""
    s = np.arange(0.0, min(length_m, cor_a.s[-1]) + 1e-9, 1.0)  # from the ego forward
    if len(s) < 2:
        return float("inf")
    pts = cor_a.interp(s)["centre"]
    if motion is not None:
        dx, dy, dyaw = motion
        c, sn = np.cos(dyaw), np.sin(dyaw)
        pts = np.stack([c * pts[:, 0] - sn * pts[:, 1] + dx, sn * pts[:, 0] + c * pts[:, 1] + dy], 1)
    sb, e = cor_b.project(pts)
    keep = (sb >= 0) & (sb <= cor_b.s[-1])
    if keep.sum() < 2:
        return float("inf")
    return float(np.mean(np.abs(e[keep])))


class ModeSelector:
    """Picks the candidate corridor for the command, with hysteresis and a fallback.

    A candidate qualifies when its corridor is usable (feasible: passes the width check, at least
    `min_usable_length_m` long) and its manoeuvre is compatible with the command. Qualifying
    candidates are scored by usable length, clearance, primary label and (hysteresis) closeness
    to the corridor chosen in the previous frame. When none qualifies, the previous corridor is
    kept (moved into the current ego frame) for at most `keep_max_frames` frames while it is long
    enough — the MPC's stop line then slows the car — and otherwise the selector asks to brake.
    """

    def __init__(self, cfg: SelectorConfig = SelectorConfig()):
        self.cfg = cfg
        self.reset()

    def reset(self):
        self.prev_corridor = None
        self.prev_command: int | None = None
        self.kept_frames = 0

    def select(self, candidates: list[CandidateView], command: str | int,
               motion: tuple[float, float, float] | None = None) -> Selection:
        """motion: the current ego pose (dx, dy, dyaw) in the previous frame's ego frame (None:
        no previous corridor is used for hysteresis or fallback)."""
        cfg = self.cfg
        cmd = COMMANDS[command_id(command)]
        prev = None  # the previous corridor, in the previous frame (compared via `motion`)
        if self.prev_corridor is not None and motion is not None and self.prev_command == command_id(command):
            prev = self.prev_corridor
        K = len(candidates)
        scores = np.full(K, np.nan)
        reasons = []
        similar = np.zeros(K, bool)
        for i, cv in enumerate(candidates):
            cor, man = cv.corridor, cv.manoeuvre
            if not cv.ok or cor is None:
                reasons.append(cv.reason if not cv.ok else "no_corridor")
                continue
            if not cor.ok:
                reasons.append(f"corridor_{cor.reason}")
                continue
            if cor.usable_length < cfg.min_usable_length_m:
                reasons.append("too_short")
                continue
            if man is not None and cmd not in man.compatible:
                # a straight corridor does not contradict a turn or a lane change that lies
                # beyond it (approaching the junction, lane change not started or finished)
                straight = "go_straight" in man.compatible or "follow_lane" in man.compatible
                if not (cfg.straight_is_compatible and straight):
                    reasons.append(f"manoeuvre_{man.command}")
                    continue
            reasons.append("ok")
            clearance = cor.min_width(cor.usable_length) - cor.config.vehicle_width_m
            sc = cfg.w_length * min(cor.usable_length / cfg.length_ref_m, 1.0)
            sc += cfg.w_width * float(np.clip(clearance / cfg.width_ref_m, 0.0, 1.0))
            if man is not None and man.command == cmd:
                sc += cfg.w_primary
            if prev is not None and prev.ok:
                if centreline_distance(cor, prev, cfg.compare_length_m, motion) < cfg.similar_m:
                    similar[i] = True
                    sc += cfg.w_stay
            scores[i] = sc
        if np.isfinite(scores).any():
            i = int(np.nanargmax(scores))
            self.prev_corridor = candidates[i].corridor
            self.prev_command = command_id(command)
            self.kept_frames = 0
            return Selection(i, "selected", candidates[i].corridor, scores, reasons, 0)
        # fallback: keep the previous corridor, moved into this frame
        kept = None
        if prev is not None and self.kept_frames < cfg.keep_max_frames:
            try:
                kept = prev.transformed(*motion)
            except Exception:
                kept = None
        if kept is not None and kept.ok and kept.usable_length >= cfg.keep_min_length_m:
            self.kept_frames += 1
            self.prev_corridor = kept
            return Selection(-1, "fallback_keep", kept, scores, reasons, self.kept_frames)
        self.prev_corridor = None
        self.kept_frames = 0
        return Selection(-1, "fallback_brake", None, scores, reasons, 0)
