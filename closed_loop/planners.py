"""The closed loop's planners behind one interface.

    planner = make_planner("oracle")            # contourdiff | oracle | lane | expert
    planner.reset(env, command, seed)           # once per episode, right after make_env
    action, info = planner.act(env, frame)      # once per policy step; frame: CameraFrame or None

`action` is highway-env's normalized ContinuousAction (2,) in [-1, 1] (acceleration, steering with
highway-env's sign: positive steers to the driver's right). `info` (a dict) holds:

- ``status``: the planner's own status of this step (a Plan's status, the expert's decision,
  "blocked" for an oracle corridor cut at the ego, or "fallback");
- ``fallback`` (bool) and ``fallback_reason``: the step's action is the safe braking action
  because the planner failed: an exception (``exception:<Type>: <message>``), a failed plan
  (``plan:<status>``: the MPC failed or no corridor fitted the command), a missed deadline
  (``deadline``: the plan took longer than ``deadline_ms``), an injected solver failure
  (``solver_failure``), a missing frame (``no_frame``) or a non-finite action;
- ``latency_ms`` (wall clock of the whole step, perception included) and ``cpu_ms`` (process CPU);
- ``corridor_image`` (50, 2) normalized image coordinates or None, ``corridor_ground`` (M, 2) ego
  frame m or None: the chosen corridor; ``candidates_image`` / ``candidates_ground``: lists of every
  candidate's contour / ground polygon (None where unusable), ``candidates_selected`` its index;
- ``planned_states`` (T+1, 4) x, y m, yaw rad, v m/s in the ego frame at planning time, or None;
- ``timings``: ms per stage where the planner reports them.

Robustness: `act` never raises. Every failure gives the fallback: brake at ``fallback_decel``
(down to a standstill, never reversing) while steering along the geometric path of the last valid
plan (the steering of the planned state nearest to the car; the kinematic bicycle's path curvature
does not depend on the speed), or holding the last valid steering when there is none.

Frames: ISO ego frame for everything geometric (closed_loop.frames converts from the sim).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np

from closed_loop.frames import vehicle_world_pose
from closed_loop.oracle import CorridorOracle, OracleConfig
from closed_loop.scenarios import get_scenario
from corridor_planner.yield_stop import YieldHistory
from perception.commands import command_name
from perception.geometry import world_to_ego, wrap_angle

__all__ = ["PLANNERS", "Planner", "ExpertPlanner", "OraclePlanner", "LanePlanner", "ContourDiffPlanner",
           "make_planner", "YIELD_SOURCE_CHOICES", "context_of", "CheckpointMissing", "to_normalized_action"]

PLANNERS = ("contourdiff", "oracle", "lane", "expert")


class CheckpointMissing(FileNotFoundError):
    """The ContourDiff checkpoint folder does not exist or is incomplete."""


def context_of(scenario) -> str:
    """The manoeuvre family the planner's mode selector works in (known from the map)."""
    return "intersection" if get_scenario(scenario).scenario_class == "intersection" else "multi_lane"


def to_normalized_action(a: float, delta_iso: float, acceleration_range=(-5.0, 5.0),
                         steering_range=(-math.pi / 4, math.pi / 4)) -> np.ndarray:
    """ISO (a m/s^2, delta rad, left +) -> highway-env's normalized action (steering sign flipped)."""
    from corridor_planner.mpc import to_highway_env_action

    return np.asarray(to_highway_env_action(a, delta_iso, acceleration_range, steering_range), dtype=np.float64)


def _empty_info() -> dict:
    return {"status": "", "fallback": False, "fallback_reason": "", "latency_ms": float("nan"),
            "cpu_ms": float("nan"), "corridor_image": None, "corridor_ground": None,
            "candidates_image": [], "candidates_ground": [], "candidates_selected": -1,
            "planned_states": None, "timings": {}}


