"""The departure extension: a car that starts again after waiting at a junction gets a corridor
long enough to clear the crossing briskly.

The labels are the ego's own footprints over the next 4 s (perception.labels), so a car standing
at a junction's line sees corridors of the expert that waited there: its own footprint and a metre
or two more (5-6.5 m of usable length on go_straight 10039, all six samples). When the yield gate
lets the car go, the MPC must still stop the front bumper before those lines, and the car crawls
across the crossing: 0 -> 3 m/s in 2.5 s against the expert's 0 -> 8 m/s in 3 s, long enough for
a crossing car to reach it (docs/experiments/closed_loop.md, session 24). The samples grow as the
car moves (10-21 m at 3 m/s), but the first seconds are spent in the crossing.

The expert's gap check, whose decisions the yield head learned, lets the car go only when it
clears the crossing accelerating at 3 m/s^2 towards its cruise speed (closed_loop.expert,
`go_acceleration`); a car that crosses at half that speed is not safe in the gap the head found.
So after the yield gate resumes a waiting car (corridor_planner.yield_stop), until the car is
`max_speed_mps` fast or has driven `distance_m`, the chosen corridor is continued straight along
its far end's heading, as wide as its last usable section (at least the car + 2 `clearance_m`),
until its usable length is `min_length_m + lookahead_s x speed`, while the car has not yet reached
`extend_below_mps`; after that, for `own_length_commands` (go_straight), the chosen sample's own
usable length, and for the other commands the departure ends. The departure replaces the
samples' consensus cap and stop memory (at a standstill they show the waiting, not an obstacle),
never the direct checks: the obstacle stop line is applied to the extended corridor with the same
obstacle mask, and the caller's and the yield head's stop lines still bind (a new yield ends the
departure). Without an obstacle mask nothing is extended.

Frames and units: ego frame (ISO 8855: x forward, y left), metres, m/s.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon

from corridor_planner.corridor import Corridor, build_corridor

__all__ = ["Departure", "DepartureConfig", "extend_corridor"]


@dataclass(frozen=True)
class DepartureConfig:
    enabled: bool = True
    contexts: tuple[str, ...] = ("intersection",)  # planner contexts in which it applies
    # ... for these commands: on turn_left, 60 junction episodes of seeds 9000-9019 turned 3
    # timeouts into 2 collisions (the yield head's go for oncoming traffic is wrong more often,
    # and the slow car had not yet reached the other's path); go_straight 17 -> 20 and turn_right
    # 20 -> 20 successes, no collision (docs/experiments/closed_loop.md, session 24)
    commands: tuple[str, ...] = ("go_straight", "turn_right")
    # the usable length (front-bumper arc length) the extension reaches: min_length_m +
    # lookahead_s x the ego's speed
    min_length_m: float = 12.0
    lookahead_s: float = 2.0
    # until the car first reaches this speed the corridor is extended; from then on (a moving
    # car's samples are evidence again, also when it slows down later) the departure ends, or,
    # for own_length_commands, it goes on with the chosen sample's own usable length instead of
    # the consensus cap and the stop memory. go_straight crosses two streams: without that phase
    # the car crawled on at ~3 m/s behind the caps and was hit in 3 of 20 (seeds 9000-9019; 0 with
    # it). turn_right only joins the near lane: the phase changed none of its 20 there, and on
    # traffic 0.75 (turn_right 10056) it drove 2 m further towards a car in the exit lane and hit
    # it (docs/experiments/closed_loop.md, session 24)
    extend_below_mps: float = 3.0
    own_length_commands: tuple[str, ...] = ("go_straight",)
    # commands whose extension follows an arc of the usable end's curvature (|curvature| at most
    # arc_max_curvature, 1/m) instead of a straight line: the rest of a turn (empty: all straight)
    arc_commands: tuple[str, ...] = ()
    arc_max_curvature: float = 0.15
    # a yield ("yield" / "hold") -> "go" decision of the yield gate while the car is moving slower
    # than this (m/s) also starts a departure (0: only a resume from a standstill does)
    moving_resume_below_mps: float = 0.0
    max_speed_mps: float = 8.0  # only while the ego is slower than this ...
    distance_m: float = 30.0  # ... and has driven less than this since it resumed
    clearance_m: float = 0.3  # the extension is at least the car's width + this each side
    overlap_m: float = 1.0  # the extension starts this far before the corridor's usable end

    def __post_init__(self):
        from perception.commands import COMMANDS

        object.__setattr__(self, "commands", tuple(self.commands))
        object.__setattr__(self, "own_length_commands", tuple(self.own_length_commands))
        object.__setattr__(self, "arc_commands", tuple(self.arc_commands))
        unknown = [c for c in self.commands + self.own_length_commands + self.arc_commands if c not in COMMANDS]
        if unknown:
            raise ValueError(f"departure.commands / own_length_commands: unknown command(s) {unknown}; known: {list(COMMANDS)}")
        if not self.min_length_m > 0:
            raise ValueError(f"departure.min_length_m must be > 0 m, not {self.min_length_m!r}")
        if self.clearance_m < 0 or self.overlap_m < 0 or self.lookahead_s < 0 or self.distance_m < 0:
            raise ValueError("departure.clearance_m, overlap_m, lookahead_s and distance_m must be >= 0")
        if not self.arc_max_curvature >= 0 or not self.moving_resume_below_mps >= 0:
            raise ValueError("departure.arc_max_curvature and moving_resume_below_mps must be >= 0")

    def reach_m(self, speed: float) -> float:
        """The usable length (m) the extension reaches at the ego's speed (m/s)."""
        return self.min_length_m + self.lookahead_s * max(float(speed), 0.0)

    def to_dict(self) -> dict:
        return asdict(self)


