"""The mode selector (command -> one corridor) over classified candidate corridors.

Frames and units: ego frame (ISO 8855: x forward, y left, yaw CCW positive), metres, radians.

The manoeuvre classifier is perception's (`perception.manoeuvre`, the one classifier shared with
perception.evaluate's command accuracy); it is re-exported here as `classify_manoeuvre`
(= `classify_centre_line(centre, context)`), with `Manoeuvre` and `ManoeuvreConfig`.
Commands (perception.commands): 0 turn_left, 1 turn_right, 2 go_straight, 3 follow_lane,
4 change_lane_left, 5 change_lane_right.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace

import numpy as np

from perception.commands import COMMANDS, command_id
from perception.manoeuvre import CONTEXTS, Manoeuvre, ManoeuvreConfig, classify_centre_line, classify_manoeuvre  # noqa: F401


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
    # consensus stop line: the K samples are the model's uncertainty about the free space. The
    # chosen corridor's usable length (its stop line for the MPC) is capped at this quantile of
    # the usable lengths of the candidates that follow the same path (mean centre-line distance
    # < consensus_similar_m over their common first metres; candidates too short to compare, an
    # obstacle just ahead, always count). None: no cap (the chosen corridor's own far end). 0.2 of
    # 6 samples: the 2nd shortest, so two samples that stop are enough to stop the car
    stop_quantile: float | None = 0.2
    consensus_similar_m: float = 1.5
    consensus_min_compare_m: float = 3.0  # shorter candidates (an obstacle right ahead) always agree
    # stop memory: the chosen corridor's usable length is also capped at the shortest of the last
    # stop_memory_frames frames' (each less the distance driven since), so a stop line that one
    # frame's samples show holds for that many frames (0: off), in the planner contexts listed
    # (crossing traffic flickers in and out of the samples at a junction; on the highway the held
    # stop lines slowed the car: docs/experiments/closed_loop.md, "Stop memory")
    stop_memory_frames: int = 5
    stop_memory_contexts: tuple[str, ...] = ("intersection",)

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
    stop_cap_m: float | None = None  # the consensus cap applied to the corridor's usable length
    own_length_m: float | None = None  # the chosen corridor's usable length before the cap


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
        self.prev_cap_m: float | None = None  # the usable length the consensus cap left it
        self.prev_command: int | None = None
        self.kept_frames = 0
        self.stop_memory: list[tuple[int, float]] = []  # (frames ago, usable length left, m)

    def select(self, candidates: list[CandidateView], command: str | int,
               motion: tuple[float, float, float] | None = None, context: str | None = None) -> Selection:
        """motion: the current ego pose (dx, dy, dyaw) in the previous frame's ego frame (None:
        no previous corridor is used for hysteresis or fallback); context: the planner's
        ("intersection", "multi_lane", ...; None: unknown), which decides whether the stop memory
        applies."""
        cfg = self.cfg
        memory = cfg.stop_memory_frames > 0 and context in cfg.stop_memory_contexts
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
        # the stop memory moves with the ego (entries of the same command only)
        if prev is None or not memory:  # prev needs motion
            self.stop_memory = []
        else:
            d = float(np.hypot(motion[0], motion[1]))
            self.stop_memory = [(age + 1, left - d) for age, left in self.stop_memory
                                if age + 1 < cfg.stop_memory_frames]
        if np.isfinite(scores).any():
            i = int(np.nanargmax(scores))
            chosen = candidates[i].corridor
            own = float(chosen.usable_length)
            cap = self.consensus_length(candidates, i)
            if memory:
                now = own if cap is None else min(cap, own)
                remembered = min([left for _, left in self.stop_memory], default=float("inf"))
                self.stop_memory.append((0, now))
                if remembered < now:
                    cap = remembered
            if cap is not None and cap < own:
                chosen = capped(chosen, cap)
            self.prev_corridor = chosen
            self.prev_cap_m = float(chosen.usable_length) if chosen is not candidates[i].corridor else None
            self.prev_command = command_id(command)
            self.kept_frames = 0
            return Selection(i, "selected", chosen, scores, reasons, 0,
                             stop_cap_m=None if cap is None else float(min(cap, own)), own_length_m=own)
        # fallback: keep the previous corridor, moved into this frame
        kept = None
        if prev is not None and self.kept_frames < cfg.keep_max_frames:
            try:
                kept = prev.transformed(*motion)
            except Exception:
                kept = None
        if kept is not None and kept.ok and self.prev_cap_m is not None:
            # the consensus cap travels with the kept corridor (moved by the ego's progress)
            kept = capped(kept, self.prev_cap_m - float(np.hypot(motion[0], motion[1])))
        if kept is not None and kept.ok and kept.usable_length >= cfg.keep_min_length_m:
            self.prev_cap_m = float(kept.usable_length) if self.prev_cap_m is not None else None
            self.kept_frames += 1
            self.prev_corridor = kept
            return Selection(-1, "fallback_keep", kept, scores, reasons, self.kept_frames)
        self.prev_corridor = None
        self.prev_cap_m = None
        self.kept_frames = 0
        return Selection(-1, "fallback_brake", None, scores, reasons, 0)

    def restart_stop_memory(self, length_m: float) -> None:
        """Forget the remembered stop lines; this frame's is length_m (m, the chosen corridor's
        usable length as the planner drives it: corridor_planner.departure)."""
        self.stop_memory = [(0, float(length_m))]

    def consensus_length(self, candidates: list[CandidateView], chosen: int) -> float | None:
        """The `stop_quantile` quantile (m) of the usable lengths of the candidates that agree with
        candidate `chosen` on the path (itself included); None when the cap is off. Candidates
        without a corridor (failed back-projection) carry no length evidence and are left out;
        infeasible ones that are merely short (an obstacle right ahead) count with their length."""
        cfg = self.cfg
        if cfg.stop_quantile is None:
            return None
        ref = candidates[chosen].corridor
        lengths = []
        for j, cv in enumerate(candidates):
            cor = cv.corridor
            if cor is None or len(cor.s) < 2:
                continue
            if j != chosen and not cor.ok and cor.reason not in ("too_short", "too_narrow"):
                continue
            length = max(0.0, float(cor.usable_length))
            if j != chosen and length >= cfg.consensus_min_compare_m:
                if centreline_distance(cor, ref, min(cfg.compare_length_m, length)) >= cfg.consensus_similar_m:
                    continue
            lengths.append(length)
        return float(np.quantile(np.asarray(lengths), float(cfg.stop_quantile)))


def capped(cor, length_m: float):
    """The corridor with its usable length (the MPC's stop line) capped at length_m (m); the
    polygon and the centre line are unchanged."""
    return replace(cor, usable_length=float(min(cor.usable_length, max(0.0, length_m))))