@dataclass
class _ValidPlan:
    pose_world: np.ndarray  # (3,) ego pose when the plan was made
    states: np.ndarray | None  # (T+1, 4) ego frame at that pose
    controls: np.ndarray | None  # (T, 2) ISO a, delta
    steering_iso: float  # the steering applied with it


class Planner:
    """Base class: fallback, latency, deadline and injected failures. Subclasses implement `_reset`
    and `_act(env, frame) -> (action (2,), info)`; `_act` may raise."""

    name = "base"
    needs_frame = False  # does it read the camera image?

    def __init__(self, fallback_decel: float = 4.0, deadline_ms: float | None = None,
                 force_failure: Callable[[], bool] | None = None):
        self.fallback_decel = float(fallback_decel)
        self.deadline_ms = deadline_ms
        self.force_failure = force_failure
        self.env = None
        self.command = ""
        self.scenario = None
        self.seed = 0
        self.step_index = 0
        self._valid: _ValidPlan | None = None
        self._prev_pose: np.ndarray | None = None

    # ---- lifecycle ---------------------------------------------------------------------------
    def reset(self, env, command: str | int, seed: int = 0, scenario=None) -> None:
        from closed_loop.expert import scenario_of_env

        self.env = env
        self.command = command_name(command)
        self.scenario = get_scenario(scenario) if scenario is not None else scenario_of_env(env)
        self.seed = int(seed)
        self.step_index = 0
        self._valid = None
        self._prev_pose = None
        self._reset(env)

    def _reset(self, env) -> None:  # pragma: no cover - trivial
        pass

    def describe(self) -> dict:
        """The planner's settings for the records (JSON-serialisable)."""
        return {"name": self.name, "fallback_decel": self.fallback_decel}

    def _act(self, env, frame) -> tuple[np.ndarray, dict]:
        raise NotImplementedError

    # ---- helpers for subclasses ------------------------------------------------------------
    def ego_motion(self, env) -> tuple[float, float, float] | None:
        """The ego's pose (dx, dy, dyaw) in the ego frame of the previous step (odometry)."""
        pose = vehicle_world_pose(env.unwrapped.vehicle)
        if self._prev_pose is None:
            return None
        d = world_to_ego(pose[None, :2], self._prev_pose)[0]
        return float(d[0]), float(d[1]), float(wrap_angle(pose[2] - self._prev_pose[2]))

    def ranges(self, env):
        at = env.unwrapped.action_type
        return tuple(at.acceleration_range), tuple(at.steering_range)

    # ---- the fallback ----------------------------------------------------------------------
    def fallback_action(self, env) -> np.ndarray:
        """Safe braking (see the module docstring)."""
        ego = env.unwrapped.vehicle
        acc_rng, steer_rng = self.ranges(env)
        dt = self.scenario.dt if self.scenario is not None else 0.1
        v = max(float(ego.speed), 0.0)
        a = -min(self.fallback_decel, v / dt)
        delta = 0.0
        vp = self._valid
        if vp is not None:
            delta = vp.steering_iso
            if vp.states is not None and vp.controls is not None and len(vp.controls):
                here = world_to_ego(vehicle_world_pose(ego)[None, :2], vp.pose_world)[0]
                k = int(np.argmin(np.linalg.norm(vp.states[:-1, :2] - here, axis=1)))
                delta = float(vp.controls[min(k, len(vp.controls) - 1), 1])
        return to_normalized_action(a, delta, acc_rng, steer_rng)

    # ---- one step --------------------------------------------------------------------------
    def act(self, env, frame=None) -> tuple[np.ndarray, dict]:
        """Never raises (see the module docstring)."""
        t0, c0 = time.perf_counter(), time.process_time()
        reason = ""
        info = _empty_info()
        action = None
        try:
            action, sub = self._act(env, frame)
            info.update(sub)
            action = np.asarray(action, dtype=np.float64).reshape(2)
            if not np.isfinite(action).all():
                reason = "nonfinite_action"
            elif info.get("fallback_reason"):
                reason = info["fallback_reason"]
        except Exception as e:  # noqa: BLE001 - the episode must go on
            msg = str(e).replace("\n", " ")
            reason = f"exception:{type(e).__name__}: {msg}"[:300]
        info["latency_ms"] = (time.perf_counter() - t0) * 1e3
        info["cpu_ms"] = (time.process_time() - c0) * 1e3
        if not reason and self.force_failure is not None and self.force_failure():
            reason = "solver_failure"
        if not reason and self.deadline_ms is not None and info["latency_ms"] > self.deadline_ms:
            reason = "deadline"
        try:
            if reason:
                info["fallback"], info["fallback_reason"] = True, reason
                if not info.get("status"):
                    info["status"] = "fallback"
                action = self.fallback_action(env)
            else:
                info["fallback"], info["fallback_reason"] = False, ""
                acc_rng, steer_rng = self.ranges(env)
                steer_iso = -float(np.clip(action[1], -1, 1)) * steer_rng[1]
                states = info.get("planned_states")
                ctrls = info.pop("_controls", None)
                self._valid = _ValidPlan(vehicle_world_pose(env.unwrapped.vehicle),
                                         None if states is None else np.asarray(states),
                                         None if ctrls is None else np.asarray(ctrls), steer_iso)
            info.pop("_controls", None)
        except Exception as e:  # noqa: BLE001 - last resort: full brake, straight
            info["fallback"] = True
            info["fallback_reason"] = info.get("fallback_reason") or f"exception:{type(e).__name__}"
            action = np.array([-1.0 if env.unwrapped.vehicle.speed > 0.1 else 0.0, 0.0])
        self._prev_pose = vehicle_world_pose(env.unwrapped.vehicle)
        self.step_index += 1
        return np.asarray(action, dtype=np.float64), info


