"""Expert driving logs with the paper's self-supervised corridor labels.

    python -m closed_loop.collect --out DIR --episodes N --seed S [--workers W] [--commands ...]
                                  [--traffic X] [--randomize-appearance] [--lane-change-delay LO HI]
                                  [--stop-at-line SHARE] [--line-hold LO HI] [--stationary-stride K]
                                  [--conflict-window S] [--yield-label-crossing-speed V] [--yield-label-routes own|any|priority]
                                  [--history-lag STEPS]

Episode i (0-based) drives the i-th command of a repeating schedule (lane changes, whose episodes
are short, three times per cycle; `CollectConfig.command_weights`) with seed `S + i`, in the
command's scenario (closed_loop.scenarios; where several serve it, they alternate by cycle), rendered frame by frame by the front camera, and is
written to DIR/ep_{i:06d}.npz (format: perception.data) atomically. Episodes in which the expert
crashed are dropped from the labels and recorded in DIR/dropped/ep_{i:06d}.json (counted in the
manifest). A rerun on the same DIR resumes: finished episodes are skipped, and the manifest is
rebuilt from the files, so more episodes can be added with a larger N.

Yield-head data: `--stop-at-line SHARE --line-hold LO HI` make the expert wait at junction lines on
purpose (a share of the episodes stops at the line even when free; an ego standing at the line waits
U(LO, HI) s longer once free; CollectConfig.stop_at_line_fraction, line_hold_s), so that the logged
gap-check decisions at a standstill include "go"; `--stationary-stride 1` logs every standing step.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from perception.commands import COMMANDS, command_id, command_name
from perception.data import MANIFEST, atomic_write_json, write_episode
from perception.geometry import relative_poses
from perception.labels import LabelConfig, make_label
from perception.metrics import iou, obstacle_overlap, offroad_overlap

from closed_loop.frames import others_relative, others_world, vehicle_world_pose
from closed_loop.front_camera import FrontCamera, FrontCameraConfig
from closed_loop.oracle import OTHERS_ROUTES

FORMAT_VERSION = 1


@dataclass
class CollectConfig:
    seed: int = 0
    commands: tuple[str, ...] = COMMANDS
    traffic: float = 1.0
    randomize_appearance: bool = False
    # log every k-th policy step, per command, so that commands get similar frame counts
    # episodes per schedule cycle for each command: lane-change episodes end once the change is
    # done (~16-19 logged frames against 40-60 for the others; measured on 359 episodes)
    command_weights: dict[str, int] = field(default_factory=lambda: {
        "turn_left": 1, "turn_right": 1, "go_straight": 1,
        "follow_lane": 1, "change_lane_left": 3, "change_lane_right": 3})
    # (measured on 60 pilot episodes: intersection episodes are long, lane changes short)
    frame_stride: dict[str, int] = field(default_factory=lambda: {
        "turn_left": 3, "turn_right": 2, "go_straight": 3,
        "follow_lane": 2, "change_lane_left": 1, "change_lane_right": 1})
    # while the ego stands still (waiting to turn) consecutive frames are near copies and carry no
    # visible corridor: log only every `stationary_stride`-th of those steps
    stationary_speed: float = 0.5
    stationary_stride: int = 10
    # lane-change episodes keep their lane for a delay drawn uniformly from this range [s] (per
    # episode, from its seed) before the expert may start the change: without it the change starts
    # at the first step and almost no frame shows the whole change ahead of an ego still in its lane
    lane_change_delay_s: tuple[float, float] = (0.0, 1.5)
    label: LabelConfig = field(default_factory=LabelConfig)
    camera: FrontCameraConfig = field(default_factory=FrontCameraConfig)
    # m/s: the yield labels' gap check (FrameDecisions) assumes the ego crosses the junction no
    # faster than this (None: the scenario's cruise speed, the expert's crossing)
    yield_label_crossing_speed_mps: float | None = None
    # whose routes the yield labels' gap check sweeps the other vehicles along (OracleConfig.
    # others_routes): "own", their own (privileged: highway-env's cars do not signal), "any",
    # every route their lanes allow (what one image can show), or "priority", those on which they
    # do not give way to the ego (session 29)
    yield_label_others_routes: str = "own"
    # also store, for every logged frame, the front camera's image of this many policy steps before
    # it (`prev_image`, and its step `prev_step`; the episode's first image where the episode is
    # younger): what a yield head that sees the cross traffic move trains on
    # (perception.yield_head, YieldHeadConfig.history_lag_s). 0: none
    history_lag_steps: int = 0
    # Waits at the junction line on purpose (yield-head data; off by default): a share
    # `stop_at_line_fraction` of the junction episodes stops at the line even with a free gap, and
    # every junction episode whose ego stands at the line waits there U(line_hold_s) s longer once
    # the gap check lets it go (ExpertConfig.stop_at_line / line_hold_s; drawn from the episode
    # seed). The expert only waits when it stood at the line, so its labels' yield decisions say
    # "go" while it stands: without this nearly every standing frame is a wait, and a head learns
    # "standing -> wait" (docs/experiments/closed_loop.md, sessions 15-23)
    stop_at_line_fraction: float = 0.0
    line_hold_s: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        f = self.stop_at_line_fraction
        if not (isinstance(f, (int, float)) and 0.0 <= f <= 1.0):
            raise ValueError(f"stop_at_line_fraction must be a share in [0, 1], got {f!r}")
        lo, hi = (float(v) for v in self.line_hold_s)
        if not (0.0 <= lo <= hi and math.isfinite(hi)):
            raise ValueError(f"line_hold_s must be 0 <= lo <= hi (s), got {self.line_hold_s!r}")
        v = self.yield_label_crossing_speed_mps
        if v is not None and not (v > 0.0 and math.isfinite(v)):
            raise ValueError(f"yield_label_crossing_speed_mps must be a finite speed > 0 m/s or None, got {v!r}")
        if self.yield_label_others_routes not in OTHERS_ROUTES:
            raise ValueError(f"yield_label_others_routes must be one of {OTHERS_ROUTES}, "
                             f"got {self.yield_label_others_routes!r}")
        lag = self.history_lag_steps
        if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
            raise ValueError(f"history_lag_steps must be an integer >= 0 (policy steps), got {lag!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["commands"] = list(self.commands)
        return d


def lane_change_delay(cfg: CollectConfig, seed: int, command: str) -> float:
    """The episode's lane-keeping delay before a lane change [s]: 0 for other commands; drawn from
    the episode seed with its own generator (the env's generators are never touched)."""
    if command not in ("change_lane_left", "change_lane_right"):
        return 0.0
    lo, hi = (float(v) for v in cfg.lane_change_delay_s)
    if not 0.0 <= lo <= hi:
        raise ValueError(f"lane_change_delay_s must be 0 <= lo <= hi, got {cfg.lane_change_delay_s}")
    return float(np.random.default_rng([int(seed), 0x1C]).uniform(lo, hi))


def line_wait(cfg: CollectConfig, seed: int, command: str) -> tuple[bool, float]:
    """The episode's (stop_at_line, line_hold_s [s]) for its expert (ExpertConfig): (False, 0)
    outside the junction commands; drawn from the episode seed with its own generator."""
    from closed_loop.scenarios import INTERSECTION_DESTINATIONS  # the commands with a junction route

    if command not in INTERSECTION_DESTINATIONS:
        return False, 0.0
    rng = np.random.default_rng([int(seed), 0x57])
    stop = bool(rng.uniform() < float(cfg.stop_at_line_fraction))
    lo, hi = (float(v) for v in cfg.line_hold_s)
    return stop, float(rng.uniform(lo, hi))


def command_schedule(cfg: CollectConfig) -> list[str]:
    """One cycle of commands, interleaved round by round so any prefix stays balanced."""
    w = {c: max(1, int(cfg.command_weights.get(c, 1))) for c in cfg.commands}
    return [c for r in range(max(w.values())) for c in cfg.commands if w[c] > r]


def episode_job(index: int, cfg: CollectConfig) -> tuple[int, str, int]:
    """(seed, command, cycle) of episode `index`: the cycle picks the scenario where several serve
    the command (follow_lane: highway / curved road), independently of the seed's parity."""
    sched = command_schedule(cfg)
    return cfg.seed + index, sched[index % len(sched)], index // len(sched)


def run_episode(index: int, cfg: CollectConfig, out_dir: str) -> dict:
    """Drive, render and label one episode; write its file (or its drop record). Returns its summary."""
    from closed_loop.expert import Expert, ExpertConfig
    from closed_loop.scenarios import EpisodeMonitor, make_env, scenario_for_command

    seed, command, cycle = episode_job(index, cfg)
    sc = scenario_for_command(command, cycle)
    env = make_env(sc, command, seed, cfg.traffic)
    u = env.unwrapped
    cam_cfg = replace(cfg.camera, appearance=replace(cfg.camera.appearance, randomize=cfg.randomize_appearance))
    cam = FrontCamera(cam_cfg)
    cam.reset(u.road, seed)
    delay = lane_change_delay(cfg, seed, command)
    stop_at_line, hold = line_wait(cfg, seed, command)
    expert = Expert(env, command, sc, ExpertConfig(lane_change_delay_s=delay, stop_at_line=stop_at_line,
                                                   line_hold_s=hold))
    mon = EpisodeMonitor.start(env, sc, command)
    stride = int(cfg.frame_stride.get(command, 1))
    dt = sc.dt
    horizon = int(math.ceil(cfg.label.horizon_s / dt))
    n_others = others_steps(cfg.label, dt)
    poses, speeds, actions, frames, snaps = [], [], [], [], []
    decisions = FrameDecisions.start(env, command, sc, cfg.yield_label_crossing_speed_mps,
                                     cfg.yield_label_others_routes)
    history = ImageHistory(cfg.history_lag_steps)
    t0 = time.perf_counter()
    status, step = None, 0
    while True:
        ego = u.vehicle
        poses.append(vehicle_world_pose(ego))
        snaps.append(others_world(u.road, ego))
        speeds.append(float(ego.speed))
        k = stride * (cfg.stationary_stride if ego.speed < cfg.stationary_speed else 1)
        log = step % k == 0
        if log or history.lag:
            frame = cam.render(u.road, ego)
            history.push(step, frame.image)
        if log:
            frames.append((step, frame))
            history.keep()
        a = expert.act()
        actions.append(a)
        if log:
            decisions.record(env, expert)
        env.step(a)
        mon.update(env)
        step += 1
        status = mon.status(env)
        if status.done:
            break
    crashed_logged = bool(status.crashed)
    # keep driving (not logged) so that the last frames have a full label horizon
    crashed_after = False
    for k in range(max(horizon, n_others - 1)):
        a = expert.act()
        env.step(a)
        poses.append(vehicle_world_pose(u.vehicle))
        snaps.append(others_world(u.road, u.vehicle))
        crashed_after |= bool(u.vehicle.crashed) and k < horizon
    env.close()
    summary = {"index": index, "seed": seed, "command": command, "scenario": sc.name,
               "scenario_class": sc.scenario_class, "steps": step, "success": bool(status.success),
               "timeout": bool(status.timeout), "crashed": crashed_logged, "crashed_after_log": crashed_after,
               "lane_change_delay_s": delay, "stop_at_line": stop_at_line, "line_hold_s": hold,
               "seconds": time.perf_counter() - t0}
    name = f"ep_{index:06d}"
    if crashed_logged:
        summary["dropped"] = "expert_collision"
        atomic_write_json(Path(out_dir) / "dropped" / f"{name}.json", summary)
        return summary

    poses_a = np.asarray(poses)
    steps_logged = [s for s, _ in frames]
    future = np.stack([poses_a[s + 1:s + 1 + horizon] for s in steps_logged])
    others = [others_relative(snaps[s:s + n_others], poses_a[s], cam_cfg.render_range_m) for s in steps_logged]
    return write_labelled_episode(out_dir, name, cam, cfg, [f for _, f in frames], steps_logged,
                                  poses_a[steps_logged], np.asarray(speeds)[steps_logged],
                                  np.asarray(actions)[steps_logged], future, command, dt, summary,
                                  {"frame_stride": stride, "camera": cam_cfg.to_dict(),
                                   "history_lag_steps": int(cfg.history_lag_steps)}, others, decisions,
                                  history.arrays())


class ImageHistory:
    """The earlier images of the logged frames (CollectConfig.history_lag_steps): `push(step, image)`
    every step (lag > 0) or logged step, `keep()` at a logged step, `arrays()` -> {"prev_image"
    (T, H, W, 3) uint8, "prev_step" (T,)} or None when lag is 0."""

    def __init__(self, lag: int):
        self.lag = int(lag)
        self._recent: list[tuple[int, np.ndarray]] = []
        self.images: list[np.ndarray] = []
        self.steps: list[int] = []

    def push(self, step: int, image: np.ndarray) -> None:
        if not self.lag:
            return
        self._recent.append((int(step), image))
        del self._recent[:-(self.lag + 1)]

    def keep(self) -> None:
        if not self.lag:
            return
        s, im = self._recent[0]  # lag steps back, or the episode's first step
        self.steps.append(s)
        self.images.append(im)

    def arrays(self) -> dict[str, np.ndarray] | None:
        if not self.lag:
            return None
        return {"prev_image": np.stack(self.images), "prev_step": np.asarray(self.steps, np.int64)}


class FrameDecisions:
    """Per logged frame, the yield decisions at the frame's state (what a learned yield decision
    is trained on; perception.yield_head):

    - `expert_state` (str): the expert's decision (Expert.state: cruise, go, yield, committed, ...);
    - `expert_stop_m` (m): while it yields, where it means to stop the ego's centre along its
      route (Expert.stop_m); NaN otherwise;
    - `yield_stop_m` (m): at a junction, the stop line of the oracle's gap check
      (closed_loop.oracle: the other vehicles' predicted sweeps against the route, yielded to at
      the stop line; its "predicted" cut only), as the front bumper's arc length from the ego's
      centre along the route; NaN when it does not yield and outside junctions.

    `record(env, expert)` right after the expert's act() of a logged step."""

    def __init__(self, oracle=None):
        self.oracle = oracle
        self.rows: list[tuple[str, float, float]] = []

    @classmethod
    def start(cls, env, command: str, scenario, crossing_speed_mps: float | None = None,
              others_routes: str = "own") -> "FrameDecisions":
        """crossing_speed_mps: the gap check's top crossing speed (m/s; None: the scenario's cruise
        speed; CollectConfig.yield_label_crossing_speed_mps); others_routes: OracleConfig.others_routes
        (CollectConfig.yield_label_others_routes)."""
        from closed_loop.oracle import CorridorOracle, OracleConfig

        oracle = None
        if scenario.scenario_class == "intersection":
            oracle = CorridorOracle(env, command, scenario, OracleConfig(crossing_speed_mps=crossing_speed_mps,
                                                                         others_routes=others_routes))
        return cls(oracle)

    def record(self, env, expert) -> None:
        stop = float("nan")
        if self.oracle is not None:
            cor = self.oracle.corridor(env)
            if cor.cut_kind == "predicted":
                stop = float(cor.length_ahead)
        self.rows.append((str(expert.state), float("nan") if expert.stop_m is None else float(expert.stop_m), stop))

    def arrays(self, T: int) -> dict[str, np.ndarray]:
        if len(self.rows) != T:
            raise ValueError(f"decisions: one per frame ({T}), got {len(self.rows)}")
        return {"expert_state": np.array([r[0] for r in self.rows], dtype="<U16"),
                "expert_stop_m": np.array([r[1] for r in self.rows], np.float64),
                "yield_stop_m": np.array([r[2] for r in self.rows], np.float64)}


def others_steps(label: LabelConfig, dt: float) -> int:
    """How many snapshots of the other vehicles (times t, t + dt, ...) a frame's label reads: the
    label horizon plus the conflict window."""
    return int(math.ceil((label.horizon_s + label.conflict_window_s) / dt)) + 1


def write_labelled_episode(out_dir: str | os.PathLike, name: str, cam: FrontCamera, cfg: CollectConfig,
                           frames: list, steps: list[int], ego_pose: np.ndarray, ego_speed: np.ndarray,
                           action: np.ndarray, future_pose: np.ndarray, command: str, dt: float,
                           summary: dict, extra_meta: dict | None = None,
                           others: list[tuple[np.ndarray, np.ndarray]] | None = None,
                           decisions: "FrameDecisions | None" = None,
                           history: dict[str, np.ndarray] | None = None) -> dict:
    """Label the logged frames and write the episode file (perception.data format) and its summary,
    atomically. frames: the front camera's frames; steps: their policy steps; ego_pose (T, 3) and
    future_pose (T, F, 3): ISO world poses [m, rad] of the ego at each frame and at t + dt .. t + F dt
    (whoever drove them: the expert's own log, or an expert branch from the frame); ego_speed (T,) m/s;
    action (T, 2) normalized; others: per frame, the other vehicles from the frame on
    (closed_loop.frames.others_relative: poses (S, M, 3) in the frame's ego frame, sizes (M, 2)),
    stored as `other_future_pose` / `other_size` and read by the conflict cut; decisions: per frame,
    the yield decisions at the frame's state (FrameDecisions: `expert_state`, `expert_stop_m`,
    `yield_stop_m`); history: ImageHistory.arrays() (`prev_image`, `prev_step`) or None. Returns the
    summary with the label figures added."""
    H, W = cam.H, cam.W
    T = len(frames)
    M = max([len(f.footprints) for f in frames] + [1])
    arr = {
        "image": np.stack([f.image for f in frames]),
        "road_mask": np.stack([f.road_mask for f in frames]),
        "obstacle_mask": np.stack([f.obstacle_mask for f in frames]),
        "label_mask": np.zeros((T, H, W), bool),
        "raw_label_mask": np.zeros((T, H, W), bool),
        "contour": np.full((T, cfg.label.n_points, 2), np.nan, np.float32),
        "valid": np.zeros(T, bool),
        "reason": np.array([""] * T, dtype="<U32"),
        "step": np.asarray(steps, np.int64),
        "ego_pose": np.asarray(ego_pose, float),
        "ego_speed": np.asarray(ego_speed, float),
        "action": np.asarray(action, float),
        "future_pose": np.asarray(future_pose, float),
        "obstacle_footprint": np.full((T, M, 4, 2), np.nan),
        "obstacle_box": np.full((T, M, 4), np.nan),
        "obstacle_count": np.zeros(T, np.int64),
        "command": np.full(T, command_id(command), np.int64),
    }
    if others is not None:
        S = max(o[0].shape[0] for o in others)
        Mo = max([o[0].shape[1] for o in others] + [1])
        arr["other_future_pose"] = np.full((T, S, Mo, 3), np.nan, np.float32)
        arr["other_size"] = np.full((T, Mo, 2), np.nan, np.float32)
        for j, (rel, sz) in enumerate(others):
            arr["other_future_pose"][j, :rel.shape[0], :rel.shape[1]] = rel
            arr["other_size"][j, :len(sz)] = sz
    elif cfg.label.conflict_window_s > 0:
        raise ValueError("the conflict cut (LabelConfig.conflict_window_s > 0) needs the other vehicles' futures")
    if decisions is not None:
        arr.update(decisions.arrays(T))
    if history is not None:
        if len(history["prev_image"]) != T or history["prev_image"].shape[1:] != arr["image"].shape[1:]:
            raise ValueError(f"history: one earlier image per frame {arr['image'].shape}, got "
                             f"{history['prev_image'].shape}")
        arr.update(history)
    stats = {"obstacle_overlap": [], "offroad_overlap": [], "contour_iou": []}
    for j, f in enumerate(frames):
        m = len(f.footprints)
        arr["obstacle_footprint"][j, :m] = f.footprints
        arr["obstacle_box"][j, :m] = f.boxes
        arr["obstacle_count"][j] = m
        fut = relative_poses(arr["future_pose"][j], arr["ego_pose"][j])
        lab = make_label(cam.rig, fut, f.footprints, f.obstacle_mask, dt, cfg.label,
                         None if others is None else others[j])
        arr["valid"][j], arr["reason"][j] = lab.valid, lab.reason
        arr["raw_label_mask"][j] = lab.raw_mask
        if lab.valid:
            arr["contour"][j] = lab.contour
            arr["label_mask"][j] = lab.mask
            stats["obstacle_overlap"].append(obstacle_overlap(lab.mask, f.obstacle_mask))
            stats["offroad_overlap"].append(offroad_overlap(lab.mask, f.road_mask))
            stats["contour_iou"].append(iou(lab.mask, lab.raw_mask))
    meta = {**summary, "format_version": FORMAT_VERSION, "dt": dt, "rig": cam.rig.to_dict(),
            "label": cfg.label.to_dict(), "traffic": cfg.traffic, "frames": T,
            "valid_frames": int(arr["valid"].sum()), **(extra_meta or {})}
    write_episode(Path(out_dir) / f"{name}.npz", arr, meta)
    reasons: dict[str, int] = {}
    for r in arr["reason"]:
        reasons[str(r)] = reasons.get(str(r), 0) + 1
    summary = dict(summary)
    summary.update(frames=T, valid_frames=int(arr["valid"].sum()), reasons=reasons,
                   **{f"sum_{k}": float(np.sum(v)) for k, v in stats.items()})
    atomic_write_json(Path(out_dir) / "summaries" / f"{name}.json", summary)
    return summary


def build_manifest(out_dir: Path, cfg: CollectConfig, n_episodes: int) -> dict:
    """Rebuild the manifest from the per-episode summaries in out_dir."""
    kept, dropped = [], []
    for i in range(n_episodes):
        name = f"ep_{i:06d}"
        s = out_dir / "summaries" / f"{name}.json"
        d = out_dir / "dropped" / f"{name}.json"
        if s.exists() and (out_dir / f"{name}.npz").exists():
            kept.append(json.loads(s.read_text()))
        elif d.exists():
            dropped.append(json.loads(d.read_text()))
    per_cmd = {c: {"episodes": 0, "frames": 0, "valid_frames": 0, "dropped_collisions": 0} for c in cfg.commands}
    per_sc: dict[str, dict] = {}
    reasons: dict[str, int] = {}
    tot = {"obstacle_overlap": 0.0, "offroad_overlap": 0.0, "contour_iou": 0.0}
    for s in kept:
        pc = per_cmd[s["command"]]
        pc["episodes"] += 1
        pc["frames"] += s["frames"]
        pc["valid_frames"] += s["valid_frames"]
        ps = per_sc.setdefault(s["scenario_class"], {"episodes": 0, "frames": 0, "valid_frames": 0})
        ps["episodes"] += 1
        ps["frames"] += s["frames"]
        ps["valid_frames"] += s["valid_frames"]
        for r, n in s["reasons"].items():
            reasons[r] = reasons.get(r, 0) + n
        for k in tot:
            tot[k] += s[f"sum_{k}"]
    for s in dropped:
        per_cmd[s["command"]]["dropped_collisions"] += 1
    frames = sum(s["frames"] for s in kept)
    valid = sum(s["valid_frames"] for s in kept)
    from closed_loop.versions import library_versions
    return {
        "format_version": FORMAT_VERSION,
        "config": cfg.to_dict(),
        "episodes_requested": n_episodes,
        "episodes": len(kept),
        "episodes_dropped_collision": len(dropped),
        "seeds": [cfg.seed, cfg.seed + n_episodes - 1],
        "frames": frames,
        "valid_frames": valid,
        "valid_fraction": valid / frames if frames else 0.0,
        "per_command": per_cmd,
        "per_scenario": per_sc,
        "invalid_reasons": {r: n for r, n in sorted(reasons.items()) if r != "ok"},
        "label_stats": {f"mean_{k}": (v / valid if valid else None) for k, v in tot.items()},
        "episode_files": [f"ep_{s['index']:06d}.npz" for s in kept],
        "versions": library_versions(),
    }


def prepare_output(out_dir: str | os.PathLike, config_name: str, config: dict) -> Path:
    """The dataset folder, created and checked writable; its saved configuration (`config_name`) is
    written on first use and must equal `config` on a resume (ValueError otherwise)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise ValueError(f"output path {out} exists and is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_probe"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise ValueError(f"cannot write to output folder {out}: {e}") from e
    cfg_file = out / config_name
    if cfg_file.exists():
        if json.loads(cfg_file.read_text()) != json.loads(json.dumps(config)):
            raise ValueError(f"{out} was collected with another configuration (seed, commands, traffic, ...); "
                             f"see {cfg_file}; use another --out or the same options to resume")
    else:
        atomic_write_json(cfg_file, config)
    return out


def run_episodes(run_fn, episodes: int, cfg, out: Path, workers: int, progress: bool, desc: str) -> None:
    """Run `run_fn(i, cfg, str(out))` for every episode i < episodes that has neither its file and
    summary nor a drop record in `out` (so a rerun resumes), on `workers` processes, with a progress bar."""
    def done(i: int) -> bool:
        name = f"ep_{i:06d}"
        return ((out / f"{name}.npz").exists() and (out / "summaries" / f"{name}.json").exists()) \
            or (out / "dropped" / f"{name}.json").exists()

    todo = [i for i in range(episodes) if not done(i)]
    bar = tqdm(total=episodes, initial=episodes - len(todo), desc=desc, unit="ep", disable=not progress,
               file=sys.stderr)
    if workers == 1:
        for i in todo:
            run_fn(i, cfg, str(out))
            bar.update(1)
    else:
        from closed_loop.workers import exit_with_parent

        with ProcessPoolExecutor(max_workers=workers, initializer=exit_with_parent) as ex:
            futs = [ex.submit(run_fn, i, cfg, str(out)) for i in todo]
            for f in as_completed(futs):
                f.result()
                bar.update(1)
    bar.close()


def check_run_args(episodes: int, workers: int, commands) -> None:
    """ValueError naming the bad argument of a collection run (shared by collect and dagger)."""
    if episodes <= 0:
        raise ValueError(f"--episodes must be a positive number, got {episodes}")
    if workers <= 0:
        raise ValueError(f"--workers must be >= 1, got {workers}")
    for c in commands:
        command_id(c)


def collect(out_dir: str | os.PathLike, episodes: int, cfg: CollectConfig, workers: int = 1,
            progress: bool = True) -> dict:
    """Collect `episodes` episodes into out_dir (resuming), write and return the manifest."""
    check_run_args(episodes, workers, cfg.commands)
    out = prepare_output(out_dir, "collect_config.json", cfg.to_dict())
    run_episodes(run_episode, episodes, cfg, out, workers, progress, "collect")
    manifest = build_manifest(out, cfg, episodes)
    atomic_write_json(out / MANIFEST, manifest)
    return manifest


def parse_commands(values: list[str] | None) -> tuple[str, ...]:
    if not values or values == ["all"]:
        return COMMANDS
    out = []
    for v in values:
        for c in v.split(","):
            if c:
                out.append(command_name(c))
    return tuple(out)


def add_label_arguments(ap: argparse.ArgumentParser) -> None:
    """The logging options that collect and dagger share: --conflict-window, --yield-label-crossing-speed,
    --yield-label-routes, --history-lag (CollectConfig's label.conflict_window_s,
    yield_label_crossing_speed_mps, yield_label_others_routes, history_lag_steps)."""
    ap.add_argument("--conflict-window", type=float, default=LabelConfig.conflict_window_s, metavar="S",
                    help="also cut each label where another vehicle will be within S s after the ego "
                         "(perception.labels; 0: the paper's label, default %(default)s)")
    ap.add_argument("--yield-label-crossing-speed", type=float, default=None, metavar="V",
                    help="the yield labels' gap check assumes the ego crosses a junction at <= V m/s "
                         "(default: the scenario's cruise speed, the expert's crossing)")
    ap.add_argument("--yield-label-routes", choices=OTHERS_ROUTES, default="own",
                    help="the yield labels' gap check sweeps the other vehicles along their own routes (own, "
                         "privileged: no image shows where a car will turn) or along every route their lanes "
                         "allow (any), or along those on which they do not give way (priority; default %(default)s)")
    ap.add_argument("--history-lag", type=int, default=0, metavar="STEPS",
                    help="also store each logged frame's image from STEPS policy steps earlier (prev_image: "
                         "what a yield head that sees motion trains on; default 0: none)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m closed_loop.collect", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="dataset folder (created; reruns resume)")
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed + i")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--commands", nargs="*", default=None, help=f"subset of {', '.join(COMMANDS)} (default all)")
    ap.add_argument("--traffic", type=float, default=1.0, help="scale of the other vehicles' density")
    ap.add_argument("--randomize-appearance", action="store_true", help="appearance randomisation (training data)")
    ap.add_argument("--lane-change-delay", type=float, nargs=2, metavar=("LO", "HI"),
                    default=CollectConfig.lane_change_delay_s,
                    help="lane-change episodes keep their lane for U(LO, HI) s first (default %(default)s)")
    ap.add_argument("--stop-at-line", type=float, default=0.0, metavar="SHARE",
                    help="this share of junction episodes stops at the line even with a free gap (default 0)")
    ap.add_argument("--line-hold", type=float, nargs=2, metavar=("LO", "HI"), default=CollectConfig.line_hold_s,
                    help="an ego standing at a junction's line waits U(LO, HI) s more once its gap is free "
                         "(yield-head data; default %(default)s)")
    ap.add_argument("--stationary-stride", type=int, default=CollectConfig.stationary_stride,
                    help="log every k-th of the steps the ego stands still (default %(default)s)")
    add_label_arguments(ap)
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.conflict_window < 0:
        ap.error("--conflict-window must be >= 0")
    if args.stationary_stride < 1:
        ap.error("--stationary-stride must be >= 1")
    try:
        cfg = CollectConfig(seed=args.seed, commands=parse_commands(args.commands), traffic=args.traffic,
                            randomize_appearance=args.randomize_appearance,
                            lane_change_delay_s=tuple(args.lane_change_delay),
                            label=LabelConfig(conflict_window_s=args.conflict_window),
                            yield_label_crossing_speed_mps=args.yield_label_crossing_speed,
                            yield_label_others_routes=args.yield_label_routes,
                            history_lag_steps=args.history_lag, stationary_stride=args.stationary_stride,
                            stop_at_line_fraction=args.stop_at_line, line_hold_s=tuple(args.line_hold))
        m = collect(args.out, args.episodes, cfg, workers=args.workers, progress=not args.quiet)
    except ValueError as e:
        print(f"collect: error: {e}", file=sys.stderr)
        return 2
    summary = {k: m[k] for k in ("episodes", "episodes_dropped_collision", "frames", "valid_fraction", "label_stats")}
    summary["frames_per_command"] = {c: v["frames"] for c, v in m["per_command"].items()}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
