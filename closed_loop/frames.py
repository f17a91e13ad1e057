"""The one place that converts highway-env's sim frame to the ISO world/ego frames (DESIGN.md).

Sim frame: highway-env's (x, y) and heading; y points to the driver's RIGHT at heading 0
(screen y down) and the heading grows clockwise on screen.
World frame (ISO): x_w = x_sim, y_w = -y_sim, yaw_w = -heading: right-handed, yaw CCW positive.
The ego frame is the world frame moved to the ego's pose (perception.geometry).
"""
from __future__ import annotations

import math

import numpy as np

from perception.geometry import world_to_ego, wrap_angle


def sim_to_world(points_sim: np.ndarray) -> np.ndarray:
    """points_sim: (..., 2) m, sim frame -> (..., 2) m, ISO world frame (y flipped)."""
    p = np.array(points_sim, dtype=np.float64)
    p[..., 1] *= -1.0
    return p


world_to_sim = sim_to_world  # the flip is its own inverse


def sim_heading_to_world(heading: np.ndarray | float) -> np.ndarray | float:
    """Sim heading (rad, clockwise on screen) -> ISO yaw (rad, CCW positive), wrapped."""
    return wrap_angle(-np.asarray(heading, dtype=np.float64))


def sim_pose_to_world(position_sim: np.ndarray, heading_sim: float) -> np.ndarray:
    """A vehicle's sim position (2,) m and heading rad -> ISO world pose (3,): x, y m, yaw rad."""
    xy = sim_to_world(np.asarray(position_sim, dtype=np.float64))
    return np.array([xy[0], xy[1], float(sim_heading_to_world(heading_sim))])


def sim_to_ego(points_sim: np.ndarray, ego_position_sim: np.ndarray, ego_heading_sim: float) -> np.ndarray:
    """points_sim: (..., 2) m, sim frame -> (..., 2) m in the ego frame (x forward, y left)."""
    return world_to_ego(sim_to_world(points_sim), sim_pose_to_world(ego_position_sim, ego_heading_sim))


def vehicle_world_pose(vehicle) -> np.ndarray:
    """A highway-env vehicle -> its ISO world pose (3,)."""
    return sim_pose_to_world(vehicle.position, vehicle.heading)


def others_world(road, ego) -> dict[int, tuple[float, float, float, float, float]]:
    """Every vehicle of `road` but `ego` -> {key: (x, y, yaw, length, width)}: ISO world pose (m,
    rad) and size (m). Keys are stable within one simulation (the objects' ids), not across copies."""
    out = {}
    for v in road.vehicles:
        if v is ego:
            continue
        p = vehicle_world_pose(v)
        out[id(v)] = (float(p[0]), float(p[1]), float(p[2]), float(v.LENGTH), float(v.WIDTH))
    return out


def others_relative(snapshots: list[dict], pose: np.ndarray,
                    max_range_m: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """The vehicles of snapshots[0] (the frame's time t) within max_range_m of the ego, followed
    through snapshots[0..S-1] (times t .. t + (S-1) dt), in the ego frame at `pose` (ISO world pose
    of the ego at t) -> (poses (S, M, 3) x, y m, yaw rad, NaN where a vehicle is gone; sizes (M, 2)
    length, width m)."""
    keys = [k for k, v in (snapshots[0].items() if snapshots else [])
            if math.hypot(v[0] - pose[0], v[1] - pose[1]) <= max_range_m]
    S, M = len(snapshots), len(keys)
    rel = np.full((S, M, 3), np.nan)
    sizes = np.array([snapshots[0][k][3:5] for k in keys], dtype=np.float64).reshape(M, 2)
    if M == 0:
        return rel, sizes
    for i, snap in enumerate(snapshots):
        for j, k in enumerate(keys):
            if k in snap:
                rel[i, j] = snap[k][:3]
    ok = np.isfinite(rel[..., 0])
    xy = world_to_ego(rel[ok][:, :2], pose)
    rel[ok] = np.concatenate([xy, wrap_angle(rel[ok][:, 2] - pose[2])[:, None]], 1)
    return rel, sizes
