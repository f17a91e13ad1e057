"""The corridor planner: image + command -> candidate corridors -> one corridor -> MPC -> Plan.

Frames and units (DESIGN.md): the ego frame (ISO 8855: x forward, y left, yaw CCW positive, origin
at the vehicle centre on the ground), metres, seconds, radians; contours in normalized coordinates
of the stitched rig image. The ego's state at planning time is (0, 0, 0, speed).

Candidate sources:
- `plan(image, command, speed=...)` samples K contours with the learned model: by default the
  shipped ContourDiff checkpoint (perception/checkpoints/contourdiff/, or `checkpoint=` a folder),
  loaded lazily on the first call and once per planner object (a clear FileNotFoundError when it
  is missing). K = PlannerConfig.k samples: `k - template_samples` with the command's token,
  `template_samples` unconditioned from the command's noise template (ContourDiffPolicy.predict).
  `corridor_source(image, command) -> (K, 50, 2)` given at construction replaces the model (or
  -> (contours, obstacle_mask (H, W) bool or None) to give the obstacle stop line a mask too, or
  -> (contours, obstacle_mask, (yield probability, stop m) or None) a yield decision as well);
- `plan_from_contours(contours, command, speed=...)`: contours from anywhere (labels, tests);
- `plan_from_polygons(polygons, command, speed=...)`: ground polygons (ego frame) directly.

Obstacle stop line (`corridor_planner.obstacle_stop`): when the checkpoint has an obstacle head
(perception.obstacles), `plan()` also gets the image's predicted obstacle mask from the same image
features, and every candidate corridor ends before the first footprint along its centre line that
the mask covers (`PlannerConfig.obstacle_stop`; `plan_from_contours(..., obstacle_mask=)` takes a
mask from anywhere). `Candidate.features["obstacle_stop_m"]` and `Plan.info["obstacle_stop_m"]`
(the chosen one's) say where; timings["obstacles"] what it cost.

Yield stop line (`corridor_planner.yield_stop`): when the checkpoint has a yield head
(perception.yield_head), `plan()` in the intersection context also gets its decision from the same
image features, the ego's speed and the command: above its threshold the chosen corridor ends at
the head's stop line, unless the car can no longer stop there (committed; `PlannerConfig.
yield_stop`). `Plan.info["yield"]` says what it decided ({prob, stop_m, decision}), `Plan.info[
"external_stop_m"]` the stop line applied (also a caller's `stop_line_m`). A head that also
compares the image with an earlier one (`history_lag_s`) gets the features of the call that long
before (`yield_history`, a YieldHistory on the calls' `elapsed_s`; cleared by reset()).

Departure (`corridor_planner.departure`): after the yield gate resumes a waiting car (go_straight,
turn_right), the chosen corridor is extended straight ahead until the car first reaches 3 m/s (a
standing car's samples are the waiting expert's, a few metres long), and on go_straight the
chosen sample's own length replaces the consensus cap and stop memory up to 8 m/s or 30 m; the
obstacle mask's and the external stop lines still bind (`PlannerConfig.departure`,
`Plan.info["departure_m"]`). A kept corridor (no candidate fits) also ends at the current obstacle
mask's stop line.

Two options, off by default (measured worse in closed loop; docs/experiments/closed_loop.md): `PlannerConfig.
ground_memory` (corridor_planner.ground_memory: the blind-zone fill leaves out ground an earlier
frame saw outside every corridor; `Plan.info["blind_zone"]`) and `PlannerConfig.obstacle_tracks`
(corridor_planner.obstacle_tracks: the mask's blobs tracked across calls; in its contexts the
chosen corridor stops before the predicted path of moving ones; `Plan.info["crossing_stop_m"]`,
`Plan.info["moving_obstacles"]`). Both need odometry (`ego_motion`, or the previous plan followed).

A planner object keeps what must last across frames: the loaded model, the mode selector's
hysteresis and kept corridor, the MPC's warm start, the last applied control and the progress of a
lane change or a turn (`PlannerConfig.lane_change_done_m`: a change_lane_* command is one lane
change, then the planner keeps the new lane; `PlannerConfig.turn_done_deg`: a turn_* command is one
turn, then the planner goes straight on; `Plan.info["command_planned"]` says which command was
planned (and sampled) for, `["lane_change_lateral_m"]` / `["turn_yaw_deg"]` how far it has got).
Nothing here raises on a bad corridor or a failed solve: the Plan's status says what happened (a
braking trajectory when needed). Bad *inputs* (image shape/dtype, NaN speed, unknown command)
raise ValueError.
"""
from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from corridor_planner.backproject import (BackprojectConfig, GroundPolygon, backproject_contour,
                                          polygon_exterior, project_polygon_to_contour)
from corridor_planner.corridor import Corridor, CorridorConfig, build_corridor
from corridor_planner.departure import Departure, DepartureConfig, extend_corridor
from corridor_planner.ground_memory import GroundMemory, GroundMemoryConfig
from corridor_planner.modes import (CandidateView, Manoeuvre, ManoeuvreConfig, ModeSelector,
                                    SelectorConfig, capped, classify_manoeuvre)
from corridor_planner.mpc import MPC, MPCConfig, MPCResult, footprint_violation, to_highway_env_action
from corridor_planner.obstacle_stop import ObstacleStopConfig, obstacle_stop_lengths
from corridor_planner.obstacle_tracks import (ObstacleTrackConfig, ObstacleTracker, crossing_stop_lengths,
                                              detect_obstacles)
from corridor_planner.yield_stop import YieldGate, YieldHistory, YieldStopConfig
from perception.camera import CameraRig, default_rig
from perception.commands import COMMANDS, command_id, command_value_pairs
from perception.contour import N_POINTS

CorridorSource = Callable[[np.ndarray, str], np.ndarray]


# the commands that are one turn at a junction (PlannerConfig.turn_done_deg)
TURN_COMMANDS = ("turn_left", "turn_right")


