"""DAgger-style driving logs: the learned planner drives, the expert labels the states it reaches.

    python -m closed_loop.dagger --out DIR --episodes N --seed S [--checkpoint CKPT] [--beta B]
                                 [--workers W] [--commands ...] [--traffic X] [--randomize-appearance]

Expert logs (closed_loop.collect) only show the states the expert visits: it yields at the stop
line, so no frame shows a crossing vehicle a few metres ahead of a moving ego. A learned planner
drifts off those states (covariate shift) and meets exactly such scenes. Here the ContourDiff planner
(`closed_loop.planners.ContourDiffPlanner`: the checkpoint's corridors + the MPC) drives the episode
(or, with probability `beta` per step, the expert's action is applied instead: the DAgger mixture),
and every logged frame is labelled from an **expert branch**: a deep copy of the simulator and the
expert at that step, driven by the expert for the label horizon (4 s). The label is made from the
branch's future ego poses exactly as `collect` makes it from the expert's own log (perception.labels:
footprints cut at the first one that overlaps another vehicle as it is in the frame, the image cut,
the 50-point contour), so a frame whose branch brakes or meets a vehicle gets a short corridor. A
branch in which the expert crashes (a committed expert drives on into a crossing vehicle's path) is
tried again with full braking and the expert's steering (`branch_brake_alternative`); where that
crashes later or not at all, it labels the frame. A branch that still crashes is held still from
`branch_crash_margin_s` before the crash, so its label ends short of the crash point.

The expert is stepped alongside the learned driver (its `act` is called once per `env.step`, its
action discarded unless the mixture picks it), so its own state (route progress, committed at the
junction, lane change started) follows the episode. Episodes are not dropped when the learned driver
crashes: the frames up to the crash are kept (they are the point) and the crash is recorded.

Episode i drives the i-th command of collect's schedule with seed `S + i`, in the same scenarios;
files, the manifest and resuming are collect's (format: perception.data). Each episode's meta and
summary carry the driver (`dagger`: checkpoint, beta), the driver's outcome and, per frame, whether
the expert branch crashed (`branch_crashed` in the summary, counted).
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from perception.data import MANIFEST, atomic_write_json
from perception.labels import LabelConfig

from closed_loop.collect import (CollectConfig, FrameDecisions, ImageHistory, add_label_arguments, build_manifest,
                                 check_run_args, episode_job, lane_change_delay, others_steps, parse_commands,
                                 prepare_output, run_episodes, write_labelled_episode)
from closed_loop.frames import others_relative, others_world, vehicle_world_pose
from closed_loop.front_camera import FrontCamera

__all__ = ["DaggerConfig", "expert_branch", "run_episode", "dagger", "main"]


@dataclass
class DaggerConfig:
    """collect's configuration (seed, commands, schedule, strides, labels, camera) plus the driver."""

    collect: CollectConfig = field(default_factory=CollectConfig)
    checkpoint: str | None = None  # the ContourDiff checkpoint that drives (None: the shipped one)
    beta: float = 0.0  # per-step probability of applying the expert's action instead (DAgger's mixture)
    max_steps: int | None = None  # cap on the episode's policy steps (None: the scenario's)
    # a branch in which the expert crashes (a learned driver can leave it no way out) is held still
    # from this long before the crash: its label ends short of the crash point instead of running
    # into it [s]
    branch_crash_margin_s: float = 1.0
    # a branch in which the expert crashes is tried again with full braking (the expert's steering);
    # where that crashes later or not at all, it labels the frame: a committed expert drives on into
    # a crossing vehicle's path, braking shows the corridor that stops short of it
    branch_brake_alternative: bool = True
    torch_threads: int = 1

    def to_dict(self) -> dict:
        d = asdict(self)
        d["collect"] = self.collect.to_dict()
        return d


def expert_branch(env, expert, steps: int, brake: bool = False,
                  others_steps: int = 0) -> tuple[np.ndarray, int | None, list[dict]]:
    """Drive deep copies of `env` and its `expert` for `steps` policy steps with the expert
    (brake=True: with the expert's steering but full braking, to a standstill and never into reverse).
    Returns the branch's ego poses after each step, (steps, 3) ISO world [x m, y m, yaw rad], the
    index of the first step after which the branch ego had crashed (None: it did not), and the other
    vehicles at the branch's start and after each step (closed_loop.frames.others_world), `others_steps`
    snapshots in all (the branch drives on as long as they need). The originals are not touched
    (their random generators included)."""
    env_b, expert_b = copy.deepcopy((env, expert))
    u = env_b.unwrapped
    lo, hi = expert_b.acc_range
    dt = expert_b.scenario.dt
    poses = np.empty((steps, 3))
    snaps = [others_world(u.road, u.vehicle)] if others_steps > 0 else []
    crash = None
    for k in range(max(steps, others_steps - 1)):
        a = expert_b.act()
        if brake:
            acc = -min(-lo, max(float(u.vehicle.speed), 0.0) / dt)
            a[0] = (acc - lo) / (hi - lo) * 2.0 - 1.0
        env_b.step(a)
        if k < steps:
            poses[k] = vehicle_world_pose(u.vehicle)
            if crash is None and u.vehicle.crashed:
                crash = k
        if len(snaps) < others_steps:
            snaps.append(others_world(u.road, u.vehicle))
    env_b.close()
    return poses, crash, snaps


