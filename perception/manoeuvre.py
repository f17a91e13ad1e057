"""The one manoeuvre classifier: a corridor -> the command it carries out.

Used by `perception.evaluate` (command accuracy) and by the planner's mode selection.

A corridor's centre line is taken on the ground (ego frame, m): the contour is back-projected
through the rig (points above the horizon or past `max_range_m` clipped along their ray), the
polygon rasterised in a bird's-eye grid, and its cells binned in rings of distance from the ego;
each ring's mean cell is a centre-line point, near to far. From the centre line:
- end heading theta_e (rad, left +): direction over its last quarter;
- end bearing alpha = atan2(y_e, x_e);
- residual lateral offset r = y_e - L (1 - cos theta_e) / theta_e (what is left after the offset a
  circular arc with the same end heading would have): a lane change shifts sideways and comes back
  parallel, a curve does not.
Intersection family (turn_left / turn_right / go_straight): by theta_e and alpha.
Road family (follow_lane / change_lane_left / change_lane_right): by r.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from perception.camera import CameraRig
from perception.commands import COMMANDS, INTERSECTION_COMMANDS, command_name
from perception.contour import to_pixels


@dataclass(frozen=True)
class ManoeuvreConfig:
    max_range_m: float = 60.0
    cell_m: float = 0.5
    ring_m: float = 2.0
    turn_heading_deg: float = 30.0
    turn_bearing_deg: float = 15.0
    lane_change_offset_m: float = 2.0
    min_length_m: float = 4.0

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class Manoeuvre:
    command: str | None  # None: unusable corridor
    end_heading_deg: float
    end_bearing_deg: float
    residual_offset_m: float
    length_m: float
    centre_line: np.ndarray  # (K, 2) ego frame m, near to far
    reason: str = "ok"


def ground_polygon(contour: np.ndarray, rig: CameraRig, max_range_m: float = 60.0) -> np.ndarray:
    """(N, 2) normalized contour in the rig image -> (N, 2) ego-frame ground points (m), rays past
    the horizon or max range clipped to max range along their azimuth."""
    px = to_pixels(np.asarray(contour, dtype=np.float64), rig.height, rig.width)
    pts, _ = rig.backproject(px, max_range=max_range_m, clip=True)
    return pts


def centre_line(polygon_ego: np.ndarray, cfg: ManoeuvreConfig = ManoeuvreConfig()) -> np.ndarray:
    """Ground polygon (M, 2) ego frame m -> centre line (K, 2), near to far (ring means)."""
    R, c = cfg.max_range_m, cfg.cell_m
    n = int(round(2 * R / c))
    # grid: column = (x + R) / c, row = (y + R) / c
    q = np.rint((np.asarray(polygon_ego) + R) / c * 16).astype(np.int32)
    grid = np.zeros((n, n), np.uint8)
    cv2.fillPoly(grid, [q], 1, lineType=cv2.LINE_8, shift=4)
    rows, cols = np.nonzero(grid)
    if len(rows) == 0:
        return np.zeros((0, 2))
    xy = np.stack([cols * c - R, rows * c - R], 1)
    d = np.linalg.norm(xy, axis=1)
    ring = np.floor(d / cfg.ring_m).astype(int)
    out = []
    for k in np.unique(ring):
        out.append(xy[ring == k].mean(0))
    return np.asarray(out)


def classify_centre_line(line: np.ndarray, family: str, cfg: ManoeuvreConfig = ManoeuvreConfig()) -> Manoeuvre:
    """Centre line (K, 2) ego frame m, near to far; family "intersection" or "road" -> Manoeuvre."""
    if family not in ("intersection", "road"):
        raise ValueError(f"unknown manoeuvre family {family!r}; expected 'intersection' or 'road'")
    if len(line) < 3:
        return Manoeuvre(None, math.nan, math.nan, math.nan, 0.0, line, "too_short")
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    L = float(seg.sum() + np.linalg.norm(line[0]))
    if L < cfg.min_length_m:
        return Manoeuvre(None, math.nan, math.nan, math.nan, L, line, "too_short")
    tail = line[int(0.75 * (len(line) - 1)):]
    if len(tail) < 2:
        tail = line[-2:]
    th = math.atan2(tail[-1, 1] - tail[0, 1], tail[-1, 0] - tail[0, 0])
    xe, ye = line[-1]
    alpha = math.atan2(ye, xe)
    arc = L * (1 - math.cos(th)) / th if abs(th) > 1e-6 else 0.0
    r = float(ye - arc)
    if family == "intersection":
        if math.degrees(th) > cfg.turn_heading_deg or math.degrees(alpha) > cfg.turn_bearing_deg:
            cmd = "turn_left"
        elif math.degrees(th) < -cfg.turn_heading_deg or math.degrees(alpha) < -cfg.turn_bearing_deg:
            cmd = "turn_right"
        else:
            cmd = "go_straight"
    else:
        if r > cfg.lane_change_offset_m:
            cmd = "change_lane_left"
        elif r < -cfg.lane_change_offset_m:
            cmd = "change_lane_right"
        else:
            cmd = "follow_lane"
    return Manoeuvre(cmd, math.degrees(th), math.degrees(alpha), r, L, line)


def family_of(command_or_scenario: str | int) -> str:
    """'intersection' for intersection commands or the intersection scenario class, else 'road'."""
    if command_or_scenario == "intersection":
        return "intersection"
    if isinstance(command_or_scenario, str) and command_or_scenario not in COMMANDS:
        return "road"
    return "intersection" if command_name(command_or_scenario) in INTERSECTION_COMMANDS else "road"


def classify_contour(contour: np.ndarray, rig: CameraRig, family: str,
                     cfg: ManoeuvreConfig = ManoeuvreConfig()) -> Manoeuvre:
    """Normalized contour (N, 2) in the rig image -> Manoeuvre (see module docstring)."""
    c = np.asarray(contour, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or not np.isfinite(c).all():
        return Manoeuvre(None, math.nan, math.nan, math.nan, 0.0, np.zeros((0, 2)), "bad_contour")
    return classify_centre_line(centre_line(ground_polygon(c, rig, cfg.max_range_m), cfg), family, cfg)
