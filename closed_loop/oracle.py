"""Ground-truth corridors computed at run time from the simulator (the `oracle` and `lane` planners).

A corridor is a ribbon one lane wide around a reference path, from `behind_m` behind the ego to
`ahead` metres ahead of it, as a ground polygon in the ego frame (ISO 8855: x forward, y left, m),
cut `cut_margin_m` before the nearest vehicle in it:

- intersection commands: the lanes of the command's route (approach lane -> the junction's inner
  lane -> exit lane), fixed at reset;
- follow_lane: the current lane and its successors with the same lane id;
- change_lane_*: the target lane joined from the current one: a quintic lateral blend from the
  ego's offset into the target lane's centre over `lane_change_time_s * speed` metres. The blend is
  anchored (fixed in the lane's coordinates) once the target lane has a gap (a MOBIL-style check
  on its leader and follower); until then the corridor is the current lane.

Which vehicles cut it: every other vehicle whose footprint overlaps the ribbon ahead of the ego's
front bumper (vehicles beside or behind the ego are ignored: braking cannot avoid them) and, with
`predict_s` > 0, every vehicle whose predicted sweep (the area it covers along its own route in
the next `predict_s` s at its current speed; with `others_routes` "any" or "priority", along each
route its lane allows, or each one on which it does not give way) crosses the ribbon ahead in a
conflict: the time window in which it occupies the crossing (constant speed) and the ego's (from
its speed, accelerating at `go_accel` up to the cruise speed) overlap within `time_margin_s`. The corridor
then ends before the crossing (the ego yields); a conflict the ego can no longer stop before with
`commit_decel` is ignored (committed), and so are the sweeps of followers (behind the ego, same
direction). With `predict_s` = 0 the corridor is cut at current footprints only.

The `lane` baseline uses the same ribbon without any cut and without lane changes (`cut=False`,
`lane_change=False`).

Frames: highway-env's sim frame inside (y to the driver's right); everything handed back is in the
ego frame via `closed_loop.frames.sim_to_ego`. Units: m, s, rad.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from closed_loop.frames import sim_to_ego
from closed_loop.metrics import vehicle_corners_sim
from closed_loop.scenarios import INTERSECTION_DESTINATIONS, LANE_CHANGE_OFFSET, get_scenario
from perception.commands import command_name

__all__ = ["OracleConfig", "OracleCorridor", "RoutePath", "CorridorOracle", "OTHERS_ROUTES", "ribbon_polygon", "route_options"]

LaneIndex = tuple


@dataclass(frozen=True)
class OracleConfig:
    ahead_min_m: float = 50.0  # the ribbon reaches max(ahead_min_m, ahead_time_s * speed) ahead
    ahead_time_s: float = 5.0
    ahead_max_m: float = 120.0
    behind_m: float = 6.0  # ... and this far behind the ego's centre
    step_m: float = 1.0  # sampling of the reference path
    width_m: float | None = None  # ribbon width (None: the lane's width)
    cut: bool = True  # cut at the nearest vehicle (False: the `lane` baseline)
    cut_margin_m: float = 1.0  # the corridor ends this far before the vehicle
    predict_s: float = 7.0  # sweep other vehicles along their routes (0: current footprints only)
    predict_inflate_m: float = 0.3  # sweeps are this much wider than the vehicle on each side
    # whose routes the sweeps follow: "own", each vehicle's own route (privileged: highway-env's
    # cars do not signal, so no image shows where one will turn); "any", every route its lane
    # allows at the next junction, each swept (what a camera can know; session 29); "priority",
    # those of them on which it does not give way to the ego (its junction lane's priority is not
    # below the ego's: the right of way, which the map shows)
    others_routes: str = "own"
    time_margin_s: float = 1.0  # occupancy windows closer than this are a conflict
    go_accel: float = 2.0  # m/s^2 the ego's occupancy window assumes
    # m/s: the top speed of the ego's occupancy window (None: the scenario's cruise speed, the
    # expert's way of crossing); lower models a car that crosses slower (the yield labels of a
    # learned planner, collect/dagger --yield-label-crossing-speed)
    crossing_speed_mps: float | None = None
    commit_decel: float = 4.5  # m/s^2: a conflict the ego cannot stop before any more is ignored
    gate_overshoot_m: float = 1.0  # intersection: the ego still yields at the line this far past it
    stop_line_offset_m: float = 1.5  # ... with its front bumper this far before it
    lane_change: bool = True  # change_lane_*: blend into the target lane (False: keep the lane)
    lane_change_time_s: float = 3.0  # the blend's length in seconds of travel ...
    lane_change_min_m: float = 25.0  # ... and at least this many metres
    gap_min_m: float = 3.0  # lane-change gap check: bumper gap at standstill
    gap_time_s: float = 0.6  # ... plus this many seconds of the rear vehicle's speed
    gap_max_braking: float = 2.5  # m/s^2 imposed on the new follower / on the ego
    gap_seek_offset_mps: float = 2.0  # while blocked: cruise this much slower than the blocker

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class OracleCorridor:
    """One ground-truth corridor, ego frame: polygon (M, 2) (empty when cut at the ego), its
    reference path centre (N, 2) and arc lengths sigma (N,) (0 at the ego's projection),
    length_ahead: how far ahead of the ego's centre it reaches (m), cut_by: index in
    road.vehicles of the vehicle that cut it (-1: none), cut_kind: "footprint" / "predicted" / "",
    kind: "route" / "lane" / "lane_change" / "lane_change_wait"."""

    polygon: np.ndarray
    centre: np.ndarray
    sigma: np.ndarray
    length_ahead: float
    cut_by: int
    cut_kind: str
    kind: str


def _smoothstep5(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * t * (10.0 + t * (-15.0 + 6.0 * t))


def ribbon_polygon(points: np.ndarray, half_width: float) -> np.ndarray:
    """A polyline (N, 2) -> the ribbon polygon (2N, 2) +- half_width along its normals."""
    p = np.asarray(points, dtype=np.float64)
    d = np.gradient(p, axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    n = np.stack([-d[:, 1], d[:, 0]], 1)
    return np.concatenate([p + half_width * n, (p - half_width * n)[::-1]])


class RoutePath:
    """A sequence of lanes followed by arc length. `lanes` grows on demand: when fewer than the
    requested metres are left, the successor road (the only one, or the next lane of `route`) is
    appended with the same lane id. `locate` advances monotonically (the ego's progress)."""

    def __init__(self, network, lanes: list[LaneIndex], route: list[LaneIndex] | None = None,
                 extend: bool = True):
        self.network = network
        self.lanes: list[LaneIndex] = [tuple(lanes[0])]
        self.route = [tuple(r) for r in (route or [])]
        self.extend = extend
        for ln in lanes[1:]:
            self.lanes.append(tuple(ln))
        self.objs = [network.get_lane(ln) for ln in self.lanes]
        self.start_s = [0.0]
        for lane in self.objs[:-1]:
            self.start_s.append(self.start_s[-1] + float(lane.length))
        self.i = 0

    def _grow(self) -> bool:
        if not self.extend:
            return False
        a, b, k = self.lanes[-1]
        nxt = None
        for r in self.route:
            if r[0] == b:
                n_next = len(self.network.graph[b][r[1]])
                nk = r[2] if r[2] is not None else (k if k < n_next else 0)
                nxt = (b, r[1], nk)
                break
        if nxt is None:
            succ = self.network.graph.get(b, {})
            if len(succ) != 1:
                return False
            c = next(iter(succ))
            nxt = (b, c, k if k < len(succ[c]) else 0)
        cur, nl = self.objs[-1], self.network.get_lane(nxt)
        gap = float(np.linalg.norm(cur.position(cur.length, 0.0) - nl.position(0.0, 0.0)))
        if gap > 1.0:  # not a continuation (an exit lane's end is another entry's start)
            return False
        self.start_s.append(self.start_s[-1] + float(cur.length))
        self.lanes.append(nxt)
        self.objs.append(nl)
        return True

    @property
    def end_s(self) -> float:
        return self.start_s[-1] + float(self.objs[-1].length)

    def ensure(self, s_global: float) -> None:
        while self.end_s < s_global and self._grow():
            pass

    def locate(self, position: np.ndarray) -> tuple[float, float]:
        """The ego's (global arc length, lateral offset) on the route; advances lane by lane."""
        while True:
            lane = self.objs[self.i]
            s, lat = lane.local_coordinates(position)
            if s > lane.length and (self.i + 1 < len(self.objs) or self._grow()):
                self.i += 1
                continue
            return self.start_s[self.i] + float(s), float(lat)

    def points(self, s_global: np.ndarray, lateral: np.ndarray | float = 0.0) -> np.ndarray:
        """Sim-frame points (N, 2) at global arc lengths (N,) and lateral offsets (right +)."""
        s_global = np.asarray(s_global, dtype=np.float64)
        self.ensure(float(s_global.max()) if len(s_global) else 0.0)
        lat = np.broadcast_to(np.asarray(lateral, dtype=np.float64), s_global.shape)
        starts = np.asarray(self.start_s)
        idx = np.clip(np.searchsorted(starts, s_global, side="right") - 1, 0, len(self.objs) - 1)
        out = np.empty((len(s_global), 2))
        for j, (sg, li, d) in enumerate(zip(s_global, idx, lat)):
            out[j] = self.objs[li].position(float(sg - starts[li]), float(d))
        return out

    def width_at(self, s_global: float) -> float:
        starts = np.asarray(self.start_s)
        li = int(np.clip(np.searchsorted(starts, s_global, side="right") - 1, 0, len(self.objs) - 1))
        return float(self.objs[li].width_at(float(s_global - starts[li])))


def _vehicle_path_lanes(network, v) -> tuple[LaneIndex, list]:
    lane_index = tuple(getattr(v, "target_lane_index", None) or v.lane_index)
    if lane_index[:2] != tuple(v.lane_index[:2]):
        lane_index = tuple(v.lane_index)
    return lane_index, list(getattr(v, "route", None) or [])


OTHERS_ROUTES = ("own", "any", "priority")


def route_options(network, lane_index: LaneIndex, max_hops: int = 3) -> list[list[LaneIndex]]:
    """Every route a vehicle on `lane_index` can take through the next branching node: the road
    network's successors followed node by node (up to `max_hops` nodes) until a node with several
    successors, one route (a list of (from, to, None) lane indices, RoutePath's format) per
    successor there; one route when nothing branches within reach."""
    node, prefix = lane_index[1], []
    for _ in range(max_hops):
        succ = network.graph.get(node, {})
        if len(succ) > 1:
            return [prefix + [(node, c, None)] for c in succ]
        if not succ:
            break
        c = next(iter(succ))
        prefix.append((node, c, None))
        node = c
    return [prefix]


def _route_priority(network, lane_index: LaneIndex, route: list) -> int:
    """The lowest lane priority (highway-env's `AbstractLane.priority`, 0 when unset) on a route
    from `lane_index` on: where a car on it gives way at a regulated junction."""
    lanes = [tuple(lane_index)] + [(a, b, 0) for a, b, _ in route]
    prios = []
    for ln in lanes:
        try:
            prios.append(int(getattr(network.get_lane(ln), "priority", 0)))
        except (KeyError, IndexError):
            break
    return min(prios) if prios else 0


def _sweep_sim(network, v, horizon_s: float, inflate: float, step: float = 1.5, routes: str = "own",
               ego_priority: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """The areas (polygons, sim frame) a vehicle covers in the next horizon_s s at its current
    speed, each with its path (points (N, 2) from its rear): one along its own route
    (routes="own"), or one along each route its lane allows (routes="any", `route_options`), or
    along those of them on which it does not give way to the ego (routes="priority": a route
    whose junction lane has a lower priority than `ego_priority`, the ego's junction lane's, is
    left out: highway-env's regulated road makes such a car yield); empty when it does not move
    or is off the network."""
    dist = max(float(v.speed), 0.0) * horizon_s
    if dist < 0.5:
        return []
    lane_index, own = _vehicle_path_lanes(network, v)
    options = [own] if routes == "own" else route_options(network, lane_index)
    if routes == "priority" and ego_priority is not None:
        options = [r for r in options if _route_priority(network, lane_index, r) >= ego_priority]
    out = []
    for route in options:
        try:
            rp = RoutePath(network, [lane_index], route)
            s0, _ = rp.locate(np.asarray(v.position))
        except Exception:  # noqa: BLE001 - a vehicle off the network: no prediction
            return []
        n = max(2, int(math.ceil((dist + v.LENGTH) / step)) + 1)
        s = np.linspace(s0 - v.LENGTH / 2, s0 + v.LENGTH / 2 + dist, n)
        pts = rp.points(s, 0.0)
        out.append((ribbon_polygon(pts, v.WIDTH / 2 + inflate), pts))
    return out


def _time_to_cover(d: float, v0: float, a: float, v_max: float) -> float:
    """Time (s) to cover d >= 0 m from speed v0 accelerating at a > 0 up to v_max."""
    d, v0 = max(d, 0.0), max(v0, 0.0)
    v_max = max(v_max, v0, 1e-3)
    d_acc = (v_max ** 2 - v0 ** 2) / (2 * a)
    if d <= d_acc:
        return (-v0 + math.sqrt(v0 * v0 + 2 * a * d)) / a
    return (v_max - v0) / a + (d - d_acc) / v_max


class CorridorOracle:
    """Per-episode ground-truth corridor source. `corridor(env)` each policy step."""

    def __init__(self, env, command: str | int, scenario=None, config: OracleConfig = OracleConfig()):
        from closed_loop.expert import scenario_of_env

        u = env.unwrapped
        if config.others_routes not in OTHERS_ROUTES:
            raise ValueError(f"others_routes must be one of {OTHERS_ROUTES}, got {config.others_routes!r}")
        self.cfg = config
        self.command = command_name(command)
        self.scenario = get_scenario(scenario) if scenario is not None else scenario_of_env(env)
        self.network = u.road.network
        ego = u.vehicle
        self.ego_length, self.ego_width = float(ego.LENGTH), float(ego.WIDTH)
        self.cruise_speed = float(self.scenario.target_speed)
        start = tuple(ego.lane_index)
        self.lane_change_offset = LANE_CHANGE_OFFSET.get(self.command, 0) if config.lane_change else 0
        self.destination = INTERSECTION_DESTINATIONS.get(self.command)
        self.stop_line_s: float | None = None
        self.ego_priority: int | None = None
        if self.destination is not None:
            nodes = self.network.shortest_path(start[1], self.destination)
            if not nodes:
                raise ValueError(f"no route from {start} to {self.destination}")
            if nodes[0] != start[1]:
                nodes = [start[1]] + list(nodes)
            lanes = [start] + [(a, b, 0) for a, b in zip(nodes[:-1], nodes[1:])]
            self.path = RoutePath(self.network, lanes, extend=False)
            self.kind = "route"
            self.stop_line_s = self.path.start_s[1]  # the junction's entry on the route
            # the ego's junction lane's priority (others_routes="priority")
            self.ego_priority = int(getattr(self.network.get_lane(lanes[1]), "priority", 0))
        else:
            self.path = RoutePath(self.network, [start])
            self.kind = "lane"
        self.s_ego = 0.0
        self.speed_hint: float | None = None  # a cruise speed the corridor asks for (gap seeking)
        self.target: RoutePath | None = None
        if self.lane_change_offset:
            a, b, k = start
            tk = k + self.lane_change_offset
            if not 0 <= tk < len(self.network.graph[a][b]):
                raise ValueError(f"{self.command}: no lane {tk} beside lane {start}")
            self.target = RoutePath(self.network, [(a, b, tk)])
        self.anchor: tuple[float, float, float] | None = None  # (s0, d0, length) on the target path

    # ---------------------------------------------------------------------------------- helpers
    def _ahead(self, speed: float) -> float:
        c = self.cfg
        return float(min(c.ahead_max_m, max(c.ahead_min_m, c.ahead_time_s * max(speed, 0.0))))

    def _gap_ok(self, road, ego) -> bool:
        """MOBIL-style check of the target lane's leader and follower at the ego's position. When
        it fails, `speed_hint` asks to drop behind the blocking leader (or to let a faster blocking
        follower pass): its speed minus `gap_seek_offset_mps`."""
        c = self.cfg
        lane_index = self.target.lanes[self.target.i]
        front, rear = road.neighbour_vehicles(ego, lane_index)
        lane = self.network.get_lane(lane_index)
        s_e = lane.local_coordinates(ego.position)[0]
        pairs = []
        if front is not None:
            pairs.append((lane.local_coordinates(front.position)[0] - s_e, ego.speed, front.speed))
        if rear is not None:
            pairs.append((s_e - lane.local_coordinates(rear.position)[0], rear.speed, ego.speed))
        for side, (gap, v_back, v_front) in zip(["front"] * (front is not None) + ["rear"], pairs):
            bumper = gap - ego.LENGTH
            dv = v_back - v_front
            if (bumper < c.gap_min_m + c.gap_time_s * max(v_back, 0.0)
                    or (dv > 0 and dv * dv / (2 * max(bumper - c.gap_min_m, 0.1)) > c.gap_max_braking)):
                blocker = front if side == "front" else rear
                if side == "front" or blocker.speed > ego.speed:
                    self.speed_hint = max(float(blocker.speed) - c.gap_seek_offset_mps, 0.0)
                return False
        return True

    def reference(self, env) -> tuple[np.ndarray, np.ndarray, float, str]:
        """Reference path (sim points (N, 2), sigma (N,)), ribbon width and kind, this step."""
        u = env.unwrapped
        ego = u.vehicle
        c = self.cfg
        pos = np.asarray(ego.position, dtype=np.float64)
        ahead = self._ahead(ego.speed)
        # vertices a quarter step off the planner's 0.5 m cross-sections (a section cast exactly
        # through a polygon vertex can read as zero width)
        sig = np.arange(-c.behind_m + 0.25 * c.step_m, ahead + 1e-9, c.step_m)
        self.speed_hint = None
        if self.target is not None:
            s_t, d_t = self.target.locate(pos)
            if self.anchor is None and self._gap_ok(u.road, ego):
                length = max(c.lane_change_min_m, c.lane_change_time_s * max(ego.speed, 0.0))
                self.anchor = (s_t, d_t, length)
            if self.anchor is not None:
                s0, d0, length = self.anchor
                S = s_t + sig
                lat = d0 * (1.0 - _smoothstep5((S - s0) / length))
                width = c.width_m or self.target.width_at(s_t)
                return self.target.points(S, lat), sig, width, "lane_change"
            kind = "lane_change_wait"
        else:
            kind = self.kind
        s_e, _ = self.path.locate(pos)
        self.s_ego = s_e
        S = s_e + sig
        if not self.path.extend:  # a fixed route: stop at its end
            keep = S <= self.path.end_s
            S, sig = S[keep], sig[keep]
        width = c.width_m or self.path.width_at(s_e)
        return self.path.points(S, 0.0), sig, width, kind

    # ---------------------------------------------------------------------------------- corridor
    def corridor(self, env) -> OracleCorridor:
        u = env.unwrapped
        ego = u.vehicle
        c = self.cfg
        pts_sim, sig, width, kind = self.reference(env)
        centre = sim_to_ego(pts_sim, ego.position, ego.heading)
        half_l = self.ego_length / 2
        if len(centre) < 2:
            return OracleCorridor(np.zeros((0, 2)), centre, sig, 0.0, -1, "", kind)
        ribbon = Polygon(ribbon_polygon(centre, width / 2))
        if not ribbon.is_valid:
            ribbon = ribbon.buffer(0)
        s_cut, cut_by, cut_kind = float(sig[-1]), -1, ""
        if c.cut:
            s_cut, cut_by, cut_kind = self._cut(u, ego, centre, sig, ribbon, s_cut, half_l)
        keep = sig < s_cut
        if keep.sum() < 1 or s_cut <= sig[0]:
            return OracleCorridor(np.zeros((0, 2)), centre, sig, float(s_cut), cut_by, cut_kind, kind)
        last = np.array([np.interp(s_cut, sig, centre[:, 0]), np.interp(s_cut, sig, centre[:, 1])])
        cen_cut = np.vstack([centre[keep], last[None]]) if s_cut < sig[-1] else centre
        if len(cen_cut) < 2:
            return OracleCorridor(np.zeros((0, 2)), centre, sig, float(s_cut), cut_by, cut_kind, kind)
        poly = ribbon_polygon(cen_cut, width / 2)
        return OracleCorridor(poly, centre, sig, float(s_cut), cut_by, cut_kind, kind)

    def _cut(self, u, ego, centre, sig, ribbon, s_cut, half_l):
        c = self.cfg
        line = LineString(centre)
        s_first = float(sig[0])
        cut_by, cut_kind = -1, ""
        stop_dist = max(ego.speed, 0.0) ** 2 / (2 * c.commit_decel)
        reach = float(sig[-1]) + 10.0
        followers: set[int] = set()
        cand = []
        for idx, v in enumerate(u.road.vehicles):
            if v is ego:
                continue
            rel = sim_to_ego(np.asarray(v.position)[None], ego.position, ego.heading)[0]
            if np.hypot(*rel) > reach + max(v.speed, 0.0) * c.predict_s + 10.0:
                continue
            foot = Polygon(sim_to_ego(vehicle_corners_sim(v), ego.position, ego.heading))
            cand.append((idx, v, foot))
            dh = abs((float(v.heading) - float(ego.heading) + math.pi) % (2 * math.pi) - math.pi)
            if rel[0] < 0.0 and dh < math.radians(60):  # behind, same direction: a follower
                followers.add(idx)
        # current footprints
        for idx, v, foot in cand:
            if not foot.intersects(ribbon):
                continue
            inter = foot.intersection(ribbon)
            s = np.array([line.project(shapely.Point(p)) for p in shapely.get_coordinates(inter)]) + s_first
            if len(s) == 0:
                continue
            if s.max() <= half_l:  # beside or behind the ego
                followers.add(idx)
                continue
            s_here = max(float(s.min()) - c.cut_margin_m, 0.0)
            if s_here < s_cut:
                s_cut, cut_by, cut_kind = s_here, idx, "footprint"
        v_e = max(float(ego.speed), 0.0)
        # the top speed of the ego's occupancy window
        v_top = self.cruise_speed if c.crossing_speed_mps is None else min(self.cruise_speed, c.crossing_speed_mps)
        gate = None  # intersection: predicted conflicts are yielded to at the stop line
        predict = c.predict_s > 0
        if predict and self.stop_line_s is not None:
            sig_line = self.stop_line_s - self.s_ego - c.stop_line_offset_m
            if sig_line - half_l > -c.gate_overshoot_m and (v_e <= 1.0 or stop_dist <= sig_line - half_l + 0.5):
                gate = sig_line
            else:
                predict = False  # past the line (or unable to stop before it): committed
        if predict:
            ahead_ribbon = ribbon.intersection(shapely.box(half_l, -1e3, 1e3, 1e3))
            for idx, v, foot in cand:
                if idx in followers:
                    continue
                for sw_poly, sw_path in _sweep_sim(self.network, v, c.predict_s, c.predict_inflate_m,
                                                   routes=c.others_routes, ego_priority=self.ego_priority):
                    sweep = Polygon(sim_to_ego(sw_poly, ego.position, ego.heading))
                    if not sweep.is_valid:
                        sweep = sweep.buffer(0)
                    if not sweep.intersects(ahead_ribbon):
                        continue
                    xy = shapely.get_coordinates(sweep.intersection(ahead_ribbon))
                    if len(xy) == 0:
                        continue
                    pts = shapely.points(xy)
                    e = shapely.line_locate_point(line, pts) + s_first  # along the ego's path
                    o_line = LineString(sim_to_ego(sw_path, ego.position, ego.heading))
                    o = shapely.line_locate_point(o_line, pts) - v.LENGTH / 2  # along its path, from its centre
                    vo = max(float(v.speed), 0.1)
                    t_o_in = max(float(o.min()) - v.LENGTH / 2, 0.0) / vo
                    t_o_out = (float(o.max()) + v.LENGTH / 2) / vo
                    t_e_in = _time_to_cover(float(e.min()) - half_l, v_e, c.go_accel, v_top)
                    t_e_out = _time_to_cover(float(e.max()) + half_l, v_e, c.go_accel, v_top)
                    if t_e_in > t_o_out + c.time_margin_s or t_o_in > t_e_out + c.time_margin_s:
                        continue  # no conflict: one clears it before the other arrives
                    s_here = max(float(e.min()) - c.cut_margin_m, 0.0)
                    if gate is not None and float(e.min()) > gate - c.cut_margin_m:
                        s_here = max(gate, 0.0)  # wait at the line, not inside the junction
                    elif v_e > 1.0 and s_here - half_l < stop_dist:
                        continue  # committed: the ego cannot stop before it any more
                    if s_here < s_cut:
                        s_cut, cut_by, cut_kind = s_here, idx, "predicted"
        return s_cut, cut_by, cut_kind