# ----------------------------------------------------------------------------------------------
class ExpertPlanner(Planner):
    """The data-collection expert (closed_loop.expert.Expert): privileged, rule-based."""

    name = "expert"

    def _reset(self, env) -> None:
        from closed_loop.expert import Expert

        self.expert = Expert(env, self.command, self.scenario)

    def _act(self, env, frame):
        a = self.expert.act()
        return a, {"status": self.expert.state}


def _plan_info(plan) -> dict:
    """The info fields of a corridor_planner Plan."""
    cands_img, cands_gnd = [], []
    for c in plan.candidates:
        cands_img.append(None if c.contour is None else np.asarray(c.contour, dtype=np.float32))
        cands_gnd.append(None if c.polygon is None else np.asarray(c.polygon))
    ci = np.asarray(plan.corridor_image)
    return {"status": plan.status, "corridor_image": ci if np.isfinite(ci).all() else None,
            "corridor_ground": np.asarray(plan.corridor_ground) if len(plan.corridor_ground) else None,
            "candidates_image": cands_img, "candidates_ground": cands_gnd,
            "candidates_selected": int(plan.selected), "planned_states": np.asarray(plan.states),
            "_controls": np.asarray(plan.controls), "timings": dict(plan.timings),
            "fallback_reason": "" if plan.ok else f"plan:{plan.status}"}


class _MPCPlanner(Planner):
    """Shared by the MPC planners: a CorridorPlanner per episode and the cruise target speed."""

    def __init__(self, planner_config=None, target_speed: float | None = None, **kw):
        super().__init__(**kw)
        from corridor_planner import PlannerConfig

        self.planner_config = planner_config or PlannerConfig()
        self.target_speed_override = target_speed
        self.cp = None

    def _make_cp(self, rig=None, corridor_source=None):
        from corridor_planner import CorridorPlanner

        return CorridorPlanner(rig, self.planner_config, corridor_source)

    def target_speed(self, env) -> float:
        if self.target_speed_override is not None:
            return float(self.target_speed_override)
        return float(self.scenario.target_speed)


