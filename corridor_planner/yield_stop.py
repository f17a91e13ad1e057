"""The yield stop line: at a junction the car waits where the model's yield head says it would stop.

The corridors and their obstacle stop lines keep the car out of what the image shows now. A car
that will be in the crossing when the ego gets there is not in any corridor yet. The yield head
(perception.yield_head, on the same image features) learned a privileged gap check's decision: its
probability that the ego should wait now and the stop line it would wait at (the front bumper's
arc length from the ego's centre along the route). When the probability exceeds the threshold,
the chosen corridor ends there (CorridorPlanner's `stop_line_m`), whichever corridor is driven.

Commitment, as in the gap checks: a stop line the car can no longer reach with `commit_decel`
(its front bumper would need more than that to stop before it, `overshoot_m` past it allowed) is
ignored. A car that is already in the crossing goes on through rather than braking to a halt in it.

Resuming (`YieldGate`, one per planner): a car that waits at the line starts again only after
`resume_frames` calls in a row with the probability under `resume_threshold`. One image shows no
speeds, so the decision flickers while cross traffic passes; a car that starts on one flicker
creeps over the line and is committed before the next. Optionally (`go_hold_frames`) a car that
resumed keeps going for a while unless the head is nearly sure it must wait (`go_hold_abort`): from
rest it needs a second or more to leave the line, and the head's next flicker would stop it there.

A checkpoint with a standing yield head (perception.yield_head --as-standing-head) decides at a
standstill from that head, whose probabilities are sharper: the gate then resumes under
`standing_resume_threshold` instead (the caller says which head decided:
`ContourDiffPolicy.standing_head_decides`).

History (`YieldHistory`, one per planner): a head that compares the image with the one
`history_lag_s` before (perception.yield_head) gets the features of the earlier call closest to
that age; the planner keeps them, so no image is encoded twice.

Frames and units: ego frame, metres, m/s, seconds.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from perception.labels import EGO_LENGTH

__all__ = ["YieldGate", "YieldHistory", "YieldStopConfig", "yield_stop_line"]


@dataclass(frozen=True)
class YieldStopConfig:
    enabled: bool = True  # plan() uses the model's yield head when the checkpoint has one
    threshold: float | None = None  # yield above this probability (None: the head's own)
    # per-command thresholds, ((command, threshold), ...), before `threshold` (e.g. a lower one for
    # a command whose waits the head ranks well but scores low)
    command_thresholds: tuple = ()
    contexts: tuple[str, ...] = ("intersection",)  # planner contexts in which it applies
    commit_decel: float = 4.5  # m/s^2: a stop line that needs more than this is ignored (committed)
    overshoot_m: float = 1.0  # ... stopping this far past the line still counts as stopping before it
    # a waiting car (speed < standstill_mps) goes again after resume_frames calls in a row with the
    # probability below resume_threshold (None: the yield threshold; 1: no hysteresis)
    # (0.35 and 2: with the shipped head on seeds 9000-9019 5 collisions, 49 successes of 60 junction
    # episodes; no hysteresis 10 / 48, 0.2 and 3 calls 5 / 43; docs/experiments/closed_loop.md, session 15)
    # 3 calls since session 28: the standing head's false resumes (p 0.33-0.39 for two calls while
    # the gap check says wait, turn_left 10134 and 10140) go. With the shipped heads, paired on 90
    # fresh junction episodes (10150-10179): 4 / 1 / 77 / 9 (collisions / off-road / successes /
    # timeouts) against 6 / 0 / 77 / 7 with 2 calls; tuning seeds 9000-9019: 1 / 0 / 58 / 1 against
    # 1 / 0 / 59 / 0 (docs/experiments/closed_loop.md, sessions 27-28)
    resume_threshold: float | None = 0.35
    resume_frames: int = 3
    standstill_mps: float = 0.5
    # a car that resumed keeps going for go_hold_frames calls (0: off), or until it is faster
    # than go_hold_until_mps, unless the probability reaches go_hold_abort. Without it a car that
    # starts from a standstill is stopped again by the next call above the threshold, 0.1-0.5 s
    # later and still at the line (go_straight 9005 with session 23's head yhP2: it started at
    # steps 205 and 209 and stood again at 207 and 214, the gap check saying go). 20 calls: on
    # the 60 junction episodes of seeds 9000-9019, 2 / 2 / 47 / 11 -> 1 / 2 / 49 / 10 (collisions /
    # off-road / successes / timeouts; docs/experiments/closed_loop.md, session 23)
    go_hold_frames: int = 20
    go_hold_until_mps: float = 3.0
    go_hold_abort: float = 0.95
    # the resume threshold when a standing head (perception.yield_head --as-standing-head) decides
    # at the standstill, instead of resume_threshold (None: resume_threshold). Its probabilities are
    # sharper than the one-image head's: on 36 held-out expert episodes with waits at the line
    # (collect --stop-at-line 0.5 --line-hold 0 3), under 0.5 it lets go on 47 % of the standing
    # frames the gap check lets go and on 9 % of those it holds, where the one-image head under 0.35
    # does on 38 % and 28 %. Tuning seeds 9000-9019: 0.35 -> 0 / 1 / 47 / 13, 0.5 -> 0 / 1 / 52 / 8
    # (docs/experiments/closed_loop.md, session 25)
    standing_resume_threshold: float | None = 0.5
    vehicle_length_m: float = EGO_LENGTH

    def __post_init__(self):
        from perception.commands import command_value_pairs

        object.__setattr__(self, "command_thresholds", command_value_pairs(
            self.command_thresholds, "yield_stop.command_thresholds", 0.0, 1.0, "a probability in [0, 1]"))
        if int(self.go_hold_frames) != self.go_hold_frames or self.go_hold_frames < 0:
            raise ValueError(f"yield_stop.go_hold_frames must be a whole number of calls >= 0, not {self.go_hold_frames!r}")
        if not 0.0 <= float(self.go_hold_abort) <= 1.0:
            raise ValueError(f"yield_stop.go_hold_abort must be a probability in [0, 1], not {self.go_hold_abort!r}")

    def threshold_for(self, command: str | None) -> float | None:
        """The threshold set for `command` (command_thresholds, else `threshold`; None: the head's)."""
        return dict(self.command_thresholds).get(command, self.threshold)

    def to_dict(self) -> dict:
        return asdict(self)


def yield_stop_line(prob: float, stop_m: float, speed: float, cfg: YieldStopConfig,
                    threshold: float) -> tuple[float | None, str]:
    """The yield head's output for one image (probability, stop distance m) at the ego's speed (m/s)
    -> (the stop line for the planner (front-bumper arc length, m) or None, why: "go", "yield",
    "committed")."""
    if not prob > threshold:
        return None, "go"
    room = float(stop_m) - cfg.vehicle_length_m / 2 + cfg.overshoot_m
    v = max(float(speed), 0.0)
    if v * v > 2.0 * cfg.commit_decel * max(room, 0.0) and v > 0.5:
        return None, "committed"
    return max(float(stop_m), 0.0), "yield"


class YieldGate:
    """yield_stop_line with the resume hysteresis (see the module docstring); one per planner,
    reset with it."""

    def __init__(self, cfg: YieldStopConfig):
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.waiting = False
        self.calm = 0  # calls in a row under the resume threshold while waiting
        self.going = 0  # calls left of the go hold after a resume
        self.resumed = False  # the last call resumed a waiting car
        self.last_stop_m: float | None = None

    def step(self, prob: float, stop_m: float, speed: float, threshold: float,
             standing_head: bool = False) -> tuple[float | None, str]:
        """-> (stop line (front-bumper arc length, m) or None, why: go, yield, committed, hold,
        going (a yield overruled by the go hold after a resume)). standing_head: the probability
        comes from a standing head (its own resume threshold, `standing_resume_threshold`)."""
        cfg = self.cfg
        self.resumed = False
        if self.going > 0:
            self.going -= 1
            if float(speed) >= cfg.go_hold_until_mps:
                self.going = 0
            elif float(prob) < cfg.go_hold_abort:
                return None, ("going" if prob > threshold else "go")
            else:
                self.going = 0
        line, why = yield_stop_line(prob, stop_m, speed, cfg, threshold)
        if why == "yield":
            self.calm = 0
            self.waiting = float(speed) < cfg.standstill_mps or self.waiting
            self.last_stop_m = line
            return line, why
        if why == "committed":
            self.waiting, self.calm = False, 0
            return None, why
        if self.waiting and float(speed) < cfg.standstill_mps:
            resume = threshold if cfg.resume_threshold is None else float(cfg.resume_threshold)
            if standing_head and cfg.standing_resume_threshold is not None:
                resume = float(cfg.standing_resume_threshold)
            self.calm = self.calm + 1 if prob < resume else 0
            if self.calm < max(int(cfg.resume_frames), 1):
                return max(float(stop_m), 0.0), "hold"
            self.going = int(cfg.go_hold_frames)  # validated >= 0
            self.resumed = True
        self.waiting, self.calm = False, 0
        return None, why


class YieldHistory:
    """The image features of a planner's earlier calls, for a yield head with an earlier image.

    `push(t_s, features)` after each call (t_s: the call's time, s, increasing); `earlier(t_s,
    lag_s)`: the features of the latest call at least lag_s before t_s (within tol_s), else of the
    oldest call kept (an episode younger than the lag: the data's earlier image is then the
    episode's first), None before any call. Calls older than what the lag needs are dropped."""

    def __init__(self, tol_s: float = 0.05):
        self.tol_s = float(tol_s)
        self.reset()

    def reset(self) -> None:
        self._items: list[tuple[float, object]] = []

    def earlier(self, t_s: float, lag_s: float):
        if not self._items:
            return None
        best = None
        for t, f in self._items:
            if t_s - t >= lag_s - self.tol_s:
                best = f
        return self._items[0][1] if best is None else best

    def push(self, t_s: float, features, lag_s: float) -> None:
        if self._items and t_s < self._items[-1][0]:
            raise ValueError(f"yield history: time went back ({t_s} s after {self._items[-1][0]} s)")
        self._items.append((float(t_s), features))
        # keep the newest call at least lag_s old (and everything after it)
        old = [i for i, (t, _) in enumerate(self._items) if t_s - t >= lag_s - self.tol_s]
        if old:
            del self._items[:old[-1]]