@dataclass(frozen=True)
class PlannerConfig:
    """All settings of the planner; every part has working defaults."""

    backproject: BackprojectConfig = field(default_factory=BackprojectConfig)
    corridor: CorridorConfig = field(default_factory=CorridorConfig)
    manoeuvre: ManoeuvreConfig = field(default_factory=ManoeuvreConfig)
    selector: SelectorConfig = field(default_factory=SelectorConfig)
    # the MPC; at junctions (inside_margin_contexts) it keeps 0.25 m off the inside edge of
    # right-hand curves (MPCConfig.inside_margin_m; see approach_speed_caps)
    mpc: MPCConfig = field(default_factory=lambda: MPCConfig(inside_margin_m=0.25, inside_margin_sides="right"))
    obstacle_stop: ObstacleStopConfig = field(default_factory=ObstacleStopConfig)
    # at a junction the car waits where the model's yield head says (corridor_planner.yield_stop)
    yield_stop: YieldStopConfig = field(default_factory=YieldStopConfig)
    # a car that resumed after waiting at the line gets a corridor long enough to clear the
    # crossing (corridor_planner.departure)
    departure: DepartureConfig = field(default_factory=DepartureConfig)
    # the blind-zone fill leaves out ground an earlier frame saw outside every corridor
    # (corridor_planner.ground_memory; needs odometry: ego_motion, or the previous plan followed)
    ground_memory: GroundMemoryConfig = field(default_factory=GroundMemoryConfig)
    # moving obstacles followed across calls in the obstacle mask; in their contexts a corridor
    # stops before the path of any of them (corridor_planner.obstacle_tracks; needs odometry)
    obstacle_tracks: ObstacleTrackConfig = field(default_factory=ObstacleTrackConfig)
    backend: str = "osqp"  # "osqp" (default) or "casadi" (reference)
    # contexts in which a braking fallback is held: its shift stays the next solve's linearisation
    # point (MPC.solve(rewarm_after_brake=False)), so the car keeps braking until a plan of the
    # optimiser's own takes over, instead of restarting from the centre line. At junctions a brake
    # is mostly crossing traffic that the samples show in some frames only: held, 5 collisions in
    # 45 junction episodes against 8 restarted (seeds 9000-9009 and 9100-9104)
    hold_brake_contexts: tuple[str, ...] = ("intersection",)
    # image-space width tolerance of the corridor repair: sections narrower than the car by at most
    # repair_px pixels' worth at their range (+ corridor.repair_max_deficit_m) are widened to the
    # car; sets corridor.repair_deficit_per_m = repair_px / f (f: the rig's focal length, px). 0: off
    repair_px: float = 0.0
    frame_dt_s: float = 0.1  # assumed time between calls when `elapsed_s` is not given
    # a change_lane_* command is carried out once the ego has moved this far (m) towards the
    # command's side since the call the command began with (odometry: ego_motion, or the previous
    # plan followed; measured across the ego frame of that first call, so it assumes a straight
    # road over the manoeuvre). From then on the planner keeps the lane it is in: it plans (and
    # samples) for follow_lane until the command changes. None: a lane-change command holds for
    # ever, and a persistent one goes on across lane after lane
    lane_change_done_m: float | None = 3.5
    # a turn_left / turn_right command is carried out once the ego has yawed this far (degrees)
    # towards the command's side since the call the command began with (odometry, as above); from
    # then on the planner plans (and samples) for go_straight until the command changes, so that a
    # finished turn is not followed by a second one off the road (the selector prefers corridors
    # whose primary manoeuvre is the command, and the turn tokens' samples on the exit road bend on
    # into the grass: the training episodes end 20 m into it). The rest of the bend still
    # qualifies for go_straight (a heading change under manoeuvre.turn_deg); a second turn does
    # not. The junction's turns are 90 degrees (80, 85, 87 and off measured on seeds 9000-9019:
    # docs/experiments/closed_loop.md, session 20). None: off
    turn_done_deg: float | None = 80.0
    min_target_speed_mps: float = 3.0  # target_speed=None holds max(speed, this)
    # ((command, m/s), ...): in the "intersection" context the target speed is capped at this
    # while the command is carried out (a finished turn is planned for go_straight, uncapped).
    # A slower approach keeps the car able to stop at the yield line for longer: the yield head
    # misses cars coming from the left on right turns until they are near, and a fast ego is
    # committed by then. Together with mpc.inside_margin_m on right-hand curves (a slow car
    # otherwise follows the corridors' cut corner over the kerb): right turns on seeds
    # 9000-9019 3 / 1 / 17 / 0 -> 0 / 2 / 18 / 2 (collisions / off-road / successes / timeouts),
    # on fresh 9995-10014 3 / 4 / 17 / 0 -> 0 / 1 / 20 / 0 (docs/experiments/closed_loop.md, session 21)
    approach_speed_caps: tuple = (("turn_right", 4.0),)
    # contexts in which the MPC applies mpc.inside_margin_m (elsewhere its solves ignore it): on a
    # tight synthetic right turn 3 m wide with no context it stopped the car in the turn
    inside_margin_contexts: tuple[str, ...] = ("intersection",)
    max_speed_mps: float = 60.0  # larger |speed| is rejected as a bad input
    # the model (plan(image, ...)): K samples, of them template_samples unconditioned from the
    # command's noise template (the rest with the command token); seed + frame index per call
    k: int = 6
    template_samples: int = 0
    sampler: str | None = None  # None: the checkpoint's sampling config (DDIM)
    steps: int | None = None
    seed: int = 0
    torch_threads: int | None = None  # torch intra-op threads while sampling (None: leave torch's)

    def __post_init__(self):
        object.__setattr__(self, "approach_speed_caps", command_value_pairs(
            self.approach_speed_caps, "approach_speed_caps", 0.0, math.inf, "a speed > 0 m/s", low_inclusive=False))

    def to_dict(self) -> dict:
        d = asdict(self)
        d["mpc"] = self.mpc.to_dict()
        return d

    def with_overrides(self, overrides) -> "PlannerConfig":
        """A copy with fields replaced by dotted name: {"selector.stop_quantile": 0.2,
        "mpc.iter_budget_warm": 200, "repair_px": 1.0}, or ["KEY=VALUE", ...] as given on a command
        line (values parsed as JSON literals: numbers, true/false, null, lists for tuples). Unknown
        names, nested configs replaced by a scalar and values of the wrong type raise ValueError."""
        return _with_overrides(self, parse_overrides(overrides), "")