class OraclePlanner(_MPCPlanner):
    """The MPC on ground-truth corridors (closed_loop.oracle), planned with `plan_from_polygons`.
    A corridor cut within `min_corridor_m` of the ego's front is not planned on: the car stops
    before it (status "blocked"; this is driving, not a fallback)."""

    name = "oracle"

    def __init__(self, oracle_config: OracleConfig | None = None, min_corridor_m: float = 7.0,
                 stop_margin_m: float = 0.5, **kw):
        super().__init__(**kw)
        self.oracle_config = oracle_config or OracleConfig()
        self.min_corridor_m = float(min_corridor_m)
        self.stop_margin_m = float(stop_margin_m)

    def _reset(self, env) -> None:
        self.oracle = CorridorOracle(env, self.command, self.scenario, self.oracle_config)
        self.cp = self._make_cp()

    def describe(self) -> dict:
        return {**super().describe(), "oracle": self.oracle_config.to_dict(), "min_corridor_m": self.min_corridor_m,
                "mpc": {"dt": self.planner_config.mpc.dt, "horizon": self.planner_config.mpc.horizon}}

    def _act(self, env, frame):
        ego = env.unwrapped.vehicle
        t0 = time.perf_counter()
        cor = self.oracle.corridor(env)
        oracle_ms = (time.perf_counter() - t0) * 1e3
        motion = self.ego_motion(env)
        half_l = float(ego.LENGTH) / 2
        if cor.length_ahead - half_l < self.min_corridor_m or len(cor.polygon) < 3:
            # stop before the end of the corridor
            acc_rng, steer_rng = self.ranges(env)
            d = max(cor.length_ahead - half_l - self.stop_margin_m, 0.0)
            v = max(float(ego.speed), 0.0)
            a = -min(5.0, v / self.scenario.dt) if d < 0.3 else -min(5.0, v * v / (2 * d), v / self.scenario.dt)
            self.cp.reset()
            return to_normalized_action(a, 0.0, acc_rng, steer_rng), {
                "status": "blocked", "corridor_ground": cor.polygon if len(cor.polygon) >= 3 else None,
                "timings": {"oracle": oracle_ms}}
        target = self.target_speed(env)
        if self.oracle.speed_hint is not None:
            target = min(target, self.oracle.speed_hint)
        plan = self.cp.plan_from_polygons([cor.polygon], self.command, speed=float(ego.speed),
                                          target_speed=target, elapsed_s=self.scenario.dt,
                                          ego_motion=motion, context=context_of(self.scenario))
        acc_rng, steer_rng = self.ranges(env)
        info = _plan_info(plan)
        info["timings"]["oracle"] = oracle_ms
        info["oracle_kind"], info["oracle_cut"] = cor.kind, cor.cut_kind
        return np.asarray(plan.highway_env_action(acc_rng, steer_rng), dtype=np.float64), info


class LanePlanner(OraclePlanner):
    """The MPC on the current lane's centre corridor (along the route at an intersection): no
    perception, no obstacles, no lane changes."""

    name = "lane"

    def __init__(self, oracle_config: OracleConfig | None = None, **kw):
        oc = replace(oracle_config or OracleConfig(), cut=False, lane_change=False, predict_s=0.0)
        super().__init__(oracle_config=oc, **kw)


def check_checkpoint(folder: str | Path | None) -> Path:
    """The checkpoint folder to load (the shipped default when None); raises CheckpointMissing with
    what to do when it is absent or incomplete."""
    from perception.policy import DEFAULT_CHECKPOINT

    path = Path(folder) if folder is not None else DEFAULT_CHECKPOINT
    missing = [n for n in ("config.json", "model.safetensors") if not (path / n).is_file()]
    if missing:
        raise CheckpointMissing(
            f"ContourDiff checkpoint not found: {path} lacks {', '.join(missing)}. Pass --checkpoint DIR "
            f"(a folder with config.json and model.safetensors, e.g. runs/<name>/checkpoint written by "
            f"python -m perception.train), or use --planner oracle|lane|expert.")
    return path


