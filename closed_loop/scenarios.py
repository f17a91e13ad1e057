"""Driving scenarios for the six commands: which highway-env world, how it is configured, when it ends.

Three road types (``ScenarioConfig.scenario_class``):

- ``intersection``: highway-env's ``intersection-v0`` (4-way, one lane per direction). The ego enters
  from the south (``o0``); the command picks its destination: ``turn_left`` -> ``o1``,
  ``go_straight`` -> ``o2``, ``turn_right`` -> ``o3``.
- ``multi_lane``: highway-env's ``highway-v0`` (straight, 4 lanes). ``follow_lane``,
  ``change_lane_left``, ``change_lane_right``; the ego starts in a lane where the change is possible.
- ``curved_road``: ``curved-road-v0`` defined here: a 2-lane road of straights and circular arcs
  (S-curves, radii drawn per seed), IDM traffic. ``follow_lane`` only.

Every environment uses the kinematic continuous-action ego (a plain ``Vehicle``; ``dynamical=False``,
a in [-5, 5] m/s^2, delta in [-pi/4, pi/4] rad), a Kinematics observation, policy 10 Hz and
simulation 20 Hz (two frames per ``env.step``).

Frames/units: highway-env's sim frame (metres, radians, y to the driver's right at heading 0);
lane ids grow to the driver's RIGHT (lane 0 is the leftmost lane), so a change to the left lowers
the lane id. Convert to the ISO frames with ``closed_loop.frames`` only.

Determinism: ``make_env(scenario, command, seed, traffic)`` builds the same world for the same
arguments whatever was built before in the process: the IDM class attributes that
``intersection-v0`` overwrites are set explicitly on every call, and intersection traffic uses its
own subclass so the overwrite never reaches the other road types.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from typing import Any

import gymnasium as gym
import highway_env  # noqa: F401  (registers the highway-env environments)
import numpy as np
from highway_env import utils
from highway_env.envs.highway_env import HighwayEnv
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle

from perception.commands import COMMANDS, command_id, command_name

__all__ = [
    "ScenarioConfig", "SCENARIOS", "INTERSECTION_DESTINATIONS", "LANE_CHANGE_OFFSET",
    "IntersectionIDMVehicle", "CurvedRoadEnv", "scenario_for_command", "get_scenario", "make_env",
    "EpisodeMonitor", "EpisodeStatus", "command_completed", "ego_lane_offset", "with_overrides",
    "IDM_DEFAULTS", "IDM_INTERSECTION", "HIGHWAY_ENV_SPAWN_RATE", "TowCrashedTraffic",
]

# --------------------------------------------------------------------------------------------------
# IDM class attributes (the leak guard)
# --------------------------------------------------------------------------------------------------

#: highway-env 1.12.1's own IDMVehicle values (behavior.py), restored on every make_env.
IDM_DEFAULTS: dict[str, float] = {
    "DISTANCE_WANTED": 5.0 + 5.0,  # 5 m + LENGTH, centre to centre [m]
    "COMFORT_ACC_MAX": 3.0,  # [m/s^2]
    "COMFORT_ACC_MIN": -5.0,  # [m/s^2]
    "TIME_WANTED": 1.5,  # [s]
}
#: The values intersection-v0's ``_make_vehicles`` writes onto the traffic class.
IDM_INTERSECTION: dict[str, float] = {
    "DISTANCE_WANTED": 7.0, "COMFORT_ACC_MAX": 6.0, "COMFORT_ACC_MIN": -3.0, "TIME_WANTED": 1.5,
}


class IntersectionIDMVehicle(IDMVehicle):
    """intersection-v0's traffic. ``_make_vehicles`` overwrites the class attributes of the traffic
    class on every reset; with this subclass the overwrite stays here instead of leaking into
    ``IDMVehicle`` (and so into every highway / curved-road world made later)."""


def _set_class_attributes(cls: type, values: dict[str, float]) -> None:
    for key, value in values.items():
        setattr(cls, key, value)


# --------------------------------------------------------------------------------------------------
# The curved road
# --------------------------------------------------------------------------------------------------


class CurvedRoadEnv(HighwayEnv):
    """A multi-lane road of straights and circular arcs alternating left/right (S-curves).

    The geometry is drawn from ``np_random`` at every reset (so it depends on the seed only):
    a first straight, then arcs of lane-0 radius in ``radius_range`` [m] and angle in
    ``arc_angle_range_deg`` alternating in direction (the heading stays within one arc angle of
    the start, so the road never crosses itself), separated by straights of ``straight_range`` m.
    Lane ``k`` runs ``k * 4`` m to the right of lane 0. Road nodes are ``"c0"``, ``"c1"``, ...;
    every section has the same number of lanes, so vehicles keep their lane id across sections.
    Traffic: ``vehicles_count`` IDM vehicles spread over ``[-40, 40 + spread]`` m around the ego,
    slower than the speed limit, at least ``min_gap`` m apart on a lane.
    """

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update({
            "lanes_count": 2,
            "vehicles_count": 8,
            "vehicles_density": 1.0,
            "speed_limit": 15.0,  # [m/s]
            "road_length": 900.0,  # [m], lane 0
            "first_straight_range": [15.0, 50.0],  # [m]
            "straight_range": [0.0, 40.0],  # [m]
            "radius_range": [50.0, 160.0],  # lane-0 centreline radius [m]
            "arc_angle_range_deg": [25.0, 75.0],
            "ego_longitudinal": 10.0,  # [m] along lane 0 from the road start
            "traffic_spread": 250.0,  # [m] ahead of the ego, at density 1
            "min_gap": 18.0,  # [m] centre to centre, same lane
            "initial_lane_id": None,
            "neighbour_vehicles_connected_lanes": True,  # IDM sees leaders on the next section
            "duration": 15,
        })
        return config

    def _create_road(self) -> None:
        cfg, rng = self.config, self.np_random
        n_lanes, width = int(cfg["lanes_count"]), AbstractLane.DEFAULT_WIDTH
        net = RoadNetwork()
        pos, heading = np.zeros(2), 0.0  # lane-0 reference pose, sim frame
        total, node, turn_sign = 0.0, 0, float(rng.choice([-1.0, 1.0]))
        limit = float(cfg["speed_limit"])

        def line_types(k: int) -> list[int]:
            # CONTINUOUS, not CONTINUOUS_LINE: highway-env draws the latter as one straight chord
            return [LineType.CONTINUOUS if k == 0 else LineType.STRIPED,
                    LineType.CONTINUOUS if k == n_lanes - 1 else LineType.NONE]

        def add_straight(length: float) -> None:
            nonlocal pos, total, node
            if length <= 0.5:
                return
            d = np.array([np.cos(heading), np.sin(heading)])
            right = np.array([-d[1], d[0]])  # +pi/2 in the sim frame = driver's right
            for k in range(n_lanes):
                start = pos + k * width * right
                net.add_lane(f"c{node}", f"c{node + 1}", StraightLane(
                    start, start + length * d, width=width, line_types=line_types(k), speed_limit=limit))
            pos, total, node = pos + length * d, total + length, node + 1

        def add_arc(radius: float, angle: float, sign: float) -> None:
            """sign +1: heading grows (a right turn for the driver), -1: a left turn."""
            nonlocal pos, heading, total, node
            to_centre = heading + sign * np.pi / 2
            centre = pos + radius * np.array([np.cos(to_centre), np.sin(to_centre)])
            phase0 = to_centre + np.pi
            for k in range(n_lanes):
                r_k = radius - sign * k * width  # lanes to the right are inside a right turn
                net.add_lane(f"c{node}", f"c{node + 1}", CircularLane(
                    centre, r_k, phase0, phase0 + sign * angle, clockwise=sign > 0, width=width,
                    line_types=line_types(k), speed_limit=limit))
            phase1 = phase0 + sign * angle
            pos = centre + radius * np.array([np.cos(phase1), np.sin(phase1)])
            heading, total, node = heading + sign * angle, total + radius * angle, node + 1

        add_straight(float(rng.uniform(*cfg["first_straight_range"])))
        while total < cfg["road_length"]:
            radius = float(rng.uniform(*cfg["radius_range"]))
            angle = np.radians(float(rng.uniform(*cfg["arc_angle_range_deg"])))
            add_arc(radius, angle, turn_sign)
            turn_sign = -turn_sign
            add_straight(float(rng.uniform(*cfg["straight_range"])))
        self.road = Road(network=net, np_random=self.np_random, record_history=cfg["show_trajectories"],
                         neighbour_vehicles_connected_lanes=cfg["neighbour_vehicles_connected_lanes"])
        self._sections = [(f"c{i}", f"c{i + 1}") for i in range(node)]

    def lane_position(self, lane_id: int, s: float) -> tuple[tuple[str, str, int], float]:
        """Distance ``s`` [m] along lane ``lane_id`` from the road start -> (lane index, local s)."""
        for a, b in self._sections:
            lane = self.road.network.get_lane((a, b, lane_id))
            if s <= lane.length or (a, b) == self._sections[-1]:
                return (a, b, lane_id), s
            s -= lane.length
        raise AssertionError("unreachable")

    def _create_vehicles(self) -> None:
        cfg, rng = self.config, self.np_random
        n_lanes = int(cfg["lanes_count"])
        lane_id = cfg["initial_lane_id"]
        lane_id = int(rng.integers(n_lanes)) if lane_id is None else int(lane_id)
        limit = float(cfg["speed_limit"])
        s_ego = float(cfg["ego_longitudinal"])
        index, s_local = self.lane_position(lane_id, s_ego)
        lane = self.road.network.get_lane(index)
        ego = self.action_type.vehicle_class(self.road, lane.position(s_local, 0.0),
                                             lane.heading_at(s_local), 0.8 * limit)
        self.controlled_vehicles = [ego]
        self.road.vehicles.append(ego)

        other_type = utils.class_from_path(cfg["other_vehicles_type"])
        density = max(float(cfg["vehicles_density"]), 1e-6)
        spread = float(cfg["traffic_spread"])
        gap = float(cfg["min_gap"]) / density ** 0.5  # same-lane spacing [m]
        placed: list[tuple[int, float]] = [(lane_id, s_ego)]
        for _ in range(int(cfg["vehicles_count"])):
            for _attempt in range(20):  # rejection sampling; a vehicle that finds no room is skipped
                k = int(rng.integers(n_lanes))
                s = float(rng.uniform(max(s_ego - 40.0, 0.0), s_ego + 40.0 + spread))
                if abs(s - s_ego) >= 20.0 and all(abs(s - s2) >= gap for k2, s2 in placed if k2 == k):
                    break
            else:
                continue
            placed.append((k, s))
            index, s_local = self.lane_position(k, s)
            v = other_type.make_on_lane(self.road, index, s_local, speed=float(rng.uniform(0.6, 0.85)) * limit)
            v.randomize_behavior()
            self.road.vehicles.append(v)


if "curved-road-v0" not in gym.registry:
    gym.register(id="curved-road-v0", entry_point="closed_loop.scenarios:CurvedRoadEnv")


# --------------------------------------------------------------------------------------------------
# Scenario configs
# --------------------------------------------------------------------------------------------------

#: intersection command -> destination node (highway-env: o1 = left, o2 = straight, o3 = right).
INTERSECTION_DESTINATIONS: dict[str, str] = {"turn_left": "o1", "go_straight": "o2", "turn_right": "o3"}
#: lane-change command -> change of lane id (ids grow to the driver's right).
LANE_CHANGE_OFFSET: dict[str, int] = {"follow_lane": 0, "change_lane_left": -1, "change_lane_right": +1}


def _check_tow_delay(after_s: float, what: str) -> float:
    """A towing delay [s] -> float; raises ValueError naming `what` unless finite and >= 0."""
    if not (after_s >= 0.0 and math.isfinite(after_s)):
        raise ValueError(f"{what} must be a finite number >= 0, got {after_s!r}")
    return float(after_s)


@dataclass(frozen=True)
class ScenarioConfig:
    """One scenario: a highway-env world, its configuration and its episode limits.

    ``config`` holds the env config overrides on top of the common ones built by
    :meth:`env_config`; ``traffic`` holds the base values of the density knobs that
    ``make_env(..., traffic=x)`` scales: for ``intersection`` ``spawn_rate_hz`` (expected spawn
    attempts per second, turned into highway-env's per-``env.step`` ``spawn_probability`` as
    ``1 - exp(-rate * x / policy_frequency)``; highway-env's own default, 0.6 per step at 1 Hz, is
    0.92 /s) and ``initial_vehicle_count``; for the other classes ``vehicles_count`` and
    ``vehicles_density``.
    """

    name: str
    scenario_class: str  # "intersection" | "multi_lane" | "curved_road"
    env_id: str
    commands: tuple[str, ...]
    max_steps: int  # policy steps (episode timeout)
    config: dict[str, Any] = field(default_factory=dict)
    traffic: dict[str, float] = field(default_factory=dict)
    idm_params: dict[str, float] = field(default_factory=lambda: dict(IDM_DEFAULTS))
    policy_frequency: int = 10  # [Hz]
    simulation_frequency: int = 20  # [Hz], a multiple of policy_frequency
    target_speed: float = 10.0  # the expert's cruise speed [m/s]
    acceleration_range: tuple[float, float] = (-5.0, 5.0)  # [m/s^2]
    steering_range: tuple[float, float] = (-math.pi / 4, math.pi / 4)  # [rad], front wheel
    end_on_success: bool = True  # lane changes / intersection: the episode ends when completed
    min_follow_distance: float = 60.0  # [m] that follow_lane must cover to count as completed
    # [s] a crashed car other than the ego is towed away (removed from the road) this long after
    # its crash; None keeps it for good, as highway-env does (TowCrashedTraffic)
    tow_crashed_after_s: float | None = 5.0

    def __post_init__(self) -> None:
        if self.scenario_class not in ("intersection", "multi_lane", "curved_road"):
            raise ValueError(f"scenario {self.name!r}: unknown scenario_class {self.scenario_class!r}")
        if self.simulation_frequency % self.policy_frequency:
            raise ValueError(f"scenario {self.name!r}: simulation_frequency {self.simulation_frequency} "
                             f"is not a multiple of policy_frequency {self.policy_frequency}")
        for c in self.commands:
            command_id(c)  # raises on an unknown name
        if self.tow_crashed_after_s is not None:
            _check_tow_delay(self.tow_crashed_after_s, f"scenario {self.name!r}: tow_crashed_after_s (or None)")

    @property
    def dt(self) -> float:
        """Seconds per policy step (per ``env.step``)."""
        return 1.0 / self.policy_frequency

    def supports(self, command: str | int) -> bool:
        return command_name(command) in self.commands

    def env_config(self, command: str | int, seed: int, traffic: float = 1.0) -> dict[str, Any]:
        """The full highway-env config for one episode (before ``reset(seed=seed)``)."""
        name = command_name(command)
        if name not in self.commands:
            raise ValueError(f"scenario {self.name!r} does not support command {name!r}; "
                             f"it supports {', '.join(self.commands)}")
        if not (traffic >= 0.0 and math.isfinite(traffic)):
            raise ValueError(f"traffic must be a finite number >= 0, got {traffic!r}")
        cfg: dict[str, Any] = {
            # unused by the pipeline (the camera renders the road itself); unnormalized because
            # highway-env normalizes through pandas, half the cost of an env.step
            "observation": {"type": "Kinematics", "vehicles_count": 5, "normalize": False, "clip": False},
            "action": {
                "type": "ContinuousAction",
                "acceleration_range": list(self.acceleration_range),
                "steering_range": list(self.steering_range),
                "longitudinal": True, "lateral": True, "dynamical": False, "clip": True,
            },
            "policy_frequency": self.policy_frequency,
            "simulation_frequency": self.simulation_frequency,
            "duration": self.max_steps / self.policy_frequency,
            "offscreen_rendering": True,
        }
        cfg.update(self.config)
        t = self.traffic
        if self.scenario_class == "intersection":
            rate = t["spawn_rate_hz"] * traffic  # Poisson rate of spawn attempts [1/s]
            cfg["spawn_probability"] = float(1.0 - math.exp(-rate / self.policy_frequency))
            cfg["initial_vehicle_count"] = int(round(t["initial_vehicle_count"] * traffic))
            cfg["destination"] = INTERSECTION_DESTINATIONS[name]
        else:
            cfg["vehicles_count"] = int(round(t["vehicles_count"] * traffic))
            cfg["vehicles_density"] = float(t["vehicles_density"] * traffic) if traffic > 0 else 1.0
            n_lanes = int(cfg["lanes_count"])
            offset = LANE_CHANGE_OFFSET[name]
            allowed = [k for k in range(n_lanes) if 0 <= k + offset < n_lanes]
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFF, command_id(name), 7])
            cfg["initial_lane_id"] = int(allowed[int(rng.integers(len(allowed)))])
        return cfg


#: highway-env's intersection default, p = 0.6 per env.step at 1 Hz, as a rate: 0.92 spawn attempts/s.
HIGHWAY_ENV_SPAWN_RATE = -math.log(1.0 - 0.6)

SCENARIOS: dict[str, ScenarioConfig] = {
    "intersection": ScenarioConfig(
        name="intersection",
        scenario_class="intersection",
        env_id="intersection-v0",
        commands=("turn_left", "turn_right", "go_straight"),
        max_steps=250,
        config={"other_vehicles_type": "closed_loop.scenarios.IntersectionIDMVehicle"},
        # half of highway-env's flow: at its full flow (traffic=2 here) the four approaches leave
        # an unprotected left turn gaps of a few seconds only, and it waits for tens of seconds
        traffic={"spawn_rate_hz": 0.5 * HIGHWAY_ENV_SPAWN_RATE, "initial_vehicle_count": 5},
        idm_params=dict(IDM_INTERSECTION),
        target_speed=9.0,
    ),
    "highway": ScenarioConfig(
        name="highway",
        scenario_class="multi_lane",
        env_id="highway-v0",
        commands=("follow_lane", "change_lane_left", "change_lane_right"),
        max_steps=100,
        config={"lanes_count": 4, "ego_spacing": 2.0},
        traffic={"vehicles_count": 30, "vehicles_density": 1.0},
        target_speed=24.0,
        min_follow_distance=120.0,
    ),
    "curved_road": ScenarioConfig(
        name="curved_road",
        scenario_class="curved_road",
        env_id="curved-road-v0",
        commands=("follow_lane",),
        max_steps=120,
        config={"lanes_count": 2, "speed_limit": 15.0},
        traffic={"vehicles_count": 8, "vehicles_density": 1.0},
        target_speed=14.0,
        min_follow_distance=80.0,
    ),
}

#: Scenarios that serve each command, in the order ``scenario_for_command`` rotates through by seed.
_COMMAND_SCENARIOS: dict[str, tuple[str, ...]] = {
    c: tuple(s.name for s in SCENARIOS.values() if c in s.commands) for c in COMMANDS
}


def get_scenario(scenario: str | ScenarioConfig) -> ScenarioConfig:
    """A registry name or a ScenarioConfig -> ScenarioConfig; raises ValueError on an unknown name."""
    if isinstance(scenario, ScenarioConfig):
        return scenario
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of: {', '.join(SCENARIOS)}")
    return SCENARIOS[scenario]


def scenario_for_command(command: str | int, seed: int | None = None) -> ScenarioConfig:
    """The scenario that serves ``command``. Where several do (``follow_lane``: highway and
    curved_road), ``seed`` picks one (``seed % n``; ``None`` -> the first). Raises ValueError naming
    an unknown command."""
    names = _COMMAND_SCENARIOS[command_name(command)]
    if not names:
        raise ValueError(f"no scenario serves command {command_name(command)!r}")
    return SCENARIOS[names[0 if seed is None else int(seed) % len(names)]]


class TowCrashedTraffic(gym.Wrapper):
    """Removes crashed traffic from the road ``after_s`` seconds after its crash (a tow truck).

    highway-env never removes a crashed car, and its intersection traffic yields late (a 2 Hz
    check with a straight-line prediction), so two cars of the traffic now and then crash in the
    middle of the junction and block it for the rest of the episode: every junction timeout of the
    expert on seeds 9900-9909 is one of those (docs/experiments/closed_loop.md, "Towing"). Until it is towed, a
    crashed car is an obstacle like any other. The ego (``controlled_vehicles``) is never removed.

    The clock is the env's own (``env.unwrapped.time`` [s]); the check runs after every ``step``.
    """

    def __init__(self, env: gym.Env, after_s: float):
        super().__init__(env)
        self.after_s = _check_tow_delay(after_s, "after_s")
        self._crashed_at: dict[int, float] = {}  # id(vehicle) -> env time of its first crashed step [s]
        self.towed = 0  # cars removed in this episode

    def reset(self, **kwargs):
        self._crashed_at, self.towed = {}, 0
        return self.env.reset(**kwargs)

    def step(self, action):
        out = self.env.step(action)
        self.tow()
        return out

    def tow(self) -> int:
        """Remove the crashed traffic whose time is up; returns how many cars were removed."""
        u = self.env.unwrapped
        now = float(u.time)
        keep, gone = [], 0
        for v in u.road.vehicles:
            if v.crashed and v not in u.controlled_vehicles:
                t0 = self._crashed_at.setdefault(id(v), now)
                if now - t0 >= self.after_s - 1e-9:
                    self._crashed_at.pop(id(v), None)
                    gone += 1
                    continue
            keep.append(v)
        if gone:
            u.road.vehicles = keep
            self.towed += gone
        return gone


def make_env(scenario: str | ScenarioConfig, command: str | int, seed: int, traffic: float = 1.0,
             render_mode: str | None = None) -> gym.Env:
    """Build and reset the world of one episode: ``gymnasium.make`` + ``reset(seed=seed)``.

    ``traffic`` scales the scenario's density knobs (0 = no other vehicles, 1 = the scenario's
    default). The same (scenario, command, seed, traffic) gives the same world. Returns the
    gymnasium env (use ``env.unwrapped`` for the road and vehicles); its ego is
    ``env.unwrapped.vehicle``, a plain kinematic ``Vehicle`` driven by normalized
    ``[a / 5, delta / (pi/4)]`` actions. Crashed traffic is towed away after the scenario's
    ``tow_crashed_after_s`` (:class:`TowCrashedTraffic`; None: never, highway-env's own behaviour).
    """
    sc = get_scenario(scenario)
    cfg = sc.env_config(command, seed, traffic)
    # The leak guard: every world starts from the same IDM class attributes.
    _set_class_attributes(IDMVehicle, IDM_DEFAULTS)
    _set_class_attributes(utils.class_from_path(cfg.get("other_vehicles_type",
                                                      "highway_env.vehicle.behavior.IDMVehicle")), sc.idm_params)
    with warnings.catch_warnings():  # "intersection-v0 is out of date": v2 is v0 + a buggy leader search
        warnings.filterwarnings("ignore", message=".*is out of date.*")
        env = gym.make(sc.env_id, config=cfg, render_mode=render_mode, disable_env_checker=True)
    env.reset(seed=int(seed))
    if traffic <= 0.0:  # intersection-v0 always spawns its "challenger"
        u = env.unwrapped
        u.road.vehicles = [v for v in u.road.vehicles if v in u.controlled_vehicles]
    if sc.tow_crashed_after_s is not None:
        env = TowCrashedTraffic(env, sc.tow_crashed_after_s)
    return env


# --------------------------------------------------------------------------------------------------
# Episode end: collision, command success, timeout
# --------------------------------------------------------------------------------------------------


def ego_lane_offset(env: gym.Env) -> tuple[float, float]:
    """(lateral offset [m], heading error [rad]) of the ego to the centre of its current lane."""
    ego = env.unwrapped.vehicle
    s, lat = ego.lane.local_coordinates(ego.position)
    return float(lat), float(ego.lane.local_angle(ego.heading, s))


@dataclass
class EpisodeStatus:
    crashed: bool
    success: bool
    timeout: bool

    @property
    def done(self) -> bool:
        return self.crashed or self.success or self.timeout


@dataclass
class EpisodeMonitor:
    """What ``command_completed`` needs: the state at the start plus the running history.

    Create it right after ``make_env`` (:meth:`start`), call :meth:`update` after every
    ``env.step`` and ask :meth:`status`. ``distance`` is the ego's path length [m] (sum of its
    centre displacements per step); ``left_lane`` is set once the ego's lane id differs from the
    start lane id (follow_lane).
    """

    scenario: ScenarioConfig
    command: str
    start_position: np.ndarray  # sim frame [m]
    start_heading: float  # sim frame [rad]
    start_lane_index: tuple
    target_lane_id: int | None = None  # multi-lane commands
    destination: str | None = None  # intersection commands
    steps: int = 0
    distance: float = 0.0
    left_lane: bool = False
    _last_position: np.ndarray | None = None

    @classmethod
    def start(cls, env: gym.Env, scenario: str | ScenarioConfig, command: str | int) -> EpisodeMonitor:
        sc, name = get_scenario(scenario), command_name(command)
        ego = env.unwrapped.vehicle
        lane_index = tuple(ego.lane_index)
        mon = cls(scenario=sc, command=name, start_position=ego.position.copy(),
                  start_heading=float(ego.heading), start_lane_index=lane_index)
        if name in LANE_CHANGE_OFFSET:
            mon.target_lane_id = int(lane_index[2]) + LANE_CHANGE_OFFSET[name]
        if name in INTERSECTION_DESTINATIONS:
            mon.destination = INTERSECTION_DESTINATIONS[name]
        mon._last_position = ego.position.copy()
        return mon

    def update(self, env: gym.Env) -> None:
        ego = env.unwrapped.vehicle
        self.steps += 1
        self.distance += float(np.linalg.norm(ego.position - self._last_position))
        self._last_position = ego.position.copy()
        if self.command == "follow_lane" and ego.lane_index[2] != self.start_lane_index[2]:
            self.left_lane = True

    def status(self, env: gym.Env) -> EpisodeStatus:
        ego = env.unwrapped.vehicle
        completed = command_completed(env, self.command, self)
        success = completed and (self.scenario.end_on_success or self.steps >= self.scenario.max_steps)
        if self.command == "follow_lane":  # only known at the end
            success = completed and self.steps >= self.scenario.max_steps
        return EpisodeStatus(crashed=bool(ego.crashed), success=bool(success and not ego.crashed),
                             timeout=self.steps >= self.scenario.max_steps and not success)


def command_completed(env: gym.Env, command: str | int, start_info: EpisodeMonitor,
                      exit_distance: float = 20.0, lateral_tol: float = 0.5,
                      heading_tol: float = 0.06) -> bool:
    """Has the ego completed ``command`` (so far)?

    - intersection: the ego is on the exit lane of the command's destination
      (``il<k> -> o<k>``), at least ``exit_distance`` m along it;
    - change_lane_*: its lane id is the target lane id and it is within ``lateral_tol`` m of the
      lane centre and ``heading_tol`` rad of the lane heading;
    - follow_lane: it never left its start lane id and has covered
      ``scenario.min_follow_distance`` m.
    A crashed ego never counts as completed.
    """
    name = command_name(command)
    ego = env.unwrapped.vehicle
    if ego.crashed:
        return False
    if name in INTERSECTION_DESTINATIONS:
        k = INTERSECTION_DESTINATIONS[name][1:]
        a, b, _ = ego.lane_index
        return (a, b) == (f"il{k}", f"o{k}") and ego.lane.local_coordinates(ego.position)[0] >= exit_distance
    if name == "follow_lane":
        return (not start_info.left_lane and ego.lane_index[2] == start_info.start_lane_index[2]
                and start_info.distance >= start_info.scenario.min_follow_distance)
    lat, ang = ego_lane_offset(env)
    return (ego.lane_index[2] == start_info.target_lane_id and abs(lat) <= lateral_tol
            and abs(ang) <= heading_tol)


def with_overrides(scenario: str | ScenarioConfig, **changes: Any) -> ScenarioConfig:
    """A copy of a scenario with some fields changed (``dataclasses.replace``)."""
    return replace(get_scenario(scenario), **changes)