def parse_overrides(overrides) -> dict:
    """["a.b=1", ...] or {"a.b": 1} -> {"a.b": 1} (JSON-literal values; a bare word stays a string)."""
    if overrides is None:
        return {}
    if isinstance(overrides, dict):
        return dict(overrides)
    out = {}
    for item in overrides:
        if not isinstance(item, str) or "=" not in item:
            raise ValueError(f"planner override {item!r}: expected KEY=VALUE (e.g. selector.stop_quantile=0.2)")
        key, raw = item.split("=", 1)
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key.strip()] = value
    return out


def _coerce(name: str, old, value, optional: bool = False):
    """value checked against the field's current value `old` (its type) -> the value to set."""
    def bad(what):
        return ValueError(f"planner override {name!r}: expected {what}, got {value!r}")

    if value is None:
        if optional or old is None:
            return None
        raise ValueError(f"planner override {name!r}: {name} cannot be null")
    if dataclasses.is_dataclass(old):
        raise ValueError(f"planner override {name!r}: {name} is a group of settings; set its fields ({name}.<field>)")
    if isinstance(old, bool) or isinstance(value, bool):
        if isinstance(old, bool | None) and isinstance(value, bool):
            return value
        raise bad(type(old).__name__)
    if isinstance(old, (int, float)):
        if not isinstance(value, (int, float)) or not math.isfinite(float(value)):
            raise bad("a finite number")
        if isinstance(old, float):
            return float(value)
        if not float(value).is_integer():
            raise bad("an integer")
        return int(value)
    if isinstance(old, tuple):
        if not isinstance(value, (list, tuple)):
            raise bad("a list")
        return tuple(tuple(v) if isinstance(v, list) else v for v in value)
    if not isinstance(value, (str, int, float)):
        raise bad("a string or a number")
    return float(value) if old is None and isinstance(value, int) else value


def _with_overrides(cfg, overrides: dict, prefix: str):
    types = {f.name: str(f.type) for f in dataclasses.fields(cfg)}
    fields = set(types)
    groups: dict[str, dict] = {}
    direct = {}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        full = prefix + head
        if head not in fields:
            raise ValueError(f"unknown planner setting {full!r}; {type(cfg).__name__} has: {', '.join(sorted(fields))}")
        if rest:
            if not dataclasses.is_dataclass(getattr(cfg, head)):
                raise ValueError(f"unknown planner setting {prefix + key!r}: {full} is not a group of settings")
            groups.setdefault(head, {})[rest] = value
        else:
            direct[head] = _coerce(full, getattr(cfg, head), value, optional="None" in types[head])
    for head, sub in groups.items():
        direct[head] = _with_overrides(getattr(cfg, head), sub, prefix + head + ".")
    return replace(cfg, **direct)


@dataclass
class Candidate:
    """One sampled corridor. contour (50, 2) normalized (NaN when given so); ok/reason: the
    back-projection and corridor checks; polygon (M, 2) ego frame m (None when unusable);
    manoeuvre: its primary label, compatible: every command its geometry allows; features:
    heading change (deg), lateral offset (m), lengths (m), min width (m); score: the selector's
    (NaN: rejected, reject_reason says why); selected: the one planned on."""

    index: int
    contour: np.ndarray | None
    ok: bool
    reason: str
    polygon: np.ndarray | None = None
    manoeuvre: str | None = None
    compatible: tuple[str, ...] = ()
    features: dict = field(default_factory=dict)
    score: float = float("nan")
    reject_reason: str = ""
    selected: bool = False
    corridor: Corridor | None = field(default=None, repr=False)


@dataclass
class Plan:
    """A planned trajectory, ego frame at planning time.

    states (T+1, 4): x, y (m), yaw (rad), v (m/s); controls (T, 2): a (m/s^2), delta (rad, ISO:
    left +); times (T+1,) s; corridor_ground (M, 2): the polygon the plan is constrained to
    (counter-clockwise, m; empty (0, 2) when there is none); corridor_image (50, 2): its contour in
    normalized image coordinates (NaN when there is none); candidates: every candidate with its
    manoeuvre; status: "ok", "ok_soft" (slack used), "overrun" (the car cannot stop inside the
    corridor any more; it brakes as hard as it may), "fallback_keep" (no candidate fitted the
    command: the previous corridor is kept), "fallback_brake", or "braking:<reason>" (the MPC
    failed); selection: the selector's mode; timings: ms per stage.
    """

    states: np.ndarray
    controls: np.ndarray
    times: np.ndarray
    corridor_ground: np.ndarray
    corridor_image: np.ndarray
    candidates: list[Candidate]
    status: str
    timings: dict
    command: str
    selected: int = -1
    selection: str = ""
    mpc_status: str = ""
    footprint_depth_m: float = float("nan")  # largest depth of the footprint outside corridor_ground
    info: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not (self.status.startswith("braking") or self.status == "fallback_brake")

    def first_control(self) -> np.ndarray:
        """(a, delta) to apply now (ISO: delta > 0 turns left)."""
        return self.controls[0].copy()

    def highway_env_action(self, acceleration_range=(-5.0, 5.0), steering_range=(-math.pi / 4, math.pi / 4)):
        """The first control as highway-env's normalized ContinuousAction (steering sign flipped)."""
        a, d = self.controls[0]
        return to_highway_env_action(a, d, acceleration_range, steering_range)