def cut_before_crash(future: np.ndarray, crash: int | None, margin_steps: int, start_pose: np.ndarray) -> np.ndarray:
    """The future poses (F, 3) held still from `margin_steps` before the branch's crash step on (the
    label then ends short of where the crash happens, not at it); unchanged when there was none.
    start_pose (3,): the ego's pose at the frame, used when the hold point falls before the first step."""
    if crash is None:
        return future
    keep = crash - int(margin_steps)
    out = future.copy()
    hold = future[keep] if keep >= 0 else np.asarray(start_pose, float)
    out[max(keep, 0):] = hold
    return out


_PLANNER = {}


def _planner(checkpoint: str | None, threads: int):
    """One ContourDiff planner per process (the model loads once)."""
    key = checkpoint
    if key not in _PLANNER:
        import torch

        from closed_loop.planners import ContourDiffPlanner

        torch.set_num_threads(max(1, int(threads)))
        _PLANNER[key] = ContourDiffPlanner(checkpoint=checkpoint)
    return _PLANNER[key]


def run_episode(index: int, cfg: DaggerConfig, out_dir: str) -> dict:
    """Drive one episode with the learned planner (and the mixture), label its logged frames with
    expert branches, write its file. Returns its summary."""
    from closed_loop.expert import Expert, ExpertConfig
    from closed_loop.scenarios import EpisodeMonitor, make_env, scenario_for_command

    cc = cfg.collect
    seed, command, cycle = episode_job(index, cc)
    sc = scenario_for_command(command, cycle)
    planner = _planner(cfg.checkpoint, cfg.torch_threads)
    env = make_env(sc, command, seed, cc.traffic)
    u = env.unwrapped
    cam_cfg = replace(cc.camera, appearance=replace(cc.camera.appearance, randomize=cc.randomize_appearance))
    cam = FrontCamera(cam_cfg)
    cam.reset(u.road, seed)
    delay = lane_change_delay(cc, seed, command)
    expert = Expert(env, command, sc, ExpertConfig(lane_change_delay_s=delay))
    planner.reset(env, command, seed, sc)
    mon = EpisodeMonitor.start(env, sc, command)
    rng = np.random.default_rng([int(seed), 0xDA6])
    stride = int(cc.frame_stride.get(command, 1))
    dt = sc.dt
    horizon = int(math.ceil(cc.label.horizon_s / dt))
    margin = int(round(cfg.branch_crash_margin_s / dt))
    n_others = others_steps(cc.label, dt)
    limit = int(min(cfg.max_steps, sc.max_steps) if cfg.max_steps else sc.max_steps)
    frames, steps, poses, speeds, actions, futures, others = [], [], [], [], [], [], []
    decisions = FrameDecisions.start(env, command, sc, cc.yield_label_crossing_speed_mps,
                                     cc.yield_label_others_routes)
    history = ImageHistory(cc.history_lag_steps)
    branch_crashed = branch_braked = 0
    expert_steps = fallbacks = 0
    t0 = time.perf_counter()
    status = mon.status(env)
    for step in range(limit):
        ego = u.vehicle
        frame = cam.render(u.road, ego)
        history.push(step, frame.image)
        k = stride * (cc.stationary_stride if ego.speed < cc.stationary_speed else 1)
        if step % k == 0:
            pose = vehicle_world_pose(ego)
            fut, crash, snaps = expert_branch(env, expert, horizon, others_steps=n_others)
            if crash is not None and cfg.branch_brake_alternative:
                fut_b, crash_b, snaps_b = expert_branch(env, expert, horizon, brake=True, others_steps=n_others)
                if crash_b is None or crash_b > crash:
                    fut, crash, snaps = fut_b, crash_b, snaps_b
                    branch_braked += 1
            others.append(others_relative(snaps, pose, cam_cfg.render_range_m))
            frames.append(frame)
            history.keep()
            steps.append(step)
            poses.append(pose)
            speeds.append(float(ego.speed))
            futures.append(cut_before_crash(fut, crash, margin, pose))
            branch_crashed += int(crash is not None)
        a_expert = expert.act()
        a_learned, info = planner.act(env, frame)
        fallbacks += int(bool(info.get("fallback")))
        use_expert = cfg.beta > 0 and rng.random() < cfg.beta
        a = a_expert if use_expert else a_learned
        expert_steps += int(use_expert)
        if step % k == 0:
            actions.append(np.asarray(a, float))
            decisions.record(env, expert)  # the decisions at this frame's state
        env.step(a)
        mon.update(env)
        status = mon.status(env)
        if status.done:
            break
    env.close()
    summary = {"index": index, "seed": seed, "command": command, "scenario": sc.name,
               "scenario_class": sc.scenario_class, "steps": step + 1, "success": bool(status.success),
               "timeout": bool(status.timeout), "crashed": bool(status.crashed), "lane_change_delay_s": delay,
               "driver": "contourdiff", "expert_steps": expert_steps, "planner_fallbacks": fallbacks,
               "branch_crashed": branch_crashed, "branch_braked": branch_braked, "seconds": time.perf_counter() - t0}
    name = f"ep_{index:06d}"
    if not frames:
        summary["dropped"] = "no_frames"
        atomic_write_json(Path(out_dir) / "dropped" / f"{name}.json", summary)
        return summary
    return write_labelled_episode(out_dir, name, cam, cc, frames, steps, np.asarray(poses), np.asarray(speeds),
                                  np.asarray(actions), np.stack(futures), command, dt, summary,
                                  {"frame_stride": stride, "camera": cam_cfg.to_dict(),
                                   "history_lag_steps": int(cc.history_lag_steps),
                                   "dagger": {"checkpoint": str(planner.checkpoint), "beta": cfg.beta,
                                              "planner": planner.describe()}}, others, decisions,
                                  history.arrays())


