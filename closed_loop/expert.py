"""A privileged rule-based expert that drives the env's own continuous-action ego.

The ego stays highway-env's plain kinematic ``Vehicle``. Every policy step the expert computes
one action outside the simulator, reusing highway-env's planning code through a "ghost"
``IDMVehicle`` that is never added to the road and whose state is copied from the real ego:

- route planning: ``ControlledVehicle.plan_route_to`` / ``follow_road`` on the road network;
- lateral: ``ControlledVehicle.steering_control``'s cascade (lateral offset -> heading -> heading
  rate -> steering) towards the route's (or target) lane, plus a curvature feedforward
  (``ExpertConfig.curvature_feedforward``, `Expert.steering`): highway-env's controller compares
  the body heading with the lane heading, but on a curve the body of its bicycle points
  asin(L/2 * kappa) outside the direction of travel, so the plain controller settles ~0.7 m
  inside the lane centre on the intersection's right turn (radius 9 m, 6 m/s);
- longitudinal: the IDM of ``IDMVehicle`` (``acceleration`` and ``desired_gap``) against the
  nearest vehicle whose footprint is in the ego's corridor ahead along its path (not only on its
  current lane segment; crossing and crashed vehicles count), towards a cruise speed capped by
  the lane speed limit and by the curvature ahead;
- lane changes: a MOBIL-style safety check on ``road.neighbour_vehicles`` of the target lane (the
  new follower and the ego must not need to brake harder than ``lane_change_max_braking``, both
  bumper gaps must exceed a speed-dependent minimum) before the target lane is switched to the
  neighbour lane; while blocked, the ego drops behind the blocking leader or lets a faster
  blocking follower pass;
- intersection: gap acceptance at the stop line. Other vehicles are predicted along their own
  routes; the conflict zones between their paths and the ego's are found geometrically. At a
  crossing the ego goes only if it clears the zone ``time_margin`` s before the other's earliest
  arrival (others may accelerate) or arrives ``time_margin`` s after its latest exit; at a merge
  it must keep ``merge_headway`` to the other. Otherwise it stops before the line. Once past the
  line (or unable to stop before the conflict) it is committed;
- a safety filter on top of everything: when a constant-speed prediction of the ego (with the
  planned acceleration) and of the others along their routes overlaps within
  ``emergency_horizon`` s, the ego brakes fully, or accelerates out of the way when braking
  would not avoid the collision either.

The action is capped to the ContinuousAction ranges before normalizing, so replaying the logged
normalized actions through a fresh env of the same seed reproduces the episode exactly. The
expert never draws from the env's random generators.

Units: metres, seconds, radians, sim frame (see ``closed_loop.frames`` for the ISO frames).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
from highway_env import utils
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.lane import AbstractLane, CircularLane, StraightLane
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from closed_loop.scenarios import (INTERSECTION_DESTINATIONS, LANE_CHANGE_OFFSET, SCENARIOS, CurvedRoadEnv,
                                   ScenarioConfig, get_scenario)
from perception.commands import command_name

__all__ = ["ExpertConfig", "Expert", "Rollout", "rollout", "scenario_of_env"]

LaneIndex = tuple


@dataclass(frozen=True)
class ExpertConfig:
    """Tuning of the expert (SI units)."""

    # Speed
    target_speed: float | None = None  # cruise speed [m/s]; None -> scenario.target_speed
    lateral_acc_max: float = 4.0  # curvature speed cap: v <= sqrt(a_lat / kappa) [m/s^2]
    preview_decel: float = 2.0  # deceleration assumed towards a curvature cap ahead [m/s^2]
    # IDM (instance attributes of the ghost; the class attributes are never read)
    idm_acc_max: float = 3.0  # COMFORT_ACC_MAX [m/s^2]
    idm_comfort_decel: float = -3.0  # COMFORT_ACC_MIN [m/s^2]
    idm_distance_wanted: float = 5.0 + Vehicle.LENGTH  # centre to centre at standstill [m]
    idm_time_wanted: float = 1.5  # [s]
    idm_delta: float = 4.0
    path_length: float = 120.0  # how far along its path the ego looks for a leader [m]
    corridor_margin: float = 0.4  # added to the ego's half width to find vehicles in its way [m]
    # Lane change
    lane_change_max_braking: float = 2.0  # braking imposed on the new follower / on self [m/s^2]
    lane_change_min_gap: float = 3.0  # bumper to bumper, at standstill [m]
    lane_change_time_gap: float = 0.6  # bumper gap per m/s of the rear vehicle of a pair [s]
    gap_seek_speed_offset: float = 2.0  # while blocked, drive this much slower than the blocker [m/s]
    # keep the lane at least this long before the change may start [s]: data collection draws it per
    # episode so that frames whose label shows the whole change ahead (ego still in its lane) exist
    lane_change_delay_s: float = 0.0
    # Intersection
    conflict_distance: float = 3.6  # centreline distance that makes two paths conflict [m]
    zone_margin: float = 1.0  # extra length of a conflict zone on both sides [m]
    zone_max_length: float = 10.0  # conflict zones of merging paths are cut to this length [m]
    time_margin: float = 0.8  # required separation in time at a crossing zone [s]
    merge_headway: float = 1.5  # required time headway at a merging zone [s]
    go_acceleration: float = 3.0  # assumed ego acceleration when it goes [m/s^2]
    others_acc_max: float = 3.0  # assumed worst-case acceleration of others [m/s^2]
    others_speed_margin: float = 1.0  # others may exceed their target speed by this [m/s]
    others_slow_factor: float = 0.7  # latest exit: others keep at least this fraction of speed
    prediction_horizon: float = 6.0  # others' paths are predicted this long at their speed cap [s]
    conflict_path_length: float = 60.0  # ego path searched for conflict zones [m]
    stop_line_offset: float = 1.0  # ego front bumper stops this far before the line [m]
    stop_decel: float = 2.5  # deceleration profile towards the stopping point [m/s^2]
    stop_tau: float = 0.5  # speed-tracking time constant towards that profile [s]
    max_stop_decel: float = 4.5  # if stopping before a conflict needs more, commit [m/s^2]
    zone_clearance: float = 1.0  # the ego centre stops this far before an unsafe zone [m]
    box_blocked_speed: float = 2.0  # a leader slower than this along the path may block the box [m/s]
    box_clearance: float = 3.0  # room needed behind such a leader beyond the box [m]
    # Waiting at the line on purpose (data collection; both off when driving): with `stop_at_line`
    # the ego stops at the line even when its gap check lets it go (a stop sign), and once it stands
    # at the line it stays until its gap check has let it go for `line_hold_s` in all. The gap
    # check's own decision is unchanged, so the logged yield labels (FrameDecisions) say "go" while
    # it stands: a yield head then sees standing frames of both kinds, not only waits.
    stop_at_line: bool = False
    line_hold_s: float = 0.0  # [s]
    line_stand_mps: float = 0.5  # standing: slower than this [m/s] ...
    line_stand_within_m: float = 1.5  # ... at most this far before its stopping point at the line [m]
    # Emergency
    emergency_horizon: float = 1.5  # [s]
    escape_acceleration: float = 3.0  # tried when braking does not avoid a predicted collision [m/s^2]
    escape_horizon: float = 3.0  # horizon over which braking and escaping are compared [s]
    emergency_inflation: float = 0.6  # added to length and width of both boxes [m]
    # Steering: add the lane curvature's slip angle and yaw rate to highway-env's cascade, so the
    # ego tracks the lane centre in curves (False: highway-env's steering_control alone, the
    # expert of the data before session 16, which cut right turns by ~0.7 m)
    curvature_feedforward: bool = True


def scenario_of_env(env: gym.Env) -> ScenarioConfig:
    """The registry scenario matching an env's class."""
    u = env.unwrapped
    if isinstance(u, IntersectionEnv):
        return SCENARIOS["intersection"]
    if isinstance(u, CurvedRoadEnv):
        return SCENARIOS["curved_road"]
    return SCENARIOS["highway"]