class ContourDiffPlanner(_MPCPlanner):
    """Ours: the learned ContourDiff model samples K corridors from the front image and the
    command; CorridorPlanner.plan back-projects them, selects the command's mode and runs the MPC.
    The model is loaded once (at construction) and shared across episodes.

    yield_source: where a stop line at the junction comes from (CorridorPlanner.plan's
    `stop_line_m`). None: the checkpoint's yield head (perception.yield_head; corridor_planner.
    yield_stop) when it has one and `PlannerConfig.yield_stop.enabled`, else nowhere (the corridors
    and their obstacle stop lines alone). "expert":
    the data-collection expert, stepped alongside, says when it would yield and where it would
    stop (`Expert.stop_m`). "oracle": the oracle's gap check (closed_loop.oracle: other vehicles'
    predicted sweeps against the route, yielded to at the stop line), its predicted cut only; the
    image's own obstacles stay the obstacle stop line's. "oracle_any": the same gap check with the
    other vehicles swept along every route their lanes allow (OracleConfig.others_routes="any"):
    no image shows where a car will turn. "oracle_priority": every route except those on which the
    other car gives way to the ego (OracleConfig.others_routes="priority"). All four are
    privileged: upper bounds of what a learned yield decision could give, not deployable planners."""

    name = "contourdiff"
    needs_frame = True
    # the oracle's gap checks as yield sources: OracleConfig.others_routes of each
    ORACLE_YIELD_SOURCES = {"oracle": "own", "oracle_any": "any", "oracle_priority": "priority"}
    YIELD_SOURCES = (None, "expert", *ORACLE_YIELD_SOURCES)

    def __init__(self, checkpoint: str | Path | None = None, k: int | None = None, sampler: str | None = None,
                 steps: int | None = None, templates=None, policy=None, yield_source: str | None = None,
                 fast_inference: bool | None = None, **kw):
        """fast_inference: the policy's SamplingConfig.fast_inference (None: the checkpoint's / the
        given policy's own)."""
        super().__init__(**kw)
        if yield_source not in self.YIELD_SOURCES:
            raise ValueError(f"yield_source must be one of {self.YIELD_SOURCES}, got {yield_source!r}")
        self.yield_source = yield_source
        self.expert = None
        if policy is None:
            from perception.policy import ContourDiffPolicy

            self.checkpoint = check_checkpoint(checkpoint)
            policy = ContourDiffPolicy.from_checkpoint(self.checkpoint)
        else:
            self.checkpoint = Path(checkpoint) if checkpoint is not None else None
        if fast_inference is not None:
            policy.sampling = replace(policy.sampling, fast_inference=bool(fast_inference))
        self.policy = policy
        self.k, self.sampler, self.steps, self.templates = k, sampler, steps, templates
        from perception.camera import default_rig

        self.rig = policy.rig if policy.rig is not None else default_rig()
        self.last_contours = None

    def _source(self, image: np.ndarray, command: str):
        """The K contours (K, 50, 2) of this frame and, when the checkpoint has an obstacle head and
        the planner's obstacle stop line is on, the image's predicted obstacle mask (H, W) bool."""
        seed = (self.seed * 100003 + self.step_index) & 0x7FFFFFFF
        pc = self.planner_config
        want = pc.obstacle_stop.enabled and self.policy.has_obstacle_head
        want_y = (self.yield_source is None and pc.yield_stop.enabled and self.policy.has_yield_head
                  and context_of(self.scenario) in pc.yield_stop.contexts)
        speed = float(self.env.unwrapped.vehicle.speed)
        lag = self.policy.yield_history_lag_s if want_y else None
        now = self.step_index * self.scenario.dt
        prev = None if lag is None else self.yield_history.earlier(now, lag)
        r = self.policy.predict(image, command, k=self.k, sampler=self.sampler, steps=self.steps,
                                templates=self.templates, seed=seed, return_obstacles=want,
                                yield_speed=speed if want_y else None,
                                yield_history=prev)
        r = r if isinstance(r, tuple) else (r,)
        self.last_contours = r[0][0]
        if not (want or want_y):
            return r[0][0]
        mask = r[1][0] > self.cp.obstacle_threshold(self.policy) if want else None
        yld = None
        if want_y:
            p, st, f8 = r[-1]
            # the third field: the standing yield head decided (its own resume threshold)
            yld = (float(p[0]), float(st[0]), self.policy.standing_head_decides(speed))
            if lag is not None:
                self.yield_history.push(now, f8, lag)
        return r[0][0], mask, yld

    def _reset(self, env) -> None:
        self.cp = self._make_cp(self.rig, self._source)
        self.yield_history = YieldHistory()  # a yield head with an earlier image: the features of earlier steps
        self.expert = self.yield_oracle = None
        if self.yield_source == "expert":
            from closed_loop.expert import Expert

            self.expert = Expert(env, self.command, self.scenario)
        elif self.yield_source in self.ORACLE_YIELD_SOURCES and self.scenario.scenario_class == "intersection":
            routes = self.ORACLE_YIELD_SOURCES[self.yield_source]
            self.yield_oracle = CorridorOracle(env, self.command, self.scenario, OracleConfig(others_routes=routes))

    def _stop_line(self, env) -> float | None:
        """The junction stop line for this step (front-bumper arc length, m), or None."""
        if self.yield_oracle is not None:
            cor = self.yield_oracle.corridor(env)
            return float(cor.length_ahead) if cor.cut_kind == "predicted" else None
        if self.expert is None:
            return None
        self.expert.act()  # once per env.step: its route progress and commitment follow the episode
        if self.expert.stop_m is None:
            return None
        return float(self.expert.stop_m) + float(self.expert.ego.LENGTH) / 2

    def describe(self) -> dict:
        samp = self.policy.sampling
        return {**super().describe(), "checkpoint": None if self.checkpoint is None else str(self.checkpoint),
                "yield_source": self.yield_source,
                "k": self.k or samp.k, "sampler": self.sampler or samp.sampler, "steps": self.steps or samp.steps,
                "templates": self.templates, "mpc": {"dt": self.planner_config.mpc.dt,
                                                     "horizon": self.planner_config.mpc.horizon}}

    def _act(self, env, frame):
        if frame is None or getattr(frame, "image", None) is None:
            raise RuntimeError("no_frame")
        ego = env.unwrapped.vehicle
        stop = self._stop_line(env)
        plan = self.cp.plan(frame.image, self.command, speed=float(ego.speed), target_speed=self.target_speed(env),
                            elapsed_s=self.scenario.dt, ego_motion=self.ego_motion(env),
                            context=context_of(self.scenario), stop_line_m=stop)
        acc_rng, steer_rng = self.ranges(env)
        info = _plan_info(plan)
        info["stop_line_m"] = stop
        return np.asarray(plan.highway_env_action(acc_rng, steer_rng), dtype=np.float64), info

    def act(self, env, frame=None):
        action, info = super().act(env, frame)
        if info.get("fallback_reason", "").startswith("exception:RuntimeError: no_frame"):
            info["fallback_reason"] = "no_frame"
        return action, info


# the command line's --yield-source values (run, benchmark; "none": the checkpoint's yield heads)
YIELD_SOURCE_CHOICES = ("none", *(s for s in ContourDiffPlanner.YIELD_SOURCES if s is not None))


def make_planner(name: str, checkpoint: str | Path | None = None, **kw) -> Planner:
    """A planner by name (PLANNERS). kw: fallback_decel, deadline_ms, force_failure, and the
    planner's own options."""
    if name == "expert":
        return ExpertPlanner(**kw)
    if name == "oracle":
        return OraclePlanner(**kw)
    if name == "lane":
        return LanePlanner(**kw)
    if name == "contourdiff":
        return ContourDiffPlanner(checkpoint=checkpoint, **kw)
    raise ValueError(f"unknown planner {name!r}; expected one of: {', '.join(PLANNERS)}")