def dagger(out_dir: str | os.PathLike, episodes: int, cfg: DaggerConfig, workers: int = 1,
           progress: bool = True) -> dict:
    """Collect `episodes` DAgger episodes into out_dir (resuming); write and return the manifest."""
    check_run_args(episodes, workers, cfg.collect.commands)
    if not 0.0 <= cfg.beta <= 1.0:
        raise ValueError(f"--beta must lie in [0, 1], got {cfg.beta}")
    from closed_loop.planners import check_checkpoint

    cfg = replace(cfg, checkpoint=str(check_checkpoint(cfg.checkpoint)))
    out = prepare_output(out_dir, "dagger_config.json", cfg.to_dict())
    run_episodes(run_episode, episodes, cfg, out, workers, progress, "dagger")
    manifest = build_manifest(out, cfg.collect, episodes)
    manifest["dagger"] = cfg.to_dict()
    summaries = [json.loads((out / "summaries" / f"ep_{i:06d}.json").read_text()) for i in range(episodes)
                 if (out / "summaries" / f"ep_{i:06d}.json").exists()]
    manifest["driver_outcomes"] = {
        "episodes": len(summaries),
        "crashed": sum(s["crashed"] for s in summaries),
        "success": sum(s["success"] for s in summaries),
        "branch_crashed_frames": sum(s["branch_crashed"] for s in summaries),
        "branch_braked_frames": sum(s.get("branch_braked", 0) for s in summaries),
        "planner_fallbacks": sum(s["planner_fallbacks"] for s in summaries),
    }
    atomic_write_json(out / MANIFEST, manifest)
    return manifest


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m closed_loop.dagger", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="dataset folder (created; reruns resume)")
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0, help="seed of episode 0; episode i uses seed + i")
    ap.add_argument("--checkpoint", default=None, help="ContourDiff checkpoint that drives (default: shipped)")
    ap.add_argument("--beta", type=float, default=0.0, help="per-step probability of the expert's action")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--commands", nargs="*", default=None, help="subset of the commands (default all)")
    ap.add_argument("--traffic", type=float, default=1.0)
    ap.add_argument("--randomize-appearance", action="store_true")
    ap.add_argument("--max-steps", type=int, default=None)
    ap.add_argument("--no-brake-alternative", action="store_true",
                    help="label a branch in which the expert crashes as it is (held still before the crash), "
                         "without trying full braking first (how data/dagger1 was made)")
    add_label_arguments(ap)
    ap.add_argument("--stationary-stride", type=int, default=CollectConfig.stationary_stride,
                    help="log every n-th step while the ego stands (a waiting car's frames are near copies)")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    if args.conflict_window < 0:
        ap.error("--conflict-window must be >= 0")
    if args.stationary_stride < 1:
        ap.error("--stationary-stride must be >= 1")
    try:
        cc = CollectConfig(seed=args.seed, commands=parse_commands(args.commands), traffic=args.traffic,
                           randomize_appearance=args.randomize_appearance,
                           label=LabelConfig(conflict_window_s=args.conflict_window),
                           stationary_stride=args.stationary_stride,
                           yield_label_crossing_speed_mps=args.yield_label_crossing_speed,
                           yield_label_others_routes=args.yield_label_routes,
                           history_lag_steps=args.history_lag)
        cfg = DaggerConfig(collect=cc, checkpoint=args.checkpoint, beta=args.beta, max_steps=args.max_steps,
                           branch_brake_alternative=not args.no_brake_alternative)
        m = dagger(args.out, args.episodes, cfg, workers=args.workers, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as e:
        print(f"dagger: error: {e}", file=sys.stderr)
        return 2
    summary = {k: m[k] for k in ("episodes", "frames", "valid_fraction", "label_stats", "driver_outcomes")}
    summary["frames_per_command"] = {c: v["frames"] for c, v in m["per_command"].items()}
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
