"""One closed-loop episode: a planner drives the ego in the command's scenario.

    python -m closed_loop.run --command turn_left [--seed S] [--planner contourdiff|oracle|lane|expert]
                              [--video OUT.mp4] [--json OUT.json] [--plot OUT.png] [--traffic X]
                              [--checkpoint DIR] [--faults SPEC] [--max-steps N] [--scenario NAME]

The ego is highway-env's kinematic continuous-action vehicle; the planner is called once per policy
step (10 Hz; the simulation runs at 20 Hz) with the front camera's frame and its action is applied
for one step. The episode ends on a collision, when the command is completed (lane changes,
intersections) or at the scenario's step limit (follow_lane succeeds when it reaches it without
leaving its lane), or at --max-steps.

Prints a summary (outcome, collision, footprint off-road, command completed, minimum
time-to-collision (footprint rectangles at constant velocity, 5 s horizon, after each step),
planner latency p50/p95, fallbacks). --video writes the front camera with the
chosen corridor (green) and the candidates (orange) drawn in, beside highway-env's top-down view;
--json writes the configuration, every figure and the per-step trace; a plot of the planned and
driven trajectories is written next to the video / JSON (or to --plot).

Frames: the trace's poses are in the ISO world frame (closed_loop.frames: x_w = x_sim,
y_w = -y_sim, yaw = -heading), metres, radians; latencies in milliseconds.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from closed_loop.faults import FaultInjector, fault_label, parse_faults
from closed_loop.frames import sim_to_ego, vehicle_world_pose
from closed_loop.metrics import footprint_offroad, footprint_time_to_collision
from closed_loop.planners import PLANNERS, YIELD_SOURCE_CHOICES, CheckpointMissing, Planner, make_planner
from closed_loop.scenarios import EpisodeMonitor, get_scenario, make_env, scenario_for_command, with_overrides
from closed_loop.video import VideoWriter
from perception.data import atomic_write_bytes
from perception.commands import COMMANDS, command_name
from perception.geometry import ego_to_world

__all__ = ["EpisodeConfig", "run_episode", "summarize_latency", "reason_key", "main"]


@dataclass
class EpisodeConfig:
    command: str
    seed: int = 0
    planner: str = "oracle"
    traffic: float = 1.0
    faults: str = "none"
    max_steps: int | None = None  # None: the scenario's limit
    scenario: str | None = None  # None: scenario_for_command(command, seed)
    checkpoint: str | None = None  # contourdiff only; None: the shipped default
    fallback_decel: float = 4.0  # m/s^2 of the safe braking action
    planner_overrides: tuple[str, ...] = ()  # MPC planners: PlannerConfig.with_overrides(["KEY=VALUE", ...])
    keep_crashed: bool = False  # True: crashed traffic stays on the road for good (highway-env's own world)

    def to_dict(self) -> dict:
        return asdict(self)


def set_torch_threads(n: int | None) -> None:
    """torch.set_num_threads(n) when n >= 1 (torch imported only then)."""
    if n is not None and n >= 1:
        import torch

        torch.set_num_threads(int(n))


def contourdiff_options(planner: str, k: int | None, steps: int | None, templates: bool,
                        yield_source: str | None = None, torch_kernels: bool = False) -> dict:
    """The contourdiff planner's sampling options from the command line ({} for other planners).
    torch_kernels: the model runs on torch's default CPU kernels, not oneDNN's fused ones
    (perception.policy.SamplingConfig.fast_inference; the same values to float rounding)."""
    if planner != "contourdiff":
        return {}
    if yield_source in (None, "none"):
        yield_source = None
    elif yield_source not in YIELD_SOURCE_CHOICES[1:]:
        raise ValueError(f"--yield-source must be one of {', '.join(YIELD_SOURCE_CHOICES)}, got {yield_source!r}")
    if k is not None and k < 1:
        raise ValueError(f"--k must be >= 1, got {k}")
    if steps is not None and steps < 1:
        raise ValueError(f"--ddim-steps must be >= 1, got {steps}")
    out = {"k": k, "steps": steps, "templates": True if templates else None}
    if yield_source is not None:
        out["yield_source"] = yield_source
    if torch_kernels:
        out["fast_inference"] = False
    return out


MPC_PLANNERS = ("contourdiff", "oracle", "lane")


def planner_config_options(planner: str, overrides) -> dict:
    """{"planner_config": PlannerConfig with the overrides} for the MPC planners ({} without
    overrides); the expert takes none (ValueError)."""
    overrides = list(overrides or ())
    if not overrides:
        return {}
    if planner not in MPC_PLANNERS:
        raise ValueError(f"--planner-set applies to the MPC planners ({', '.join(MPC_PLANNERS)}), not {planner!r}")
    from corridor_planner import PlannerConfig

    return {"planner_config": PlannerConfig().with_overrides(overrides)}


def reason_key(reason: str) -> str:
    """A fallback reason without its free-text detail (exception messages)."""
    return reason.split(": ", 1)[0]


def summarize_latency(ms) -> dict:
    a = np.asarray([x for x in ms if x is not None and math.isfinite(x)], dtype=np.float64)
    if not len(a):
        return {"p50": None, "p95": None, "max": None, "mean": None}
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)), "max": float(a.max()),
            "mean": float(a.mean())}


def _collision_kind(u, ego) -> tuple[str, int]:
    """("rear_ended" | "front_or_side", index of the other vehicle) at the moment of a crash: the
    nearest crashed vehicle; rear-ended when it sits behind the ego's rear axle line (ego frame)."""
    best, idx = math.inf, -1
    for i, v in enumerate(u.road.vehicles):
        if v is ego or not getattr(v, "crashed", False):
            continue
        d = float(np.linalg.norm(np.asarray(v.position) - np.asarray(ego.position)))
        if d < best:
            best, idx = d, i
    if idx < 0:
        return "front_or_side", -1
    v = u.road.vehicles[idx]
    rel = sim_to_ego(np.asarray(v.position)[None], ego.position, ego.heading)[0]
    rear = rel[0] < -0.5 * ego.LENGTH and abs(rel[1]) < ego.WIDTH + 0.2
    return ("rear_ended" if rear else "front_or_side"), idx


