"""Synthetic paths and corridors in the ego frame (tests, benchmarks, demos).

Ego frame (ISO 8855: x forward, y left), metres, radians. Paths start at the ego (the origin,
heading +x). `path_poses(kind, ...)` gives (K, 3) poses (x, y, yaw) every `step_m` metres;
`corridor_polygon(poses, half_width)` a tube around them joined with the ego's footprint;
`future_poses(kind, speed, dt, n)` the poses a vehicle at `speed` reaches every dt (for
perception.labels.make_label); `vehicle_mask(rig, x, y)` the rig image's pixels of a vehicle box.
"""
from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from corridor_planner.backproject import ego_footprint

KINDS = ("straight", "left_turn", "right_turn", "lane_change_left", "lane_change_right", "curve_left")


def path_poses(kind: str, length_m: float = 60.0, step_m: float = 0.25, radius_m: float = 15.0,
               lane_width_m: float = 4.0, lead_in_m: float = 5.0, change_length_m: float = 30.0) -> np.ndarray:
    """(K, 3) poses along a path of `kind` (see KINDS), starting at the origin heading +x.

    left_turn / right_turn: `lead_in_m` straight, a quarter circle of radius_m, then straight.
    lane_change_*: `lead_in_m` straight, a cosine lateral profile of one lane width over
    change_length_m, then straight. curve_left: a gentle constant curvature (radius 150 m).
    """
    s = np.arange(0.0, length_m + 1e-9, step_m)
    if kind == "straight":
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    if kind in ("left_turn", "right_turn"):
        sign = 1.0 if kind == "left_turn" else -1.0
        arc = math.pi / 2 * radius_m
        out = []
        for si in s:
            if si <= lead_in_m:
                out.append((si, 0.0, 0.0))
            elif si <= lead_in_m + arc:
                th = (si - lead_in_m) / radius_m
                out.append((lead_in_m + radius_m * math.sin(th), sign * radius_m * (1 - math.cos(th)), sign * th))
            else:
                r = si - lead_in_m - arc
                out.append((lead_in_m + radius_m, sign * (radius_m + r), sign * math.pi / 2))
        return np.array(out)
    if kind in ("lane_change_left", "lane_change_right"):
        sign = 1.0 if kind == "lane_change_left" else -1.0
        x = s.copy()  # nearly arc length for a gentle change
        u = np.clip((x - lead_in_m) / change_length_m, 0.0, 1.0)
        y = sign * lane_width_m * 0.5 * (1 - np.cos(math.pi * u))
        dy = np.where((u > 0) & (u < 1), sign * lane_width_m * 0.5 * math.pi / change_length_m * np.sin(math.pi * u), 0.0)
        return np.stack([x, y, np.arctan(dy)], 1)
    if kind == "curve_left":
        R = 150.0
        th = s / R
        return np.stack([R * np.sin(th), R * (1 - np.cos(th)), th], 1)
    raise ValueError(f"unknown path kind {kind!r}; expected one of {KINDS}")


def corridor_polygon(poses: np.ndarray, half_width_m: float = 1.5, with_ego: bool = True) -> Polygon:
    """A tube of half_width_m around the path (flat ends), united with the ego's footprint."""
    line = LineString(np.asarray(poses)[:, :2])
    tube = line.buffer(half_width_m, cap_style="flat", join_style="round")
    if with_ego:
        tube = shapely.union(tube, ego_footprint())
    if not isinstance(tube, Polygon):
        tube = max(shapely.get_parts(tube), key=lambda g: g.area)
    return tube


def future_poses(kind: str, speed: float = 10.0, dt: float = 0.1, n: int = 40, **kw) -> np.ndarray:
    """(n, 3) poses at t + dt .. t + n dt for a vehicle driving the path at constant speed."""
    P = path_poses(kind, length_m=speed * dt * n + 1.0, step_m=0.05, **kw)
    seg = np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = speed * dt * np.arange(1, n + 1)
    return np.stack([np.interp(q, s, P[:, 0]), np.interp(q, s, P[:, 1]), np.interp(q, s, np.unwrap(P[:, 2]))], 1)


def vehicle_mask(rig, x: float, y: float, yaw: float = 0.0, length: float = 5.0, width: float = 2.0,
                 height: float = 1.5) -> np.ndarray:
    """(H, W) bool: the rig image's pixels of a vehicle box standing on the ground rectangle at
    (x, y, yaw) (ego frame, m, rad; length x width x height m), drawn as the convex hull of its
    eight projected corners. Every corner must be in front of a camera (ValueError otherwise)."""
    import cv2

    from perception.geometry import box_corners

    base = box_corners(np.array([[x, y, yaw]]), length, width)[0]
    pts = np.concatenate([np.c_[base, np.zeros(4)], np.c_[base, np.full(4, height)]])
    uv, ok = rig.project(pts)
    if not ok.all():
        raise ValueError(f"the box at ({x}, {y}) is not in front of the rig's cameras")
    m = np.zeros((rig.height, rig.width), np.uint8)
    cv2.fillConvexPoly(m, cv2.convexHull(np.rint(uv).astype(np.int32)), 1)
    return m.astype(bool)
