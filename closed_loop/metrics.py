"""Closed-loop metrics (DESIGN.md "Closed loop"): footprint off-road, time-to-collision, Wilson intervals.

Sim-frame inputs (highway-env vehicles and lanes); distances in m, times in s.
"""
from __future__ import annotations

import math

import numpy as np


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial rate (0, 1) for n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    den = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / den
    return max(0.0, centre - half), min(1.0, centre + half)


def vehicle_corners_sim(vehicle) -> np.ndarray:
    """(4, 2) corners of a highway-env vehicle's rectangle, sim frame, m."""
    c, s = math.cos(vehicle.heading), math.sin(vehicle.heading)
    L, W = vehicle.LENGTH / 2, vehicle.WIDTH / 2
    local = np.array([[-L, -W], [L, -W], [L, W], [-L, W]])
    R = np.array([[c, -s], [s, c]])
    return local @ R.T + np.asarray(vehicle.position)


def point_on_road(network, point: np.ndarray, tol: float = 0.05) -> bool:
    """Is a sim-frame point on some lane's surface (within its length and width, + tol m)?"""
    for tos in network.graph.values():
        for lanes in tos.values():
            for lane in lanes:
                s, lat = lane.local_coordinates(point)
                if -tol <= s <= lane.length + tol and abs(lat) <= lane.width_at(s) / 2 + tol:
                    return True
    return False


def footprint_offroad(network, vehicle, tol: float = 0.05) -> bool:
    """True when any corner of the vehicle's footprint is off every lane (not highway-env's centre-only
    `on_road`)."""
    return not all(point_on_road(network, p, tol) for p in vehicle_corners_sim(vehicle))


def time_to_collision(ego, others, horizon: float = 10.0) -> float:
    """Smallest constant-velocity time until a rectangle-ish contact (centres within 5 m along the
    line of sight, 2 m across) with any other vehicle; inf if none closes within `horizon` s."""
    best = math.inf
    pe, ve = np.asarray(ego.position), np.asarray(ego.velocity)
    for o in others:
        if o is ego:
            continue
        dp = np.asarray(o.position) - pe
        dv = np.asarray(o.velocity) - ve
        dist = float(np.linalg.norm(dp))
        if dist > 100:
            continue
        closing = -float(dp @ dv) / max(dist, 1e-6)
        if closing <= 1e-6:
            continue
        ttc = max(dist - 0.5 * (ego.LENGTH + o.LENGTH), 0.0) / closing
        if ttc < best and ttc <= horizon:
            best = ttc
    return best


def footprint_time_to_collision(ego, others, horizon: float = 5.0, dt: float = 0.1,
                                max_range: float = 80.0) -> float:
    """Time (s) until the ego's and another vehicle's rectangles (LENGTH x WIDTH, sim frame) first
    overlap when both keep their current velocity vectors and headings; 0 when they overlap now,
    inf when none does within `horizon` s. Unlike `time_to_collision` it does not fire for
    vehicles passing side by side in adjacent lanes."""
    times = np.arange(0.0, horizon + 1e-9, dt)
    pe, ve = np.asarray(ego.position, dtype=np.float64), np.asarray(ego.velocity, dtype=np.float64)
    he = float(ego.heading)
    ae = np.array([[math.cos(he), math.sin(he)], [-math.sin(he), math.cos(he)]])  # ego axes (rows)
    half_e = np.array([ego.LENGTH / 2, ego.WIDTH / 2])
    best = math.inf
    for o in others:
        if o is ego:
            continue
        po = np.asarray(o.position, dtype=np.float64)
        if np.linalg.norm(po - pe) > max_range:
            continue
        ho = float(o.heading)
        ao = np.array([[math.cos(ho), math.sin(ho)], [-math.sin(ho), math.cos(ho)]])
        half_o = np.array([o.LENGTH / 2, o.WIDTH / 2])
        d = (po - pe)[None, :] + times[:, None] * (np.asarray(o.velocity, dtype=np.float64) - ve)[None, :]  # (T, 2)
        sep = np.zeros(len(times), dtype=bool)
        for axis in np.vstack([ae, ao]):  # separating-axis test on the four box axes
            r = np.abs(ae @ axis) @ half_e + np.abs(ao @ axis) @ half_o
            sep |= np.abs(d @ axis) > r
        hit = np.nonzero(~sep)[0]
        if len(hit):
            best = min(best, float(times[hit[0]]))
    return best
