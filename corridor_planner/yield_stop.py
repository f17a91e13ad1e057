"""The yield stop line: at a junction the car waits where the model's yield head says it would stop.

The corridors and their obstacle stop lines keep the car out of what the image shows now. A car
that will be in the crossing when the ego gets there is not in any corridor yet. The yield head
(perception.yield_head, on the same image features) learned a privileged gap check's decision: its
probability that the ego should wait now and the stop line it would wait at (the front bumper's
arc length from the ego's centre along the route). When the probability exceeds the threshold,
the chosen corridor ends there (CorridorPlanner's `stop_line_m`), whichever corridor is driven.

Commitment, as in the gap checks: a stop line the car can no longer reach with `commit_decel`
(its front bumper would need more than that to stop before it) is ignored. A car that is already
in the crossing goes on through rather than braking to a halt in it.

Frames and units: ego frame, metres, m/s.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

from perception.labels import EGO_LENGTH

__all__ = ["YieldStopConfig", "yield_stop_line"]


@dataclass(frozen=True)
class YieldStopConfig:
    enabled: bool = True  # plan() uses the model's yield head when the checkpoint has one
    threshold: float | None = None  # yield above this probability (None: the head's own)
    contexts: tuple[str, ...] = ("intersection",)  # planner contexts in which it applies
    commit_decel: float = 4.5  # m/s^2: a stop line that needs more than this is ignored (committed)
    vehicle_length_m: float = EGO_LENGTH

    def to_dict(self) -> dict:
        return asdict(self)


def yield_stop_line(prob: float, stop_m: float, speed: float, cfg: YieldStopConfig,
                    threshold: float) -> tuple[float | None, str]:
    """The yield head's output for one image (probability, stop distance m) at the ego's speed (m/s)
    -> (the stop line for the planner (front-bumper arc length, m) or None, why: "go", "yield",
    "committed")."""
    if not prob > threshold:
        return None, "go"
    room = float(stop_m) - cfg.vehicle_length_m / 2
    v = max(float(speed), 0.0)
    if v * v > 2.0 * cfg.commit_decel * max(room, 0.0) and v > 0.5:
        return None, "committed"
    return max(float(stop_m), 0.0), "yield"