class Departure:
    """The departure's progress across planning calls (one per planner, reset with it)."""

    def __init__(self, cfg: DepartureConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.left_m: float | None = None  # distance left (m); None: no departure
        self.extending = False  # it has not yet reached extend_below_mps
        self.prev_why: str | None = None  # the yield gate's decision at the previous call

    def step(self, resumed: bool, command: str, context: str | None, speed: float,
             moved_m: float | None, why: str, stop_line: bool) -> str | None:
        """One call: resumed (the yield gate resumed a waiting car at this call), the command
        given, the planner context, the ego's speed (m/s), the distance moved since the last call
        (m; None: unknown), the yield gate's decision and whether a stop line binds this call ->
        "extend", "own_length" or None (no departure this call)."""
        cfg = self.cfg
        moving_go = (self.prev_why in ("yield", "hold") and why == "go"
                     and 0.0 < float(speed) < cfg.moving_resume_below_mps)
        self.prev_why = why
        if (resumed or moving_go) and cfg.enabled and context in cfg.contexts and command in cfg.commands:
            self.left_m, self.extending = float(cfg.distance_m), True
        elif self.left_m is not None and moved_m is not None:
            self.left_m -= float(moved_m)
        if self.left_m is not None and (self.left_m <= 0.0 or float(speed) >= cfg.max_speed_mps
                                        or why in ("yield", "hold")):
            self.left_m = None
        if self.left_m is None or stop_line:
            return None
        if float(speed) >= cfg.extend_below_mps:
            self.extending = False  # from here on the samples' own lengths ...
            if command not in cfg.own_length_commands:  # ... or the usual caps
                self.left_m = None
                return None
        return "extend" if self.extending else "own_length"


def extend_corridor(cor: Corridor, length_m: float, cfg: DepartureConfig = DepartureConfig(),
                    arc: bool = False) -> Corridor | None:
    """The corridor continued straight from its usable end until its usable length is at least
    length_m (front-bumper arc length, m), rebuilt with its own CorridorConfig; None when the
    corridor is not ok, is already that long, or the extended one is no longer (a polygon the
    union breaks). cor: ego frame, m. The extension is a rectangle along the heading at the usable
    end, centred where that section is, as wide as it (at least vehicle width + 2 clearance_m),
    from overlap_m before the end to length_m + 1 m (the rebuilt centre line is smoothed).
    arc: the extension is a band of the same width along the arc that keeps the centre line's
    curvature there (clipped to cfg.arc_max_curvature) instead of a rectangle."""
    if cor is None or not cor.ok or len(cor.s) < 2 or cor.usable_length >= length_m:
        return None
    s_end = float(min(cor.usable_length, cor.s[-1]))
    q = cor.interp(np.array([max(s_end - cfg.overlap_m, 0.0)]))
    c, h = q["centre"][0], float(q["heading"][0])
    lo, hi = float(q["lo"][0]), float(q["hi"][0])
    half = max(0.5 * (hi - lo), 0.5 * cor.config.vehicle_width_m + cfg.clearance_m)
    t = np.array([np.cos(h), np.sin(h)])
    n = np.array([-np.sin(h), np.cos(h)])
    mid = c + 0.5 * (hi + lo) * n
    reach = float(length_m) + 1.0 - (s_end - cfg.overlap_m)
    if arc:
        k = float(np.clip(np.interp(max(s_end - cfg.overlap_m, 0.0), cor.s, cor.curvature),
                          -cfg.arc_max_curvature, cfg.arc_max_curvature))
        u = np.linspace(0.0, reach, max(int(np.ceil(reach / 0.5)) + 1, 2))
        yaw = h + k * u  # constant curvature: heading grows linearly with arc length
        if abs(k) > 1e-9:
            pts = mid + np.stack([(np.sin(yaw) - np.sin(h)) / k, (np.cos(h) - np.cos(yaw)) / k], 1)
        else:
            pts = mid + u[:, None] * t
        band = shapely.LineString(pts).buffer(half, cap_style="flat")
    else:
        a, b = mid, mid + reach * t
        band = Polygon([a - half * n, b - half * n, b + half * n, a + half * n])
    merged = shapely.union(cor.polygon, band)
    if merged.geom_type != "Polygon":
        return None
    out = build_corridor(merged, cor.config)
    if not out.ok or out.usable_length <= cor.usable_length:
        return None
    return out