def _jerk(speeds: np.ndarray, dt: float) -> tuple[float | None, float | None]:
    if len(speeds) < 3:
        return None, None
    j = np.diff(np.diff(speeds) / dt) / dt
    return float(np.sqrt(np.mean(j ** 2))), float(np.max(np.abs(j)))


# ----------------------------------------------------------------------------------------------
# the episode
# ----------------------------------------------------------------------------------------------
def run_episode(cfg: EpisodeConfig, planner: Planner | None = None, video: str | Path | None = None,
                trace: bool = False, keep_plans_every: int = 5) -> dict:
    """Run one episode; returns its record (JSON-serialisable): config, outcome and figures, the
    per-step latencies and (trace=True) the per-step trace and planned trajectories (world frame).
    `planner`: a planner to reuse (a ContourDiff model loads once); made from cfg otherwise."""
    from closed_loop.front_camera import FrontCamera, FrontCameraConfig

    command = command_name(cfg.command)
    sc = get_scenario(cfg.scenario) if cfg.scenario else scenario_for_command(command, cfg.seed)
    if cfg.keep_crashed:
        sc = with_overrides(sc, tow_crashed_after_s=None)
    faults = FaultInjector(parse_faults(cfg.faults), cfg.seed)
    if planner is None:
        planner = make_planner(cfg.planner, checkpoint=cfg.checkpoint, fallback_decel=cfg.fallback_decel,
                               **planner_config_options(cfg.planner, cfg.planner_overrides))
    planner.deadline_ms = faults.deadline_ms
    planner.force_failure = faults.force_failure if faults.config.solver else None
    limit = int(min(cfg.max_steps, sc.max_steps) if cfg.max_steps else sc.max_steps)
    t_start = time.perf_counter()
    env = make_env(sc, command, cfg.seed, cfg.traffic, render_mode="rgb_array" if video else None)
    writer = None
    try:
        u = env.unwrapped
        if video:
            u.config["screen_width"] = u.config["screen_height"] = VideoWriter.SIDE
        need_frame = planner.needs_frame or bool(video)
        cam = None
        rig_matches = None
        if need_frame:
            cam = FrontCamera(faults.camera_config(FrontCameraConfig()))
            cam.reset(u.road, cfg.seed)
        if getattr(planner, "rig", None) is not None:
            from perception.camera import make_rig

            nominal = make_rig(FrontCameraConfig().rig).to_dict()
            rig_matches = json.dumps(planner.rig.to_dict(), sort_keys=True) == json.dumps(nominal, sort_keys=True)
            if not rig_matches:
                warnings.warn("the planner's camera rig (from its checkpoint) differs from the front camera's "
                              "nominal rig: its corridors are back-projected through the wrong camera", stacklevel=2)
        planner.reset(env, command, cfg.seed, sc)
        mon = EpisodeMonitor.start(env, sc, command)
        writer = VideoWriter(video, sc.policy_frequency) if video else None
        ego = u.vehicle
        poses, speeds, lat, cpu = [vehicle_world_pose(ego)], [float(ego.speed)], [], []
        statuses: dict[str, int] = {}
        reasons: dict[str, int] = {}
        fallbacks, offroad_steps, first_offroad = 0, 0, None
        min_ttc = math.inf
        steps_trace, plans = [], []
        status = mon.status(env)
        collision_kind, collided_with = None, -1
        for step in range(limit):
            frame = cam.render(u.road, ego) if cam is not None else None
            seen = faults.frame(frame) if frame is not None else None
            action, info = planner.act(env, seen if planner.needs_frame else None)
            lat.append(info["latency_ms"])
            cpu.append(info["cpu_ms"])
            st = info.get("status") or ""
            statuses[st] = statuses.get(st, 0) + 1
            if info["fallback"]:
                fallbacks += 1
                k = reason_key(info["fallback_reason"])
                reasons[k] = reasons.get(k, 0) + 1
            pose_now = poses[-1]
            if trace and info.get("planned_states") is not None and step % keep_plans_every == 0:
                ps = np.asarray(info["planned_states"])
                w = ego_to_world(ps[:, :2], pose_now)
                plans.append({"step": step, "xy": np.round(w, 3).tolist()})
            if writer is not None:
                lines = [f"{cfg.planner}  {command}  seed {cfg.seed}  t={step * sc.dt:5.1f}s  v={ego.speed:5.2f} m/s",
                         f"status {st}" + (f"  FALLBACK {info['fallback_reason'][:60]}" if info["fallback"] else ""),
                         f"latency {info['latency_ms']:6.1f} ms   faults {fault_label(faults.config)}"]
                writer.add(seen if seen is not None else frame, info, env.render(), lines)
            env.step(action)
            mon.update(env)
            poses.append(vehicle_world_pose(ego))
            speeds.append(float(ego.speed))
            if footprint_offroad(u.road.network, ego):
                offroad_steps += 1
                first_offroad = step if first_offroad is None else first_offroad
            min_ttc = min(min_ttc, footprint_time_to_collision(ego, u.road.vehicles))
            if trace:
                steps_trace.append({"step": step, "pose": np.round(poses[-1], 4).tolist(), "speed": round(speeds[-1], 3),
                                    "action": np.round(np.asarray(action, dtype=float), 4).tolist(), "status": st,
                                    "fallback": info["fallback_reason"] if info["fallback"] else "",
                                    "latency_ms": round(info["latency_ms"], 2)})
            status = mon.status(env)
            if status.crashed and collision_kind is None:
                collision_kind, collided_with = _collision_kind(u, ego)
            if status.done:
                break
        if writer is not None:  # the last state
            frame = cam.render(u.road, ego) if cam is not None else None
            writer.add(frame, None, env.render(), [f"end: {'collision' if status.crashed else 'success' if status.success else 'timeout' if status.timeout else 'step limit'}"])
    finally:
        towed = int(getattr(env, "towed", 0))
        if writer is not None:
            writer.close()
        env.close()
    n = len(lat)
    outcome = ("collision" if status.crashed else "success" if status.success else
               "timeout" if status.timeout else "step_limit")
    jr, jm = _jerk(np.asarray(speeds), sc.dt)
    record = {
        "config": {**cfg.to_dict(), "command": command, "faults": fault_label(faults.config),
                   "scenario": sc.name, "scenario_class": sc.scenario_class, "max_steps": limit,
                   "policy_hz": sc.policy_frequency, "simulation_hz": sc.simulation_frequency,
                   "planner_settings": planner.describe(), "rig_matches_camera": rig_matches,
                   "tow_crashed_after_s": sc.tow_crashed_after_s},
        "outcome": outcome,
        "collision": bool(status.crashed),
        "collision_kind": collision_kind,
        "collided_with": collided_with,
        "offroad": offroad_steps > 0,
        "offroad_steps": offroad_steps,
        "first_offroad_step": first_offroad,
        "command_completed": bool(status.success),
        "steps": n,
        "sim_time_s": n * sc.dt,
        "min_ttc_s": None if not math.isfinite(min_ttc) else float(min_ttc),
        "progress_m": float(mon.distance),
        "mean_speed_mps": float(mon.distance / max(n * sc.dt, 1e-9)),
        "jerk_rms_mps3": jr,
        "jerk_max_mps3": jm,
        "latency_ms": summarize_latency(lat),
        "cpu_ms": summarize_latency(cpu),
        "fallbacks": fallbacks,
        "fallback_reasons": reasons,
        "statuses": statuses,
        "fault_counts": dict(faults.counts),
        "towed_vehicles": towed,
        "wall_s": time.perf_counter() - t_start,
        "latencies_ms": [round(float(x), 2) for x in lat],
    }
    if trace:
        record["trace"] = steps_trace
        record["plans"] = plans
        record["driven_xy"] = np.round(np.asarray(poses)[:, :2], 3).tolist()
    return record