def _signed_curvature(lane: AbstractLane) -> float:
    """d(heading)/ds of the lane centre [1/m], sim frame (positive: heading increases); 0 for
    straight lanes (other lane types are not used by the scenarios)."""
    if isinstance(lane, CircularLane):
        return float(lane.direction) / lane.radius
    return 0.0


def _lane_curvature(lane: AbstractLane) -> float:
    """|curvature| of the lane centre [1/m]."""
    return abs(_signed_curvature(lane))


def _lane_points(lane: AbstractLane, s: np.ndarray) -> np.ndarray:
    """Centre-line points (N, 2) of ``lane`` at longitudinal coordinates ``s`` (N,) [m]; vectorized
    for the straight and circular lanes the scenarios use (same formulas as their ``position``)."""
    if isinstance(lane, StraightLane):
        return lane.start[None, :] + s[:, None] * lane.direction[None, :]
    if isinstance(lane, CircularLane):
        phi = lane.direction * s / lane.radius + lane.start_phase
        return lane.center[None, :] + lane.radius * np.stack([np.cos(phi), np.sin(phi)], -1)
    return np.array([lane.position(float(x), 0.0) for x in s]).reshape(-1, 2)


class _PathCache:
    """Centre lines along lane sequences, sampled every ``step`` metres (computed per call: the
    highway's lanes are 10 km long, so nothing is cached)."""

    def __init__(self, network, step: float = 1.0):
        self.network, self.step = network, step

    def path(self, position: np.ndarray, lanes: list[LaneIndex], length: float
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points (N, 2), arc lengths (N,) from ``position``'s projection and curvature (N,) along
        ``lanes`` (the first one holds ``position``), at most ``length`` m."""
        pts_all, sig_all, kap_all = [], [], []
        done = 0.0  # arc length covered by the previous lanes
        for i, index in enumerate(lanes):
            lane = self.network.get_lane(index)
            s_start = float(lane.local_coordinates(position)[0]) if i == 0 else 0.0
            s_start = min(max(s_start, 0.0), lane.length) if i else s_start
            s_end = min(lane.length, s_start + (length - done))
            if i == 0:
                s = np.concatenate([[s_start], np.arange(math.floor(s_start / self.step + 1) * self.step,
                                                         s_end + 1e-9, self.step)])
            else:
                s = np.arange(0.0, s_end + 1e-9, self.step)
            pts_all.append(_lane_points(lane, s))
            sig_all.append(s - s_start + done)
            kap_all.append(np.full(len(s), _lane_curvature(lane)))
            done += lane.length - s_start
            if done >= length:
                break
        pts, sig, kap = np.concatenate(pts_all), np.concatenate(sig_all), np.concatenate(kap_all)
        keep = np.concatenate([[True], np.diff(sig) > 1e-6])  # lane joints give repeated points
        return pts[keep], sig[keep], kap[keep]


def _lane_sequence(network, start: LaneIndex, route: list | None, n: int = 4) -> list[LaneIndex]:
    """``start`` then the lanes that follow it along ``route`` (or the only successor road),
    stopping where the next lane does not continue the current one (e.g. an exit lane's end
    node is also the start of the opposite entry lane in intersection-v0)."""
    seq = [tuple(start)]
    route = list(route or [])
    while len(seq) < n:
        a, b, k = seq[-1]
        nxt = None
        for r in route:
            if r[0] == b:
                nk = r[2]
                if nk is None:
                    n_next = len(network.graph[b][r[1]])
                    nk = k if k < n_next else 0
                nxt = (b, r[1], nk)
                break
        if nxt is None:
            succ = network.graph.get(b, {})
            if len(succ) != 1:
                break
            c = next(iter(succ))
            nxt = (b, c, k if k < len(succ[c]) else 0)
        cur, nl = network.get_lane(seq[-1]), network.get_lane(nxt)
        gap = np.linalg.norm(cur.position(cur.length, 0.0) - nl.position(0.0, 0.0))
        turn = abs(utils.wrap_to_pi(cur.heading_at(cur.length) - nl.heading_at(0.0)))
        if gap > 1.0 or turn > np.radians(60):
            break
        seq.append(nxt)
    return seq


@dataclass
class _PathLeader:
    """What ``IDMVehicle.desired_gap(..., projected=False)`` reads of a leader: its speed."""

    speed: float


@dataclass
class _Conflict:
    """Where the ego's path meets another vehicle's predicted path: ego-path arc lengths
    [s_in, s_out] and other-path arc lengths [t_in, t_out] (from the vehicles' current
    positions) [m]; ``merge``: both leave the zone in the same direction."""

    vehicle: Vehicle
    s_in: float
    s_out: float
    t_in: float
    t_out: float
    merge: bool


def _footprint_points(v: Vehicle) -> np.ndarray:
    """Corners, side midpoints and centre of a vehicle's rectangle (9, 2), sim frame [m]."""
    c, s = math.cos(v.heading), math.sin(v.heading)
    fx, fy = np.array([c, s]) * v.LENGTH / 2, np.array([-s, c]) * v.WIDTH / 2
    p = v.position
    return np.array([p + fx + fy, p + fx - fy, p - fx + fy, p - fx - fy, p + fy, p - fy, p + fx, p - fx, p])


def _boxes_overlap(c1: np.ndarray, h1: np.ndarray, c2: np.ndarray, h2: np.ndarray,
                   length: float, width: float) -> np.ndarray:
    """Do oriented rectangles (centres (T, 2), headings (T,), same size) overlap? (T,) bool.

    Separating-axis test. (highway-env's ``utils.rotated_rectangles_intersect`` rotates the
    wrong way in 1.12.1, so it is not used.)"""
    half = np.array([length / 2, width / 2])
    axes1 = np.stack([np.stack([np.cos(h1), np.sin(h1)], -1), np.stack([-np.sin(h1), np.cos(h1)], -1)], 1)
    axes2 = np.stack([np.stack([np.cos(h2), np.sin(h2)], -1), np.stack([-np.sin(h2), np.cos(h2)], -1)], 1)
    d = c2 - c1  # (T, 2)
    separated = np.zeros(len(c1), dtype=bool)
    for axes in (axes1, axes2):
        for i in range(2):
            n = axes[:, i]  # (T, 2)
            r1 = np.abs(np.einsum("tj,tkj->tk", n, axes1)) @ half
            r2 = np.abs(np.einsum("tj,tkj->tk", n, axes2)) @ half
            separated |= np.abs(np.einsum("tj,tj->t", d, n)) > r1 + r2
    return ~separated


def _time_to_cover(d: float | np.ndarray, v0: float, a: float, v_max: float) -> np.ndarray:
    """Time [s] to cover distance d >= 0 from speed v0 accelerating at a > 0 up to v_max."""
    d = np.maximum(np.asarray(d, dtype=np.float64), 0.0)
    v0 = max(v0, 0.0)
    v_max = max(v_max, v0, 1e-3)
    d_acc = (v_max ** 2 - v0 ** 2) / (2 * a)
    t_acc = (-v0 + np.sqrt(v0 ** 2 + 2 * a * np.minimum(d, d_acc))) / a
    return t_acc + np.maximum(d - d_acc, 0.0) / v_max


class Expert:
    """Drive ``env``'s ego to complete ``command``; call :meth:`act` once per ``env.step``.

    ``act()`` returns the normalized ContinuousAction ``[a / a_max, delta / delta_max]`` in
    [-1, 1] (float64, shape (2,)); ``last_action_physical`` holds ``[a m/s^2, delta rad]``
    (delta > 0 steers to the driver's right, highway-env's convention). ``state`` names the
    last decision: ``cruise``, ``lane_change`` (target lane switched, not reached yet), ``go`` /
    ``yield`` / ``committed`` (intersection), ``emergency`` (full braking) or ``escape`` (full
    acceleration) from the safety filter, ``crashed``. ``debug["blocker"]`` holds the last
    conflict that made the ego yield. ``stop_m`` is, while the state is ``yield``, the distance
    (m, along the route from the ego's centre) at which the expert means to stop the ego's centre;
    None in every other state.

    The expert keeps internal state (route progress, lane change started, committed), so make one
    per episode, right after ``make_env``, and call ``act`` exactly once per ``env.step``.
    """

    def __init__(self, env: gym.Env, command: str | int, scenario: str | ScenarioConfig | None = None,
                 config: ExpertConfig | None = None):
        self.env = env
        self.u = env.unwrapped
        self.command = command_name(command)
        self.scenario = get_scenario(scenario) if scenario is not None else scenario_of_env(env)
        if not self.scenario.supports(self.command):
            raise ValueError(f"scenario {self.scenario.name!r} does not support command {self.command!r}")
        self.cfg = config or ExpertConfig()
        self.road = self.u.road
        self.ego: Vehicle = self.u.vehicle
        self.paths = _PathCache(self.road.network)
        a_rng = self.u.action_type.acceleration_range
        d_rng = self.u.action_type.steering_range
        self.acc_range = (float(a_rng[0]), float(a_rng[1]))
        self.steer_range = (float(d_rng[0]), float(d_rng[1]))
        self.target_speed = float(self.cfg.target_speed or self.scenario.target_speed)

        ego = self.ego
        ghost = IDMVehicle(self.road, ego.position.copy(), heading=ego.heading, speed=ego.speed,
                           target_lane_index=ego.lane_index, target_speed=self.target_speed,
                           enable_lane_change=False, timer=0.0)
        ghost.COMFORT_ACC_MAX = self.cfg.idm_acc_max
        ghost.COMFORT_ACC_MIN = self.cfg.idm_comfort_decel
        ghost.DISTANCE_WANTED = self.cfg.idm_distance_wanted
        ghost.TIME_WANTED = self.cfg.idm_time_wanted
        ghost.DELTA = self.cfg.idm_delta
        self.ghost = ghost

        self.destination = INTERSECTION_DESTINATIONS.get(self.command)
        self.stop_lane: LaneIndex | None = None
        if self.destination is not None:
            ghost.plan_route_to(self.destination)
            if len(ghost.route) < 2:
                raise ValueError(f"no route from {ego.lane_index} to {self.destination}")
            self.stop_lane = tuple(ego.lane_index)  # the approach lane; its end is the stop line
        self.target_lane_id: int | None = None
        self.lane_change_started = False
        if self.command in ("change_lane_left", "change_lane_right"):
            a, b, k = ego.lane_index
            self.target_lane_id = int(k) + LANE_CHANGE_OFFSET[self.command]
            if not 0 <= self.target_lane_id < len(self.road.network.graph[a][b]):
                raise ValueError(f"{self.command}: no lane {self.target_lane_id} beside lane {ego.lane_index}")
        self.committed = False
        self.stood_at_line = False  # has stood at the junction's line (ExpertConfig.stop_at_line)
        self.line_hold_left_s = float(self.cfg.line_hold_s)  # free standing time still to wait [s]
        self.state = "init"
        self._steer_lane = None  # the lane `steering` follows (see there)
        self.stop_m: float | None = None
        self.debug: dict = {}
        self._last_leader: Vehicle | None = None
        self.last_action_physical = np.zeros(2)

    # ---------------------------------------------------------------- helpers

    def _sync(self) -> None:
        g, e = self.ghost, self.ego
        g.position = e.position.copy()
        g.heading = float(e.heading)
        g.speed = float(e.speed)
        g.lane_index = e.lane_index
        g.lane = e.lane
        g.action = dict(e.action)

    def _others(self) -> list[Vehicle]:
        return [v for v in self.road.vehicles if v is not self.ego]

    def _ego_lanes(self, target: LaneIndex | None = None) -> list[LaneIndex]:
        return _lane_sequence(self.road.network, target or self.ghost.target_lane_index, self.ghost.route)

    def _leader(self, pts: np.ndarray, sig: np.ndarray, others: list[Vehicle]
                ) -> tuple[Vehicle | None, float, float]:
        """The nearest vehicle whose footprint overlaps the ego's corridor ahead (any heading).

        Returns (vehicle, gap [m], its speed along the path [m/s]); the gap is measured like
        highway-env's IDM (centre to centre for an aligned leader): the arc length at which the
        corridor (ego width + ``corridor_margin``) first meets the footprint, plus half the ego
        length. Crashed or crossing vehicles count too (with their speed along the path)."""
        c = self.cfg
        if not others or len(pts) < 2:
            return None, math.inf, 0.0
        half_w = self.ego.WIDTH / 2 + c.corridor_margin
        best, best_s = None, math.inf
        ego_pos = self.ego.position
        for v in others:
            if np.linalg.norm(v.position - ego_pos) > sig[-1] + 10.0:
                continue
            probe = _footprint_points(v)
            d = np.linalg.norm(probe[:, None, :] - pts[None, :, :], axis=-1)  # (P, N)
            j = np.argmin(d, axis=1)
            hit = (d[np.arange(len(probe)), j] <= half_w) & (j > 0) & (j < len(sig) - 1)
            if not hit.any():
                continue
            s_block = float(np.min(sig[j[hit]]))
            if s_block < best_s:
                best, best_s = v, s_block
        if best is None:
            return None, math.inf, 0.0
        k = int(np.searchsorted(sig, best_s))
        k = min(max(k, 1), len(pts) - 1)
        seg = pts[k] - pts[k - 1]
        path_heading = math.atan2(seg[1], seg[0])
        speed_along = best.speed * math.cos(best.heading - path_heading)
        return best, best_s + self.ego.LENGTH / 2, float(speed_along)

    def _idm(self, speed_ref: float, gap: float, front_speed_along: float) -> float:
        """highway-env's IDM (``IDMVehicle.acceleration`` / ``desired_gap``, with the ghost's
        parameters) for a leader ``gap`` m ahead along the ego's path (centre to centre) moving
        at ``front_speed_along`` m/s along it; ``gap = inf``: free road."""
        g = self.ghost
        g.target_speed = speed_ref
        acc = g.acceleration(ego_vehicle=g, front_vehicle=None)  # free-road term
        if math.isfinite(gap):
            d_star = g.desired_gap(g, _PathLeader(front_speed_along), projected=False)
            acc -= g.COMFORT_ACC_MAX * (d_star / utils.not_zero(max(gap, 0.1))) ** 2
        return float(acc)

    def _speed_ref(self, sig: np.ndarray, kappa: np.ndarray) -> float:
        lim = self.ego.lane.speed_limit
        v = self.target_speed if lim is None else min(self.target_speed, float(lim))
        curved = kappa > 1e-6
        if np.any(curved):
            v_curve = np.sqrt(self.cfg.lateral_acc_max / kappa[curved])
            v_ok = np.sqrt(v_curve ** 2 + 2 * self.cfg.preview_decel * sig[curved])
            v = min(v, float(np.min(v_ok)))
        return max(v, 1.0)

    # ---------------------------------------------------------------- intersection

    def _other_path(self, v: Vehicle, length: float):
        start = getattr(v, "target_lane_index", None) or v.lane_index
        lanes = _lane_sequence(self.road.network, start, getattr(v, "route", None))
        return self.paths.path(v.position, lanes, length)

    def _conflicts(self, pts: np.ndarray, sig: np.ndarray, others: list[Vehicle], skip: set[int]):
        """Yield one :class:`_Conflict` per other vehicle whose predicted path meets the ego's:
        the first zone where both centre lines are within ``conflict_distance``, cut to
        ``zone_max_length`` and widened by ``zone_margin``; a merge when both paths leave the
        zone in the same direction."""
        c = self.cfg
        for v in others:
            if id(v) in skip or v.crashed:
                continue  # the leader is left to the IDM; crashed vehicles never move (obstacles)
            if np.linalg.norm(v.position - self.ego.position) > 90.0:
                continue
            q, tau, _ = self._other_path(v, self._others_speed_cap(v) * c.prediction_horizon)
            if len(q) < 2:
                continue
            d = np.linalg.norm(pts[:, None, :] - q[None, :, :], axis=-1)
            close = d < c.conflict_distance
            rows = np.flatnonzero(close.any(axis=1))
            if rows.size == 0:
                continue
            breaks = np.flatnonzero(np.diff(rows) > 1)  # first contiguous run of ego samples
            run = rows[: breaks[0] + 1] if breaks.size else rows
            cols = np.flatnonzero(close[run].any(axis=0))
            s_in, s_out = float(sig[run[0]]), float(sig[run[-1]])
            t_in, t_out = float(tau[cols[0]]), float(tau[cols[-1]])
            i, j = min(run[-1], len(pts) - 2), min(cols[-1], len(q) - 2)
            h_e = math.atan2(*(pts[i + 1] - pts[i])[::-1])
            h_o = math.atan2(*(q[j + 1] - q[j])[::-1])
            merge = abs(utils.wrap_to_pi(h_e - h_o)) < np.radians(35)
            yield _Conflict(v, s_in - c.zone_margin, min(s_out, s_in + c.zone_max_length) + c.zone_margin,
                            t_in - c.zone_margin, min(t_out, t_in + c.zone_max_length) + c.zone_margin, merge)

    def _blocking_zone(self, pts, sig, others, skip, speed_ref) -> float:
        """Ego-path arc length [m] of the nearest conflict zone the ego must not enter yet
        (inf when every conflict is clear).

        Crossing: the ego must leave the zone ``time_margin`` before the other's earliest arrival,
        or arrive ``time_margin`` after its latest exit. Merge: the ego must arrive
        ``merge_headway`` before the other's earliest arrival, or after its latest arrival
        (then it follows it)."""
        c = self.cfg
        v_e = self.ego.speed
        nearest = math.inf
        keep = sig <= c.conflict_path_length
        for k in self._conflicts(pts[keep], sig[keep], others, skip):
            v = k.vehicle
            if k.s_in <= 0.0 or k.t_out <= 0.0 or k.s_in >= nearest:
                continue  # already inside it / the other has left it / a nearer one decides
            e_in = float(_time_to_cover(k.s_in, v_e, c.go_acceleration, speed_ref))
            e_out = float(_time_to_cover(k.s_out, v_e, c.go_acceleration, speed_ref))
            o_in = 0.0 if k.t_in <= 0 else float(_time_to_cover(k.t_in, v.speed, c.others_acc_max,
                                                                self._others_speed_cap(v)))
            v_low = c.others_slow_factor * max(v.speed, 0.0)
            o_in_late = 0.0 if k.t_in <= 0 else (k.t_in / v_low if v_low > 1e-3 else math.inf)
            o_out = k.t_out / v_low if v_low > 1e-3 else math.inf
            if k.merge:
                ok = e_in + c.merge_headway <= o_in or o_in_late + c.merge_headway <= e_in
            else:
                ok = e_out + c.time_margin <= o_in or o_out + c.time_margin <= e_in
            if not ok:
                nearest = k.s_in
                self.debug["blocker"] = (v, k.merge, round(k.s_in, 1), round(k.s_out, 1), round(k.t_in, 1),
                                         round(k.t_out, 1), round(e_in, 1), round(e_out, 1), round(o_in, 1),
                                         round(o_out, 1))
        return nearest

    def _others_speed_cap(self, v: Vehicle) -> float:
        """The highest speed another vehicle is assumed to reach [m/s]: its target speed (or its
        lane's limit) plus ``others_speed_margin``, at least its current speed."""
        lim = v.lane.speed_limit if v.lane is not None and v.lane.speed_limit is not None else v.speed
        target = getattr(v, "target_speed", None)
        cap = max(target if target is not None and target > 0.5 else lim, v.speed)
        return float(cap + self.cfg.others_speed_margin)

    # ---------------------------------------------------------------- safety filter

    def _predict_others(self, others: list[Vehicle], times: np.ndarray):
        """Constant-speed predictions of the nearby others along their routes: list of
        (positions (T, 2), headings (T,)) in the sim frame."""
        c, e = self.cfg, self.ego
        reach = max(e.speed, 0.0) * times[-1] + 25.0
        out = []
        for v in others:
            if np.linalg.norm(v.position - e.position) > reach:
                continue
            if v.crashed or abs(v.speed) < 0.05:
                out.append((np.repeat(v.position[None], len(times), 0), np.full(len(times), v.heading)))
                continue
            q, tau, _ = self._other_path(v, max(v.speed, 1.0) * times[-1] + 10.0)
            if len(q) < 2:
                continue
            o_s = np.clip(v.speed * times, 0.0, tau[-1])
            xy = np.stack([np.interp(o_s, tau, q[:, 0]), np.interp(o_s, tau, q[:, 1])], -1)
            qseg = np.diff(q, axis=0)
            h = np.interp(o_s, tau[:-1], np.unwrap(np.arctan2(qseg[:, 1], qseg[:, 0])))
            out.append((xy, h))
        return out

    def _first_collision(self, pts, sig, acc: float, times: np.ndarray, predictions) -> float:
        """Time [s] of the first predicted overlap of the ego (along its path, constant ``acc``,
        speed kept in [0, 40]) with a predicted other; inf when none."""
        c, e = self.cfg, self.ego
        v = np.clip(e.speed + acc * times, 0.0, 40.0)
        dt = np.diff(np.concatenate([[0.0], times]))
        ego_s = np.minimum(np.cumsum(v * dt), sig[-1])
        xy = np.stack([np.interp(ego_s, sig, pts[:, 0]), np.interp(ego_s, sig, pts[:, 1])], -1)
        seg = np.diff(pts, axis=0)
        h = np.interp(ego_s, sig[:-1], np.unwrap(np.arctan2(seg[:, 1], seg[:, 0])))
        L, W = e.LENGTH + c.emergency_inflation, e.WIDTH + c.emergency_inflation
        first = math.inf
        for o_xy, o_h in predictions:
            hit = np.flatnonzero(_boxes_overlap(xy, h, o_xy, o_h, L, W))
            if hit.size:
                first = min(first, float(times[hit[0]]))
        return first

    def _safety_filter(self, pts, sig, others, acc: float) -> float:
        """Keep ``acc`` unless it leads to a predicted collision within ``emergency_horizon``;
        then take full braking if that avoids a collision over ``escape_horizon``, else
        ``escape_acceleration`` if that does, else the one that delays the collision most."""
        c = self.cfg
        if len(pts) < 2:
            return acc
        times = np.arange(0.1, c.escape_horizon + 1e-9, 0.1)
        pred = self._predict_others(others, times)
        if not pred or self._first_collision(pts, sig, acc, times, pred) > c.emergency_horizon:
            return acc
        self.state = "emergency"
        t_brake = self._first_collision(pts, sig, self.acc_range[0], times, pred)
        if not math.isfinite(t_brake):
            return self.acc_range[0]
        t_go = self._first_collision(pts, sig, c.escape_acceleration, times, pred)
        if not math.isfinite(t_go):
            self.state = "escape"
            return c.escape_acceleration
        return self.acc_range[0] if t_brake >= t_go else c.escape_acceleration

    # ---------------------------------------------------------------- lane change

    def _lane_change_blocker(self, target: LaneIndex) -> tuple[str | None, Vehicle | None]:
        """MOBIL-style safety check of a change into ``target``: the new leader and the new
        follower (``road.neighbour_vehicles``, which skips the ego by identity) must leave a
        bumper gap of at least ``lane_change_min_gap + lane_change_time_gap * speed`` of the rear
        vehicle of the pair, and neither the ego nor the new follower may need to brake harder
        than ``lane_change_max_braking`` to avoid closing that gap at constant speeds.
        Returns (None, None) when safe, else ("front" | "rear", the vehicle that blocks)."""
        c, e = self.cfg, self.ego
        front, rear = self.road.neighbour_vehicles(e, target)
        lane = self.road.network.get_lane(target)
        s_e = lane.local_coordinates(e.position)[0]
        pairs = []
        if front is not None:
            pairs.append(("front", front, lane.local_coordinates(front.position)[0] - s_e, e.speed, front.speed))
        if rear is not None:
            pairs.append(("rear", rear, s_e - lane.local_coordinates(rear.position)[0], rear.speed, e.speed))
        for side, v, gap, v_back, v_front in pairs:
            bumper = gap - e.LENGTH
            if bumper < c.lane_change_min_gap + c.lane_change_time_gap * max(v_back, 0.0):
                return side, v
            dv = v_back - v_front
            if dv > 0 and dv * dv / (2 * max(bumper - c.lane_change_min_gap, 0.1)) > c.lane_change_max_braking:
                return side, v
        return None, None

    # ---------------------------------------------------------------- act

    def act(self) -> np.ndarray:
        """The next normalized action, shape (2,), for ``env.step``."""
        c, e, g = self.cfg, self.ego, self.ghost
        self._sync()
        self.stop_m = None
        if e.crashed:
            self.state = "crashed"
            return self._finish(self.acc_range[0], 0.0)
        g.follow_road()
        others = self._others()

        # Lane change: switch the target lane once it is safe; meanwhile seek a gap (drop behind
        # a blocking leader of the target lane, let a faster blocking follower pass).
        speed_bias = math.inf
        delay_over = float(self.u.time) >= c.lane_change_delay_s - 1e-9  # env time since reset [s]
        if self.target_lane_id is not None and not self.lane_change_started and delay_over:
            a, b, _ = g.target_lane_index
            target = (a, b, self.target_lane_id)
            side, blocker = ("front", None)
            if self.road.network.get_lane(target).is_reachable_from(g.position):
                side, blocker = self._lane_change_blocker(target)
            if side is None:
                g.target_lane_index = target
                self.lane_change_started = True
            elif blocker is not None and (side == "front" or blocker.speed > e.speed):
                speed_bias = max(blocker.speed - c.gap_seek_speed_offset, 0.0)

        steering = self.steering(g.target_lane_index)

        # Longitudinal: IDM along the target path (and the current lane during a lane change).
        pts, sig, kap = self.paths.path(g.position, self._ego_lanes(), c.path_length)
        speed_ref = min(self._speed_ref(sig, kap), max(speed_bias, 1.0))
        leader, gap, v_lead = self._leader(pts, sig, others)
        self._last_leader = leader
        acc = self._idm(speed_ref, gap, v_lead)
        self.state = "cruise"
        if g.lane_index[:2] == g.target_lane_index[:2] and g.lane_index != g.target_lane_index:
            self.state = "lane_change"
            cur_pts, cur_sig, _ = self.paths.path(g.position, self._ego_lanes(g.lane_index), c.path_length)
            _, gap2, v_lead2 = self._leader(cur_pts, cur_sig, others)
            acc = min(acc, self._idm(speed_ref, gap2, v_lead2))

        # Intersection: gap acceptance at the stop line.
        if self.stop_lane is not None:
            aligned = leader is not None and abs(v_lead) > 0.7 * leader.speed and v_lead > 0
            acc = min(acc, self._intersection(pts, sig, others, leader if aligned else None, speed_ref,
                                              gap if leader is not None and v_lead < c.box_blocked_speed else math.inf))

        acc = self._safety_filter(pts, sig, others, float(np.clip(acc, *self.acc_range)))
        return self._finish(acc, steering)

    def steering(self, lane_index) -> float:
        """Steering angle [rad, highway-env's sign] that follows the centre of ``lane_index``.

        highway-env's cascade (``ControlledVehicle.steering_control``): the lateral offset gives a
        heading command, the heading error a heading-rate command, the rate the slip angle
        beta = asin(L/2 * rate / v) and the steering atan(2 tan beta). With
        ``curvature_feedforward`` the lane's signed curvature kappa at the ego adds what a car
        on the centre line needs: the yaw rate v * kappa, and a body heading asin(L/2 * kappa)
        behind the lane's (the bicycle's centre moves at heading + beta). On a circle of the lane
        the feedback terms are then zero at zero offset. Without it (highway-env's own), the
        heading error must supply the yaw rate, and it comes from a lateral offset towards the
        inside of the curve. The feedback uses the lane heading at the ego (no pursuit lookahead:
        with the feedforward it would only push the car outward)."""
        c, g = self.cfg, self.ghost
        if not c.curvature_feedforward:
            self._steer_lane = tuple(lane_index)
            return float(g.steering_control(lane_index))
        net = self.road.network
        index = tuple(lane_index)
        lane = net.get_lane(index)
        s, lat = lane.local_coordinates(g.position)
        prev = self._steer_lane
        if s < 0.0 and prev is not None and prev != index:
            # follow_road switches to the next lane 2.5 m before the current one ends; until the
            # ego reaches the new lane's start, the lane it is on is followed (a circular lane
            # extrapolated backwards would bend the other way)
            lane = net.get_lane(prev)
            s, lat = lane.local_coordinates(g.position)
        else:
            self._steer_lane = index
        v = utils.not_zero(g.speed)
        kappa = _signed_curvature(lane) if -1e-6 <= s <= lane.length + 1e-6 else 0.0
        heading_cmd = np.clip(np.arcsin(np.clip(-g.KP_LATERAL * lat / v, -1, 1)), -np.pi / 4, np.pi / 4)
        half = g.LENGTH / 2
        body_ref = lane.heading_at(s) + heading_cmd - np.arcsin(np.clip(half * kappa, -1, 1))
        rate = g.KP_HEADING * utils.wrap_to_pi(body_ref - g.heading) + g.speed * kappa
        slip = np.arcsin(np.clip(half / v * rate, -1, 1))
        return float(np.clip(np.arctan(2 * np.tan(slip)), -g.MAX_STEERING_ANGLE, g.MAX_STEERING_ANGLE))

    def _intersection(self, pts, sig, others, leader, speed_ref, slow_leader_gap: float) -> float:
        """Acceleration bound from gap acceptance (inf when not limiting). On the approach the ego
        stops short of the line (or where it is, when it has crept past its stopping point); it
        commits once past the line, or once it cannot stop before the first unsafe conflict zone
        with ``max_stop_decel``. It does not enter the box while a slow or standing vehicle
        (``slow_leader_gap``, IDM gap [m]) would leave it no room to clear the box."""
        c, g = self.cfg, self.ghost
        stop = self.road.network.get_lane(self.stop_lane)
        if self.committed:
            self.state = "committed"
            return math.inf
        if g.target_lane_index[:2] != self.stop_lane[:2]:  # past the line
            self.committed, self.state = True, "committed"
            return math.inf
        skip = {id(leader)} if leader is not None else set()
        zone = self._blocking_zone(pts, sig, others, skip, speed_ref)
        s_e = stop.local_coordinates(g.position)[0]
        if math.isfinite(slow_leader_gap):  # don't block the box
            inner = next((r for r in g.route if r[0] == self.stop_lane[1]), None)
            inner_len = self.road.network.get_lane(inner[:2] + (0,)).length if inner is not None else 0.0
            if slow_leader_gap < stop.length - s_e + inner_len + g.LENGTH + c.box_clearance:
                zone = min(zone, stop.length - s_e - g.LENGTH / 2 + c.zone_clearance)  # front at the line
                self.debug["box_blocked_by"] = (self._last_leader, round(slow_leader_gap, 1))
        d_line = stop.length - g.LENGTH / 2 - c.stop_line_offset - s_e
        if not math.isfinite(zone):
            if not self._line_hold(d_line):
                self.state = "go"
                return math.inf
            # waiting at the line on purpose: stop there, unless it is too late to (a standing car
            # a hair past its stopping point is not "too late")
            d_hold = max(d_line, 0.0)
            if g.speed ** 2 > 2 * c.max_stop_decel * d_hold + c.line_stand_mps ** 2:
                self.committed, self.state = True, "committed"
                return math.inf
            self.state, self.stop_m = "yield", float(d_hold)
            return self._stop_at(d_hold)
        d_zone = zone - c.zone_clearance  # centre stopping point before the zone
        d_stop = min(max(d_line, 0.0), d_zone)  # crept past the stopping point: hold there
        if g.speed ** 2 > 2 * c.max_stop_decel * max(d_zone, 0.0):
            self.committed = True  # cannot stop before the conflict any more
            self.state = "committed"
            return math.inf
        self.state = "yield"
        self.stop_m = float(d_stop)
        return self._stop_at(d_stop)

    def _line_hold(self, d_line: float) -> bool:
        """Whether the ego waits at the line although its gap check lets it go (ExpertConfig
        `stop_at_line`, `line_hold_s`). d_line: the ego centre's distance to its stopping point at
        the line [m, along the route]. Called once per act() in which the gap check says go."""
        c = self.cfg
        standing = self.ego.speed < c.line_stand_mps and d_line <= c.line_stand_within_m
        self.stood_at_line |= standing
        if c.stop_at_line and not self.stood_at_line:
            return True
        if standing and self.line_hold_left_s > 1e-9:
            self.line_hold_left_s -= float(self.scenario.dt)
            return True
        return False

    def _stop_at(self, d: float) -> float:
        """Acceleration that brings the ego to a standstill ``d`` m ahead: tracks the
        ``stop_decel`` profile, and the exact constant deceleration once that is harder."""
        c, v = self.cfg, max(self.ego.speed, 0.0)
        if d <= 0.05:
            return -v / self.scenario.dt
        a_req = v * v / (2.0 * d)
        if a_req >= 0.8 * c.stop_decel:
            return -a_req
        v_des = math.sqrt(2.0 * c.stop_decel * d)
        return min((v_des - v) / c.stop_tau, c.idm_acc_max)

    def _finish(self, acc: float, steering: float) -> np.ndarray:
        if acc < 0.0:  # brake to a standstill at most, never into reverse
            acc = max(acc, -max(self.ego.speed, 0.0) / self.scenario.dt)
        acc = float(np.clip(acc, *self.acc_range))
        steering = float(np.clip(steering, *self.steer_range))
        self.last_action_physical = np.array([acc, steering])
        return np.array([utils.lmap(acc, self.acc_range, [-1.0, 1.0]),
                         utils.lmap(steering, self.steer_range, [-1.0, 1.0])], dtype=np.float64)


@dataclass
class Rollout:
    """One expert episode: normalized actions (T, 2), physical actions (T, 2) [m/s^2, rad], ego
    sim states (T + 1, 4) [x m, y m, heading rad, speed m/s] (index 0 = after reset), the expert's
    decision per step, the outcome and the wall time per step [ms]: ``ms_per_step`` for
    ``expert.act()`` + ``env.step``, ``ms_expert_per_step`` for ``expert.act()`` alone."""

    scenario: str
    command: str
    seed: int
    traffic: float
    actions: np.ndarray
    actions_physical: np.ndarray
    states: np.ndarray
    decisions: list[str]
    crashed: bool
    success: bool
    timeout: bool
    ms_per_step: float
    ms_expert_per_step: float

    @property
    def steps(self) -> int:
        return len(self.actions)


def rollout(scenario: str | ScenarioConfig, command: str | int, seed: int, traffic: float = 1.0,
            config: ExpertConfig | None = None, max_steps: int | None = None) -> Rollout:
    """Run the expert for one episode until collision, success or timeout."""
    import time

    from closed_loop.scenarios import EpisodeMonitor, make_env

    sc = get_scenario(scenario)
    env = make_env(sc, command, seed, traffic)
    try:
        expert = Expert(env, command, sc, config)
        mon = EpisodeMonitor.start(env, sc, command)
        ego = env.unwrapped.vehicle
        states = [[*ego.position, ego.heading, ego.speed]]
        acts, phys, decisions = [], [], []
        limit = max_steps or sc.max_steps
        t0 = time.perf_counter()
        t_expert = 0.0
        status = mon.status(env)
        while len(acts) < limit:
            t1 = time.perf_counter()
            a = expert.act()
            t_expert += time.perf_counter() - t1
            env.step(a)
            mon.update(env)
            acts.append(a)
            phys.append(expert.last_action_physical.copy())
            decisions.append(expert.state)
            states.append([*ego.position, ego.heading, ego.speed])
            status = mon.status(env)
            if status.done:
                break
        n = max(len(acts), 1)
        ms = (time.perf_counter() - t0) * 1000.0 / n
        return Rollout(scenario=sc.name, command=command_name(command), seed=int(seed), traffic=float(traffic),
                       actions=np.array(acts).reshape(-1, 2), actions_physical=np.array(phys).reshape(-1, 2),
                       states=np.array(states), decisions=decisions, crashed=status.crashed,
                       success=status.success, timeout=not (status.crashed or status.success),
                       ms_per_step=ms, ms_expert_per_step=t_expert * 1000.0 / n)
    finally:
        env.close()