def _finite(value, name: str, unit: str) -> float:
    """value as a finite float, else a ValueError naming `name` and its unit."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number ({unit}), got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite ({unit}), got {v}")
    return v


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class CorridorPlanner:
    """Stateful planner (hysteresis, kept corridor, MPC warm starts). See the module docstring."""

    def __init__(self, rig: CameraRig | None = None, config: PlannerConfig = PlannerConfig(),
                 corridor_source: CorridorSource | None = None, checkpoint=None, policy=None):
        """rig: the camera rig of the images (None: the model's rig once it is loaded, else the
        default rig); corridor_source: replaces the model; checkpoint: a ContourDiff checkpoint
        folder (None: the shipped one); policy: an already loaded ContourDiffPolicy."""
        self._rig_given = rig is not None
        self.rig = rig if rig is not None else default_rig()
        self.cfg = config
        self.corridor_source = corridor_source
        self.checkpoint = checkpoint
        self.policy = policy
        self.model_loads = 0
        self.last_obstacle_mask: np.ndarray | None = None
        self.last_yield: tuple[float, float, bool] | None = None
        self._frame = 0
        if config.k < 1 or not 0 <= config.template_samples <= config.k:
            raise ValueError(f"need k >= 1 and 0 <= template_samples <= k, got k={config.k}, "
                             f"template_samples={config.template_samples}")
        if policy is not None:
            self._adopt_policy_rig()
        self.selector = ModeSelector(config.selector)
        self.mpc = MPC(config.mpc, config.backend)
        self._last_plan: Plan | None = None
        self._u_prev = np.zeros(2)
        self._progress: tuple[str, np.ndarray, bool] | None = None  # (command, pose since its start, done)
        self.ground_memory = GroundMemory(config.ground_memory)
        self.tracker = ObstacleTracker(config.obstacle_tracks)
        self.yield_gate = YieldGate(config.yield_stop)
        self.yield_history = YieldHistory()
        self._clock_s: float | None = None  # time of the current plan() call since the first, s
        self.departure = Departure(config.departure)

    # ---- the model ------------------------------------------------------------------------------
    def _adopt_policy_rig(self):
        prig = getattr(self.policy, "rig", None)
        if prig is None:
            return
        if not self._rig_given:
            self.rig = prig
        elif (prig.height, prig.width) != (self.rig.height, self.rig.width):
            raise ValueError(f"the model's rig makes {prig.height}x{prig.width} images, the planner's rig "
                             f"{self.rig.height}x{self.rig.width}")

    def load_model(self):
        """Load the ContourDiff policy (once per planner object) and return it."""
        if self.policy is None:
            import perception.policy as pp

            folder = Path(self.checkpoint) if self.checkpoint is not None else pp.DEFAULT_CHECKPOINT
            if not (folder / "config.json").exists() or not (folder / "model.safetensors").exists():
                raise FileNotFoundError(
                    f"no ContourDiff checkpoint at {folder} (config.json + model.safetensors): train one "
                    f"(python -m perception.train) or give CorridorPlanner(checkpoint=FOLDER), a loaded "
                    f"policy=, or corridor_source=callable(image, command) -> (K, 50, 2) contours")
            self.policy = pp.ContourDiffPolicy.from_checkpoint(folder)
            self.model_loads += 1
            self._adopt_policy_rig()
        return self.policy

    def sample_contours(self, image: np.ndarray, command: str, speed: float | None = None,
                        context: str | None = None) -> np.ndarray:
        """K candidate contours (K, 50, 2) for one image from the model (see the module docstring);
        the image's predicted obstacle mask (H, W) bool, when the model has an obstacle head and the
        obstacle stop line is on, is kept as `last_obstacle_mask` (else None); the yield head's
        (probability, stop distance m, whether the standing yield head decided), when the model has
        one, the yield stop line is on, `context` is one of its contexts and `speed` (m/s) is given,
        as `last_yield` (else None)."""
        cfg = self.cfg
        pol = self.load_model()
        want_obs = cfg.obstacle_stop.enabled and getattr(pol, "has_obstacle_head", False)
        want_yield = (cfg.yield_stop.enabled and getattr(pol, "has_yield_head", False) and speed is not None
                      and context in cfg.yield_stop.contexts)
        self.last_obstacle_mask = None
        self.last_yield = None
        seed = cfg.seed + self._frame
        lag = getattr(pol, "yield_history_lag_s", None) if want_yield else None
        now = self._clock_s or 0.0
        prev = None if lag is None else self.yield_history.earlier(now, lag)
        n_tpl = cfg.template_samples
        out = []
        threads = None
        if cfg.torch_threads is not None:
            import torch

            threads = torch.get_num_threads()
            torch.set_num_threads(int(cfg.torch_threads))
        try:
            if cfg.k - n_tpl > 0:
                r = pol.predict(image, command, k=cfg.k - n_tpl, sampler=cfg.sampler, steps=cfg.steps,
                                seed=seed, return_obstacles=want_obs, yield_speed=speed if want_yield else None,
                                yield_history=prev)
                r = r if isinstance(r, tuple) else (r,)
                if want_obs:
                    self.last_obstacle_mask = r[1][0] > self.obstacle_threshold(pol)
                if want_yield:
                    self.last_yield = (float(r[-1][0][0]), float(r[-1][1][0]))
                    if lag is not None:
                        self.yield_history.push(now, r[-1][2], lag)
                out.append(r[0][0])
            if n_tpl > 0:  # all samples from templates: this pass gives the mask
                need = want_obs and self.last_obstacle_mask is None
                need_y = want_yield and self.last_yield is None
                r = pol.predict(image, None, k=n_tpl, sampler=cfg.sampler, steps=cfg.steps, seed=seed + 7919,
                                templates=[command], return_obstacles=need)
                r = r if isinstance(r, tuple) else (r,)
                if need:
                    self.last_obstacle_mask = r[1][0] > self.obstacle_threshold(pol)
                if need_y and lag is None:  # the template pass has no command token: the head gets the command
                    p, st = pol.predict_yield(image, command, speed)
                    self.last_yield = (float(p[0]), float(st[0]))
                elif need_y:  # ... and a head with history needs this image's features kept
                    r_y = pol.predict(image, command, k=1, steps=1, seed=seed, yield_speed=speed,
                                      yield_history=prev)
                    self.last_yield = (float(r_y[-1][0][0]), float(r_y[-1][1][0]))
                    self.yield_history.push(now, r_y[-1][2], lag)
                out.append(r[0][0])
        finally:
            if threads is not None:
                import torch

                torch.set_num_threads(threads)
        if self.last_yield is not None:  # which head decided: its own resume threshold (yield_stop)
            self.last_yield = (*self.last_yield, pol.standing_head_decides(float(speed)))
        return np.concatenate(out, 0)

    def yield_threshold(self, policy=None, command: str | None = None) -> float:
        """The probability above which the yield head's decision is "wait" for `command` (the one
        the model samples for): the planner's `yield_stop.command_thresholds` for it, else
        `yield_stop.threshold`, else the head's own (the default head's when the decision comes
        from a corridor source)."""
        t = self.cfg.yield_stop.threshold_for(command)
        if t is not None:
            return float(t)
        head = getattr(policy, "yield_head", None)
        if head is None:
            from perception.yield_head import YieldHeadConfig

            return float(YieldHeadConfig.threshold)
        return float(head.config.threshold)

    def obstacle_threshold(self, policy) -> float:
        """The probability above which the obstacle head's pixels are obstacles: the planner's
        `obstacle_stop.threshold`, else the head's own."""
        t = self.cfg.obstacle_stop.threshold
        return float(policy.obstacle_head.config.threshold if t is None else t)

    def reset(self):
        """Forget everything carried across frames (a new episode); the loaded model stays."""
        self._frame = 0
        self.selector.reset()
        self.mpc.reset()
        self._last_plan = None
        self._u_prev = np.zeros(2)
        self._progress = None
        self.ground_memory.reset()
        self.tracker.reset()
        self.yield_gate.reset()
        self.yield_history.reset()
        self._clock_s = None
        self.departure.reset()

    # ---- validation ---------------------------------------------------------------------------
    def validate_image(self, image) -> np.ndarray:
        H, W = self.rig.height, self.rig.width
        if not isinstance(image, np.ndarray):
            raise ValueError(f"image must be a numpy array of shape ({H}, {W}, 3), got {type(image).__name__}")
        if image.shape != (H, W, 3):
            raise ValueError(f"image must have shape ({H}, {W}, 3) (the rig's stitched RGB image), got {image.shape}")
        if image.dtype != np.uint8:
            detail = ""
            if np.issubdtype(image.dtype, np.floating):
                if not np.isfinite(image).all():
                    detail = "; it contains NaN or inf"
                elif image.size and (image.min() < 0 or image.max() > 255):
                    detail = f"; values range {image.min():.3g}..{image.max():.3g}, outside 0..255"
            raise ValueError(f"image must be uint8 RGB in 0..255, got dtype {image.dtype}{detail}")
        return image

    def validate_speed(self, speed, name: str = "speed") -> float:
        v = _finite(speed, name, "m/s")
        if abs(v) > self.cfg.max_speed_mps:
            raise ValueError(f"{name} {v} m/s is outside +-{self.cfg.max_speed_mps} m/s")
        return v

    @staticmethod
    def validate_command(command) -> str:
        return COMMANDS[command_id(command)]  # raises ValueError naming the bad value

    def _validate_contours(self, contours) -> np.ndarray:
        c = np.asarray(contours, dtype=np.float64)
        if c.ndim == 2:
            c = c[None]
        if c.ndim != 3 or c.shape[-1] != 2 or c.shape[1] < 3 or c.shape[0] < 1:
            raise ValueError(f"contours must have shape (K, {N_POINTS}, 2) (or ({N_POINTS}, 2)), got {np.shape(contours)}")
        return c

    # ---- entry points -------------------------------------------------------------------------
    def plan(self, image: np.ndarray, command: str | int, *, speed: float, target_speed: float | None = None,
             elapsed_s: float | None = None, ego_motion: tuple[float, float, float] | None = None,
             context: str | None = None, stop_line_m: float | None = None) -> Plan:
        """Sample K candidate corridors for `image` (the model, or the corridor source) and plan
        (see plan_from_contours for the keyword arguments). timings["model"]: the sampling ms
        ("sample" for a corridor source), "model_load" on the call that loaded it."""
        t0 = time.perf_counter()
        cmd = self.validate_command(command)
        load_ms = 0.0
        if self.corridor_source is None and self.policy is None:
            tl = time.perf_counter()
            self.load_model()  # first call only; sets the rig from the model unless one was given
            load_ms = _ms(tl)
        image = self.validate_image(image)
        self.validate_speed(speed)
        # the command to sample and plan for (a lane change already carried out keeps the lane;
        # a turn carried out goes straight on)
        elapsed = self._elapsed(elapsed_s)
        motion = self._motion(elapsed, ego_motion)
        self._progress, planned = self._command_step(cmd, motion)
        self._clock_s = 0.0 if self._clock_s is None else self._clock_s + elapsed
        t1 = time.perf_counter()
        obstacle_mask = None
        yld = None
        if self.corridor_source is not None:
            contours = self.corridor_source(image, planned)
            if isinstance(contours, tuple):  # (contours, obstacle mask[, (yield probability, stop m[, standing head])])
                contours, obstacle_mask, *rest = contours
                yld = rest[0] if rest else None
        else:
            contours = self.sample_contours(image, planned, speed=float(speed), context=context)
            obstacle_mask = self.last_obstacle_mask
            yld = self.last_yield
        sample_ms = _ms(t1)
        self._frame += 1
        decision = None
        departing = None
        if yld is not None and self.cfg.yield_stop.enabled and context in self.cfg.yield_stop.contexts:
            standing_head = len(yld) > 2 and bool(yld[2])  # a corridor source may leave it out
            line, why = self.yield_gate.step(yld[0], yld[1], float(speed),
                                             self.yield_threshold(self.policy, planned), standing_head)
            decision = {"prob": float(yld[0]), "stop_m": float(yld[1]), "decision": why}
            if line is not None:
                stop_line_m = line if stop_line_m is None else min(float(stop_line_m), line)
            # after a resume, until the car is fast or far enough (corridor_planner.departure)
            departing = self.departure.step(self.yield_gate.resumed, cmd, context, float(speed),
                                            None if motion is None else math.hypot(motion[0], motion[1]),
                                            why, line is not None)
        else:
            self.departure.reset()
        plan = self._plan_from_contours(contours, cmd, speed, target_speed, elapsed_s, ego_motion, context, planned,
                                        obstacle_mask, stop_line_m, departing)
        plan.info["yield"] = decision
        plan.timings["validate"] = plan.timings.get("validate", 0.0) + (t1 - t0) * 1e3 - load_ms
        plan.timings["model" if self.corridor_source is None else "sample"] = sample_ms
        if load_ms:
            plan.timings["model_load"] = load_ms
        plan.timings["total"] = _ms(t0)
        return plan

    def plan_from_contours(self, contours, command: str | int, *, speed: float,
                           target_speed: float | None = None, elapsed_s: float | None = None,
                           ego_motion: tuple[float, float, float] | None = None,
                           context: str | None = None, obstacle_mask: np.ndarray | None = None,
                           stop_line_m: float | None = None) -> Plan:
        """contours (K, 50, 2) (or (50, 2)) normalized, stitched rig image; command: name or id;
        speed: current speed (m/s; negative is planned as 0); target_speed: wanted speed (None:
        hold the current speed, at least `min_target_speed_mps`); elapsed_s: time since the previous
        call (None: frame_dt_s); ego_motion: the current pose (dx, dy, dyaw) in the previous call's
        ego frame (None: assume the previous plan was followed); context: "intersection",
        "multi_lane" or None for the manoeuvre labels; obstacle_mask: (H, W) bool obstacle pixels of
        the rig image (None: no obstacle stop line; see the module docstring); stop_line_m: a stop
        line from outside the planner (a yield decision, a traffic light): the front bumper stops at
        or before this arc length (m, from the ego's centre along the chosen corridor's centre line),
        whichever corridor is driven (None: none)."""
        return self._plan_from_contours(contours, command, speed, target_speed, elapsed_s, ego_motion, context,
                                        None, obstacle_mask, stop_line_m)

    def _plan_from_contours(self, contours, command, speed, target_speed, elapsed_s, ego_motion, context,
                            planned: str | None = None, obstacle_mask: np.ndarray | None = None,
                            stop_line_m: float | None = None, departing: str | None = None) -> Plan:
        t0 = time.perf_counter()
        cmd = self.validate_command(command)
        v = self.validate_speed(speed)
        vt = None if target_speed is None else self.validate_speed(target_speed, "target_speed")
        c = self._validate_contours(contours)
        timings = {"validate": _ms(t0)}
        t1 = time.perf_counter()
        memory = self.ground_memory if self.cfg.ground_memory.enabled and self.cfg.backproject.blind_zone else None
        blocked = None
        if memory is not None:
            memory.move(self._motion(self._elapsed(elapsed_s), ego_motion))
            blocked = memory.near_ego()
        grounds = []
        for ci in c:
            try:
                grounds.append(backproject_contour(self.rig, ci, self.cfg.backproject, blocked))
            except Exception as e:  # a pathological sample must not take the planner down
                grounds.append(GroundPolygon(False, f"error:{type(e).__name__}"))
        timings["backproject"] = _ms(t1)
        if obstacle_mask is not None:
            om = np.asarray(obstacle_mask)
            if om.shape != (self.rig.height, self.rig.width):
                raise ValueError(f"obstacle_mask must be the rig's (H, W) = {(self.rig.height, self.rig.width)}, "
                                 f"got {om.shape}")
            if om.dtype != bool:
                raise ValueError(f"obstacle_mask must be bool (threshold a probability map first), got dtype {om.dtype}")
            obstacle_mask = om
        plan = self._plan(grounds, list(c), cmd, v, vt, elapsed_s, ego_motion, context, timings, t0,
                          planned=planned, obstacle_mask=obstacle_mask, stop_line_m=stop_line_m,
                          departing=departing)
        if memory is not None:
            t1 = time.perf_counter()
            kinds = [g.blind_zone for g in grounds if g.ok]
            plan.info["blind_zone"] = {k: kinds.count(k) for k in sorted(set(kinds))}
            sel = plan.selected
            plan.info["blind_zone_selected"] = grounds[sel].blind_zone if sel >= 0 else None
            try:
                memory.update(self.rig, [g.visible for g in grounds if g.ok])
            except Exception as e:  # a geometry failure forgets the memory, never the plan
                memory.reset()
                plan.info["ground_memory_error"] = type(e).__name__
            plan.timings["memory"] = _ms(t1)
            plan.timings["total"] = _ms(t0)
        return plan

    def plan_from_polygons(self, polygons, command: str | int, *, speed: float,
                           target_speed: float | None = None, elapsed_s: float | None = None,
                           ego_motion: tuple[float, float, float] | None = None,
                           context: str | None = None, repair_width: bool = False,
                           stop_line_m: float | None = None) -> Plan:
        """Like plan_from_contours with ground polygons ((M, 2) arrays or shapely Polygons, ego
        frame, m) as the candidates. They are taken as the true free space: no blind zone is added
        and (unless repair_width) they are not widened (CorridorConfig.repair_width)."""
        import shapely
        import shapely.errors
        from shapely.geometry import Polygon

        t0 = time.perf_counter()
        cmd = self.validate_command(command)
        v = self.validate_speed(speed)
        vt = None if target_speed is None else self.validate_speed(target_speed, "target_speed")
        grounds = []
        for p in polygons:
            try:
                if isinstance(p, shapely.Geometry):
                    poly = p
                else:
                    arr = np.asarray(p, dtype=np.float64)
                    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 3 or not np.isfinite(arr).all():
                        raise ValueError("bad polygon array")
                    poly = Polygon(arr)
                bad = (not isinstance(poly, Polygon) or poly.is_empty
                       or not np.isfinite(shapely.get_coordinates(poly)).all())
            except (ValueError, TypeError, shapely.errors.GEOSException):
                bad = True
            if bad:
                grounds.append(GroundPolygon(False, "bad_polygon"))
            else:
                grounds.append(GroundPolygon(True, "ok", poly, poly))
        return self._plan(grounds, [None] * len(grounds), cmd, v, vt, elapsed_s, ego_motion, context,
                          {"validate": _ms(t0), "backproject": 0.0}, t0, repair_width, stop_line_m=stop_line_m)

    # ---- the pipeline -------------------------------------------------------------------------
    def _elapsed(self, elapsed_s) -> float:
        elapsed = self.cfg.frame_dt_s if elapsed_s is None else float(elapsed_s)
        if not math.isfinite(elapsed) or elapsed < 0:
            raise ValueError(f"elapsed_s must be finite and >= 0, got {elapsed_s!r}")
        return elapsed

    def _command_step(self, cmd: str, motion) -> tuple[tuple[str, np.ndarray, bool] | None, str]:
        """(the command-progress state after this call, the command to sample and plan for). Pure:
        the caller keeps the state, once per planning call. The pose (x, y, yaw) is the ego's in the
        ego frame of the command's first call, moved by each call's motion (dx, dy, dyaw: the pose
        in the previous call's frame). A change_lane_* command is done once the ego is
        `lane_change_done_m` across towards its side (then: follow_lane); a turn_* command once the
        ego has yawed `turn_done_deg` towards its side (then: go_straight)."""
        if cmd.startswith("change_lane"):
            lim, turn = self.cfg.lane_change_done_m, False
        elif cmd in TURN_COMMANDS:
            lim, turn = self.cfg.turn_done_deg, True
        else:
            return None, cmd
        if lim is None:
            return None, cmd
        st = self._progress
        if st is None or st[0] != cmd:
            st = (cmd, np.zeros(3), False)  # the command begins with this call
        elif motion is not None and not st[2]:
            x, y, h = st[1]
            dx, dy, dh = motion
            c, sn = math.cos(h), math.sin(h)
            st = (cmd, np.array([x + c * dx - sn * dy, y + sn * dx + c * dy, h + dh]), False)
        side = 1.0 if cmd.endswith("_left") else -1.0
        progress = math.degrees(float(st[1][2])) if turn else float(st[1][1])
        done = st[2] or side * progress >= lim
        st = (cmd, st[1], done)
        return st, (("go_straight" if turn else "follow_lane") if done else cmd)

    def _motion(self, elapsed: float, ego_motion):
        if ego_motion is not None:
            m = tuple(float(x) for x in ego_motion)
            if len(m) != 3 or not all(math.isfinite(x) for x in m):
                raise ValueError(f"ego_motion must be (dx, dy, dyaw) finite, got {ego_motion!r}")
            return m
        if self._last_plan is None:
            return None
        X, t = self._last_plan.states, self._last_plan.times
        return (float(np.interp(elapsed, t, X[:, 0])), float(np.interp(elapsed, t, X[:, 1])),
                float(np.interp(elapsed, t, X[:, 2])))

    def _plan(self, grounds, contours, cmd, v, vt, elapsed_s, ego_motion, context, timings, t0,
              repair_width: bool | None = None, planned: str | None = None,
              obstacle_mask: np.ndarray | None = None, stop_line_m: float | None = None,
              departing: str | None = None) -> Plan:
        """planned: the command plan() already stepped the lane change for (None: step it here);
        obstacle_mask: (H, W) bool (validated) for the obstacle stop line, or None; stop_line_m:
        the caller's stop line (see plan_from_contours); departing: this call's departure phase,
        "extend", "own_length" or None (plan(); corridor_planner.departure.Departure)."""
        cfg = self.cfg
        if stop_line_m is not None:
            stop_line_m = _finite(stop_line_m, "stop_line_m", "m")
        ccfg = cfg.corridor if repair_width is None else replace(cfg.corridor, repair_width=bool(repair_width))
        if cfg.repair_px > 0.0:
            f = max(c.intrinsics.fx for c in self.rig.cameras)
            ccfg = replace(ccfg, repair_deficit_per_m=float(cfg.repair_px) / f)
        elapsed = self._elapsed(elapsed_s)
        motion = self._motion(elapsed, ego_motion)
        given = cmd
        if planned is None:
            self._progress, planned = self._command_step(given, motion)
        cmd = planned
        # a turn carried out is planned for go_straight at the junction it was made at: without a
        # context its corridors are classified among the junction's commands (the rest of the bend
        # is not a lane change there)
        family = context
        turn_done = given in TURN_COMMANDS and planned != given
        if family is None and turn_done:
            family = "intersection"
        v_plan = max(0.0, v)
        target = max(v_plan, cfg.min_target_speed_mps) if vt is None else max(0.0, vt)
        if context == "intersection":
            target = min(target, dict(cfg.approach_speed_caps).get(cmd, math.inf))
        # corridors and manoeuvres
        t1 = time.perf_counter()
        cands: list[Candidate] = []
        views: list[CandidateView] = []
        for i, (g, ci) in enumerate(zip(grounds, contours)):
            cont = None if ci is None else np.asarray(ci, dtype=np.float32)
            if not g.ok:
                cands.append(Candidate(i, cont, False, g.reason))
                views.append(CandidateView(None, None, False, g.reason))
                continue
            try:
                cor = build_corridor(g.polygon, ccfg)
                cands.append(Candidate(i, cont, cor.ok, cor.reason, polygon_exterior(cor.polygon), corridor=cor))
                views.append(CandidateView(cor, None, True))
            except Exception as e:
                reason = f"error:{type(e).__name__}"
                cands.append(Candidate(i, cont, False, reason))
                views.append(CandidateView(None, None, False, reason))
        timings["corridor"] = _ms(t1)
        t1 = time.perf_counter()
        for cand, view in zip(cands, views):
            cor = view.corridor
            if cor is None:
                continue
            try:
                m = classify_manoeuvre(cor.centre[(cor.s >= 0) & (cor.s <= max(cor.usable_length, 1e-6))], family,
                                       cfg.manoeuvre)
            except ValueError:
                raise  # a bad context is the caller's error
            except Exception as e:
                view.ok, view.reason = False, f"error:{type(e).__name__}"
                cand.ok, cand.reason = False, view.reason
                continue
            if turn_done and given in m.compatible and cmd not in m.compatible:
                # the rest of the bend the ego is finishing: it qualifies for the straight road
                # ahead unless it turns through a turn's worth again (a second turn)
                side = 1.0 if given == "turn_left" else -1.0
                if side * m.heading_change_deg < cfg.manoeuvre.turn_deg:
                    m = replace(m, compatible=m.compatible + (cmd,))
            view.manoeuvre = m
            cand.manoeuvre, cand.compatible = m.command, m.compatible
            cand.features = {**cand.features, "heading_change_deg": m.heading_change_deg, "lateral_offset_m": m.lateral_offset_m,
                             "length_m": float(cor.length), "usable_length_m": float(cor.usable_length),
                             "min_width_m": cor.min_width(cor.usable_length)}
        timings["classify"] = _ms(t1)
        # the obstacle stop line, after the manoeuvre (which is the corridor's whole shape)
        if obstacle_mask is not None and cfg.obstacle_stop.enabled:
            t1 = time.perf_counter()
            stops = obstacle_stop_lengths([v.corridor if v.ok else None for v in views], obstacle_mask, self.rig,
                                          cfg.obstacle_stop, context)
            for cand, view, stop in zip(cands, views, stops):
                if stop is not None:
                    cand.features["obstacle_stop_m"] = stop
                    if stop < view.corridor.usable_length:
                        view.corridor = cand.corridor = capped(view.corridor, stop)
            timings["obstacles"] = _ms(t1)
        moving = None
        if obstacle_mask is not None and cfg.obstacle_tracks.enabled:
            t1 = time.perf_counter()
            self.tracker.update(detect_obstacles(obstacle_mask, self.rig, cfg.obstacle_tracks), motion, elapsed)
            moving = self.tracker.moving()
            timings["tracks"] = _ms(t1)
        t1 = time.perf_counter()
        sel = self.selector.select(views, cmd, motion, context)
        for i, cand in enumerate(cands):
            cand.score = float(sel.scores[i]) if i < len(sel.scores) else float("nan")
            cand.reject_reason = sel.reasons[i] if i < len(sel.reasons) and sel.reasons[i] != "ok" else ""
            cand.selected = i == sel.index
        timings["select"] = _ms(t1)
        # MPC
        t1 = time.perf_counter()
        guess = self.mpc.shifted_guess(motion, elapsed) if (self._last_plan is not None and motion is not None) else None
        cor = sel.corridor
        kept_stop = None
        if sel.mode == "fallback_keep" and cor is not None and obstacle_mask is not None and cfg.obstacle_stop.enabled:
            # the previous corridor, moved into this frame, meets this frame's obstacles too
            kept_stop = obstacle_stop_lengths([cor], obstacle_mask, self.rig, cfg.obstacle_stop, context)[0]
            if kept_stop is not None and kept_stop < cor.usable_length:
                cor = capped(cor, kept_stop)
        departure = None
        if departing and cor is not None and sel.index >= 0 and obstacle_mask is not None:
            dcfg = cfg.departure
            own = cands[sel.index]
            want = dcfg.reach_m(v_plan)
            stop0 = own.features.get("obstacle_stop_m")
            base, reach = own.corridor, None
            if base is None:
                pass
            elif departing == "own_length":
                reach = float(base.usable_length)  # moving: the chosen sample's own length
            elif base.usable_length >= want:
                reach = want
            elif stop0 is None or stop0 >= want:  # an obstacle on the sample: no extension
                ext = extend_corridor(base, want, dcfg, arc=cmd in dcfg.arc_commands)
                if ext is not None:
                    stop = obstacle_stop_lengths([ext], obstacle_mask, self.rig, cfg.obstacle_stop, context)[0]
                    base, reach = ext, min(float(ext.usable_length), want, math.inf if stop is None else stop)
            if reach is not None and reach > cor.usable_length:
                cor, departure = capped(base, reach), reach
                # the stop memory restarts from here: the waiting frames' stop lines are the
                # waiting, not an obstacle
                self.selector.restart_stop_memory(reach)
        crossing = None
        if cor is not None and moving and context in cfg.obstacle_tracks.contexts:
            # after the selection, so that it also holds for a kept corridor: the car yields on
            # whichever corridor it drives
            crossing = crossing_stop_lengths([cor], moving, cfg.obstacle_tracks)[0]
            if crossing is not None and crossing < cor.usable_length:
                cor = capped(cor, crossing)
        if cor is not None and stop_line_m is not None:
            cap = stop_line_m + cfg.mpc.stop_margin_m  # the MPC keeps its bumper stop_margin_m before usable_length
            if cap < cor.usable_length:
                cor = capped(cor, cap)
        if cor is None:
            # no corridor at all: brake (the MPC's fallback), checked against the best candidate if any
            res = self.mpc._brake(np.array([0.0, 0.0, 0.0, v_plan]), self._u_prev, None, "no_corridor", t1)
            status = "fallback_brake"
        else:
            res = self.mpc.solve(cor, v_plan, target, self._u_prev, guess,
                                 rewarm_after_brake=False if context in self.cfg.hold_brake_contexts else None,
                                 inside_margin=context in self.cfg.inside_margin_contexts)
            status = res.status if sel.mode == "selected" or res.status.startswith("braking") else sel.mode
        timings["mpc"] = _ms(t1)
        # outputs
        t1 = time.perf_counter()
        if cor is not None:
            ground = polygon_exterior(cor.polygon)
            depth = float(np.max(res.footprint_depth)) if res.footprint_depth is not None else \
                float(np.max(footprint_violation(res.states, cor.polygon)))
            if sel.index >= 0 and cands[sel.index].contour is not None:
                img = cands[sel.index].contour.astype(np.float32)
            else:
                cr = project_polygon_to_contour(self.rig, cor.polygon)
                img = cr.contour if cr.valid else np.full((N_POINTS, 2), np.nan, np.float32)
        else:
            ground = np.zeros((0, 2))
            depth = float("nan")
            img = np.full((N_POINTS, 2), np.nan, np.float32)
        timings["output"] = _ms(t1)
        timings["total"] = _ms(t0)
        st = self._progress
        plan = Plan(res.states, res.controls, res.times, ground, img, cands, status, timings, given,
                    selected=sel.index, selection=sel.mode, mpc_status=res.status, footprint_depth_m=depth,
                    info={"solver_status": res.solver_status, "iterations": res.iterations,
                          "sqp_iterations": res.sqp_iterations, "solve_ms": res.solve_ms,
                          "max_slack_m": res.max_slack_m, "kept_frames": sel.kept_frames,
                          "stop_cap_m": sel.stop_cap_m, "own_length_m": sel.own_length_m,
                          "obstacle_stop_m": cands[sel.index].features.get("obstacle_stop_m") if sel.index >= 0 else kept_stop,
                          "crossing_stop_m": crossing, "external_stop_m": stop_line_m, "departure_m": departure,
                          "moving_obstacles": None if moving is None else len(moving),
                          "target_speed": target, "backend": res.backend, "command_planned": cmd,
                          "lane_change_lateral_m": None if st is None or not st[0].startswith("change_lane") else
                          float(st[1][1]),
                          "turn_yaw_deg": None if st is None or st[0] not in TURN_COMMANDS else
                          math.degrees(float(st[1][2])), **res.info})
        self._last_plan = plan
        self._u_prev = res.controls[0].copy()
        return plan


_DEFAULT: CorridorPlanner | None = None


def default_planner() -> CorridorPlanner:
    """The module's shared planner (default config; the shipped model, loaded on first use)."""
    global _DEFAULT
    if _DEFAULT is None:
        _DEFAULT = CorridorPlanner()
    return _DEFAULT


def plan(image: np.ndarray, command: str | int, *, speed: float, **kwargs) -> Plan:
    """One-shot planning over the default planner (keeps its state between calls)."""
    return default_planner().plan(image, command, speed=speed, **kwargs)