# ----------------------------------------------------------------------------------------------
# the trajectory plot
# ----------------------------------------------------------------------------------------------
def plot_trajectories(record: dict, path: str | Path, network=None) -> None:
    """Planned (thin, coloured by time) and driven (black) trajectories, ISO world frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    driven = np.asarray(record.get("driven_xy", []))
    fig, ax = plt.subplots(figsize=(7, 7))
    if network is not None and len(driven):
        lo, hi = driven.min(0) - 30, driven.max(0) + 30
        from closed_loop.frames import sim_to_world

        for tos in network.graph.values():
            for lanes in tos.values():
                for lane in lanes:
                    s = np.arange(0.0, lane.length + 1e-9, 2.0)
                    for lat in (-lane.width_at(0) / 2, lane.width_at(0) / 2):
                        p = sim_to_world(np.array([lane.position(x, lat) for x in s]))
                        ok = ((p >= lo) & (p <= hi)).all(1)
                        if ok.any():
                            p = np.where(ok[:, None], p, np.nan)
                            ax.plot(p[:, 0], p[:, 1], color="0.8", lw=0.7, zorder=0)
    plans = record.get("plans", [])
    cmap = plt.get_cmap("viridis")
    n = max(len(plans), 1)
    for i, pl in enumerate(plans):
        xy = np.asarray(pl["xy"])
        ax.plot(xy[:, 0], xy[:, 1], color=cmap(i / n), lw=0.8, alpha=0.8, label="planned" if i == 0 else None)
    if len(driven):
        ax.plot(driven[:, 0], driven[:, 1], "k-", lw=1.8, label="driven")
        ax.plot(*driven[0], "go", label="start")
        if record.get("collision"):
            ax.plot(*driven[-1], "rx", ms=12, mew=3, label="collision")
        if len(driven) > 1:
            lo, hi = driven.min(0), driven.max(0)
            for pl in plans:
                xy = np.asarray(pl["xy"])
                lo, hi = np.minimum(lo, xy.min(0)), np.maximum(hi, xy.max(0))
            c, r = (lo + hi) / 2, max((hi - lo).max() / 2 + 5, 15)
            ax.set_xlim(c[0] - r, c[0] + r)
            ax.set_ylim(c[1] - r, c[1] + r)
    cfg = record["config"]
    ax.set_title(f"{cfg['planner']} {cfg['command']} seed {cfg['seed']} ({cfg['scenario']}): {record['outcome']}")
    ax.set_xlabel("x world [m]")
    ax.set_ylabel("y world [m] (ISO, left +)")
    ax.set_aspect("equal")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    atomic_write_bytes(path, lambda f: fig.savefig(f, dpi=110, format=Path(path).suffix.lstrip(".") or "png"))
    plt.close(fig)


def summary_lines(rec: dict) -> list[str]:
    c = rec["config"]
    lat = rec["latency_ms"]
    ttc = rec["min_ttc_s"]
    fb = ", ".join(f"{k} x{v}" for k, v in sorted(rec["fallback_reasons"].items())) or "-"
    f = lambda x: "-" if x is None else f"{x:.1f}"  # noqa: E731
    return [
        f"episode: {c['planner']} | {c['command']} | seed {c['seed']} | scenario {c['scenario']} | traffic {c['traffic']:g} | faults {c['faults']}",
        f"outcome: {rec['outcome']} after {rec['steps']} steps ({rec['sim_time_s']:.1f} s)",
        f"collision: {'yes (' + str(rec['collision_kind']) + ')' if rec['collision'] else 'no'}",
        f"footprint off-road: {'yes (' + str(rec['offroad_steps']) + ' steps)' if rec['offroad'] else 'no'}",
        f"command completed: {'yes' if rec['command_completed'] else 'no'}",
        f"min time-to-collision: {'inf' if ttc is None else f'{ttc:.2f} s'}",
        f"progress: {rec['progress_m']:.1f} m, mean speed {rec['mean_speed_mps']:.1f} m/s, jerk rms {f(rec['jerk_rms_mps3'])} m/s^3",
        f"planner latency: p50 {f(lat['p50'])} ms, p95 {f(lat['p95'])} ms, max {f(lat['max'])} ms (wall clock)",
        f"fallbacks: {rec['fallbacks']} of {rec['steps']} steps ({fb})",
        f"crashed traffic towed: {rec.get('towed_vehicles', 0)} car(s)" + (
            f" (after {c['tow_crashed_after_s']:g} s)" if c.get("tow_crashed_after_s") is not None else " (kept: --keep-crashed)"),
    ]


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m closed_loop.run", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--command", required=True, help=f"one of {', '.join(COMMANDS)}")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--planner", default="contourdiff", choices=PLANNERS)
    ap.add_argument("--checkpoint", default=None, help="ContourDiff checkpoint folder (default: the shipped one)")
    ap.add_argument("--traffic", type=float, default=1.0, help="scale of the other vehicles' density (1: training data)")
    ap.add_argument("--faults", default="none", help="e.g. blank:0.1,noise:8,pitch:2,drop:0.1,deadline:100,solver:0.05")
    ap.add_argument("--scenario", default=None, help="override the command's scenario (follow_lane: highway | curved_road)")
    ap.add_argument("--max-steps", type=int, default=None, help="stop after this many policy steps")
    ap.add_argument("--keep-crashed", action="store_true",
                    help="leave crashed traffic on the road for good (highway-env's own world; "
                         "default: towed after the scenario's tow_crashed_after_s)")
    ap.add_argument("--video", default=None, help="write the video here (.mp4)")
    ap.add_argument("--json", default=None, help="write the record here")
    ap.add_argument("--plot", default=None, help="trajectory plot (default: next to --video / --json)")
    ap.add_argument("--k", type=int, default=None, help="contourdiff: corridors sampled per frame (default: the checkpoint's)")
    ap.add_argument("--ddim-steps", type=int, default=None, help="contourdiff: DDIM steps (default: the checkpoint's)")
    ap.add_argument("--templates", action="store_true", help="contourdiff: start sampling from the command templates")
    ap.add_argument("--torch-kernels", action="store_true",
                    help="contourdiff: torch's default CPU kernels instead of oneDNN's fused linear layers and a "
                         "channels-last encoder (SamplingConfig.fast_inference; the same values to float rounding, "
                         "slower; episodes can differ, as with any rounding change)")
    ap.add_argument("--yield-source", default="none", choices=YIELD_SOURCE_CHOICES,
                    help="contourdiff: where the junction stop line comes from (expert, oracle, oracle_any: privileged "
                         "upper bounds; oracle_any sweeps the others along every route their lanes allow, "
                         "oracle_priority along those on which they do not give way)")
    ap.add_argument("--planner-set", action="append", default=[], metavar="KEY=VALUE",
                    help="MPC planners: a corridor_planner.PlannerConfig field by dotted name, e.g. "
                         "selector.stop_quantile=0.2 or mpc.iter_budget_warm=200 (repeatable)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch intra-op threads for the model (default 1: on a small shared CPU more threads "
                         "spin against each other; 0 leaves torch's default)")
    args = ap.parse_args(argv)
    set_torch_threads(args.torch_threads)
    try:
        command = command_name(args.command)
        faults = fault_label(parse_faults(args.faults))
        if args.max_steps is not None and args.max_steps <= 0:
            raise ValueError(f"--max-steps must be >= 1, got {args.max_steps}")
        if args.scenario is not None and not get_scenario(args.scenario).supports(command):
            raise ValueError(f"scenario {args.scenario!r} does not serve {command!r}")
        cfg = EpisodeConfig(command=command, seed=args.seed, planner=args.planner, traffic=args.traffic,
                            faults=faults, max_steps=args.max_steps, scenario=args.scenario,
                            checkpoint=args.checkpoint, planner_overrides=tuple(args.planner_set),
                            keep_crashed=args.keep_crashed)
        planner = make_planner(cfg.planner, checkpoint=cfg.checkpoint, fallback_decel=cfg.fallback_decel,
                               **contourdiff_options(cfg.planner, args.k, args.ddim_steps, args.templates, args.yield_source,
                                                    args.torch_kernels),
                               **planner_config_options(cfg.planner, cfg.planner_overrides))
    except CheckpointMissing as e:
        print(f"run: error: {e}", file=sys.stderr)
        return 2
    except ValueError as e:
        print(f"run: error: {e}", file=sys.stderr)
        return 2
    rec = run_episode(cfg, planner, video=args.video, trace=True)
    for line in summary_lines(rec):
        print(line)
    plot = args.plot
    if plot is None and (args.video or args.json):
        base = Path(args.video or args.json)
        plot = str(base.with_name(base.stem + "_trajectories.png"))
    if plot:
        sc = get_scenario(rec["config"]["scenario"])
        env = make_env(sc, command, cfg.seed, cfg.traffic)
        try:
            plot_trajectories(rec, plot, env.unwrapped.road.network)
        finally:
            env.close()
        rec["plot"] = plot
        print(f"plot: {plot}")
    if args.video:
        rec["video"] = args.video
        print(f"video: {args.video}")
    if args.json:
        from closed_loop.versions import library_versions

        rec["versions"] = library_versions()
        if getattr(planner, "checkpoint", None) is not None:
            rec["config"]["checkpoint"] = str(planner.checkpoint)
        text = json.dumps(_jsonable(rec), indent=1)
        atomic_write_bytes(args.json, lambda f: f.write(text.encode()))
        print(f"json: {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
