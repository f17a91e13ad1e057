"""MPC and planner benchmark on recorded (ground-truth label) corridors. Prints ONE JSON object.

    .venv/bin/python benchmarks/bench_mpc.py [--data DIR] [--solves 400] [--casadi-solves 200]
                                             [--plans 200] [--candidates 6] [--no-model] [--out FILE.json]

DIR holds episodes written by `python -m closed_loop.collect` (perception.data format); when it
does not exist the 12-episode set is collected first (seed 500, ~1 min).

Per episode, frame by frame, the label contour is back-projected, turned into a corridor and
planned on with a warm-started receding-horizon MPC (the previous solution shifted by the time
between the logged frames, 0.1 or 0.2 s, and moved into the new frame). The pose is the logged
one (the corridor was recorded there), and so is the steering angle the car has at that pose (the
logged action of the previous frame). Two speed modes:
- "closed" (the headline figures): the car drives its own speed profile (the previous plan's speed
  and acceleration), replayed at a speed the corridor admits: where the recorded corridor got
  shorter than the car's braking distance (an obstacle appearing, a label cut), the frame is
  replayed at the largest speed from which it can still stop inside (`speed_capped_frames`);
- "recorded": the expert's logged speed and acceleration every frame. On the highway the expert
  drives 25 m/s with label corridors of ~45 m: stopping inside is physically impossible there
  (status "overrun": the plan brakes as hard as it may and leaves the corridor's far end). Such
  frames are counted as `overruns` and their violations shown separately.
Footprint violations: the returned trajectory's true 5 m x 2 m rectangles checked against the
corridor polygon with shapely (deeper than 1 cm): `footprint_violations` (all planned frames),
`footprint_violations_excluding_overrun`, `overruns`; each violating frame is listed with the
depth by which the expert's own logged future footprint leaves the same polygon
(`expert_depth_m`: the corridor is narrower than the path the label was made of where > 0), and
`footprint_violations_where_expert_fits` counts the violations in corridors that hold the expert;
`reference_depth_m` is how far the reference (CasADi/ipopt, cold start) leaves the same corridor from
the same state, and `footprint_violations_where_reference_fits` counts the violations in frames where
the reference stays inside (those a planner could have avoided).
Solve times: wall clock (perf_counter) and CPU time (thread_time) of MPC.solve (geometry,
linearisation, OSQP matrix updates, solve, rollout, footprint verification), warm-started solves;
`osqp_solver_*`: the part of each solve inside OSQP itself (updates, warm start, ADMM).
plan timings: `plan_p95_ms` / `plan_median_ms` are CorridorPlanner.plan(image, command), the library
call the target is for: the shipped ContourDiff checkpoint samples 6 corridors from the recorded
image, then back-projection, selection and MPC (`plan_with_model`, with its stage timings; --no-model
or a missing checkpoint skips it and leaves them null). `plan_from_contours_p95_ms`: the same planner
without the model on K candidates (the label contour and K-1 jittered copies, like a sampler's
spread; `plan_from_contours`).
"""
from __future__ import annotations

import argparse
import glob
import json
import math
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import shapely

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from corridor_planner import CorridorPlanner, MPC, MPCConfig, PlannerConfig  # noqa: E402
from corridor_planner.backproject import backproject_contour  # noqa: E402
from corridor_planner.corridor import build_corridor  # noqa: E402
from corridor_planner.mpc import admissible_speed, footprint_violation  # noqa: E402
from closed_loop.versions import library_versions  # noqa: E402
from perception.camera import CameraRig  # noqa: E402
from perception.data import atomic_write_bytes  # noqa: E402

VIOLATION_TOL_M = 0.01
STEER_STATE = "own"  # closed mode: the steering state is the previous plan's ("own") or the logged one


def ensure_data(path: Path) -> None:
    if list(path.glob("ep_*.npz")):
        return
    cmd = [sys.executable, "-m", "closed_loop.collect", "--out", str(path), "--episodes", "12", "--seed", "500",
           "--workers", "1"]
    print(f"collecting {' '.join(cmd)}", file=sys.stderr)
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=sys.stderr)


def load_episodes(path: Path):
    eps = []
    for f in sorted(glob.glob(str(path / "ep_*.npz"))):
        with np.load(f, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            eps.append({"name": Path(f).stem, "rig": CameraRig.from_dict(meta["rig"]),
                        "scenario": meta["scenario"], "scenario_class": meta["scenario_class"],
                        "contour": z["contour"], "valid": z["valid"], "speed": z["ego_speed"],
                        "command": z["command"], "step": z["step"], "dt": float(meta.get("dt", 0.1)),
                        "action": z["action"], "pose": z["ego_pose"], "future": z["future_pose"], "file": f})
    return eps


def speed_probe() -> float:
    """Milliseconds for a fixed piece of work like the planner's (a Python loop and numpy calls on
    small arrays), the best of three: the state of the machine. On this project's 2-core VM it
    has varied by up to 1.7x within a session, and every time here scales with it; compare
    timings only between runs with similar probes."""
    best = float("inf")
    a = np.linspace(0.0, 1.0, 64)
    for _ in range(3):
        t = time.perf_counter()
        s = 0.0
        for i in range(200_000):
            s += i * 0.5
        for _ in range(2_000):
            s += float(np.sin(a).sum())
        best = min(best, (time.perf_counter() - t) * 1e3)
    return best


def pct(x, q):
    return float(np.percentile(np.asarray(x, dtype=float), q)) if len(x) else float("nan")


def expert_depth(ep, t: int, cor, horizon_s: float) -> float:
    """How far (m) the expert's own logged future footprint (the one the label was made of) leaves
    the corridor polygon over horizon_s: > 0 where the corridor is narrower than the path the
    expert drove (the 50-point contour's chords, rasterisation, the blind zone near the car)."""
    from perception.geometry import world_to_ego

    pose, fut = ep["pose"][t], ep["future"][t]
    n = max(1, min(len(fut), int(round(horizon_s / ep["dt"]))))
    xy = world_to_ego(fut[:n, :2], pose)
    F = np.concatenate([np.zeros((1, 3)), np.concatenate([xy, (fut[:n, 2] - pose[2])[:, None]], 1)], 0)
    return float(footprint_violation(F, cor.polygon, shapely_only=True).max())


def reference_depth(cor, v: float, target: float, u_prev: np.ndarray, cfg: MPCConfig) -> float:
    """How far (m) the reference, CasADi/ipopt on the nonlinear problem from a cold start, leaves
    the same corridor from the same state (0 where a plan inside exists and it finds one)."""
    res = MPC(cfg, "casadi").solve(cor, v, target, u_prev=u_prev)
    d = res.footprint_depth
    return float(np.max(d)) if d is not None and len(d) else float("nan")


def logged_control(ep, t: int) -> np.ndarray:
    """The logged action of frame t as an ISO control (a m/s^2, delta rad, left +)."""
    a, st = (float(x) for x in ep["action"][t])
    return np.array([a * 5.0, -st * math.pi / 4])


def run_mpc(eps, backend: str, mode: str, max_solves: int, cfg: MPCConfig):
    """Receding-horizon solves over the episodes; returns timing and footprint statistics."""
    times, cpu, iters, statuses, osqp_ms, admm = [], [], [], {}, [], []
    lateral, any_depth, overrun_flags = [], [], []
    n_unusable = n_capped = n_braked = 0
    n = 0
    bad = []
    for ep in eps:
        mpc = MPC(cfg, backend)
        prev, t_prev = None, None
        for t in range(len(ep["valid"])):
            if n >= max_solves:
                break
            if not ep["valid"][t]:
                prev = None
                continue
            g = backproject_contour(ep["rig"], ep["contour"][t])
            if not g.ok:
                prev = None
                continue
            cor = build_corridor(g.polygon)
            v_rec = max(0.0, float(ep["speed"][t]))
            elapsed = float(ep["step"][t] - ep["step"][t_prev]) * ep["dt"] if prev is not None else 0.0
            if prev is not None and elapsed > cfg.horizon * cfg.dt:
                prev = None
            if mode == "recorded" or prev is None:
                v = v_rec
                u_prev = logged_control(ep, t - 1) if t > 0 else np.zeros(2)
            else:
                v = float(np.interp(elapsed, prev.times, prev.states[:, 3]))
                k = min(int(round(elapsed / cfg.dt)), cfg.horizon - 1)
                u_prev = prev.controls[k].copy()
                if STEER_STATE == "logged":
                    u_prev[1] = logged_control(ep, t - 1)[1]
            if mode == "closed":
                v_ok = admissible_speed(cor, float(u_prev[0]), cfg)
                if v > v_ok:
                    v, n_capped = v_ok, n_capped + 1
            guess = mpc.shifted_guess(None, elapsed) if prev is not None else None
            t0, c0 = time.perf_counter(), time.thread_time()
            res = mpc.solve(cor, v, max(v_rec, 5.0), u_prev=u_prev, guess=guess)
            dt = (time.perf_counter() - t0) * 1e3
            dc = (time.thread_time() - c0) * 1e3
            statuses[res.status] = statuses.get(res.status, 0) + 1
            if guess is not None:  # warm-started solves only
                times.append(dt)
                cpu.append(dc)
                if res.info.get("osqp_ms") is not None:
                    osqp_ms.append(res.info["osqp_ms"])
                iters.append(res.iterations)
                if res.info.get("admm_iterations") is not None:
                    admm.append(res.info["admm_iterations"])
                n += 1
            prev, t_prev = res, t
            # the footprint checked again, independently of the planner's own (compiled) check: shapely
            depth = footprint_violation(res.states, cor.polygon, shapely_only=True)
            # split: stages whose front is within the corridor's usable extent vs beyond its end
            s_c, _ = cor.project(res.states[:, :2])
            inside = s_c + cfg.length_m / 2 <= cor.usable_length + 1e-6
            lat = float(depth[inside].max()) if inside.any() else 0.0
            if res.status.startswith("braking:corridor_"):
                # the corridor itself failed the checks (too short / narrow): the braking
                # trajectory is not planned in it, so it is not held against it
                n_unusable += 1
                continue
            n_braked += bool(res.info.get("braked_along_path"))
            if depth.max() > VIOLATION_TOL_M:
                bad.append({"episode": ep["name"], "frame": int(t), "status": res.status, "depth_m": round(float(depth.max()), 4),
                            "first_stage": int(np.argmax(depth > VIOLATION_TOL_M)), "speed": round(v, 2),
                            "overrun": bool(res.info.get("overrun")),
                            "expert_depth_m": round(expert_depth(ep, t, cor, cfg.horizon * cfg.dt), 4),
                            "reference_depth_m": round(reference_depth(cor, v, max(v_rec, 5.0), u_prev, cfg), 4)})
            lateral.append(lat)
            any_depth.append(float(depth.max()))
            overrun_flags.append(bool(res.info.get("overrun")))
        if n >= max_solves:
            break
    any_depth = np.asarray(any_depth)
    lateral = np.asarray(lateral)
    ovr = np.asarray(overrun_flags, bool)
    viol = any_depth > VIOLATION_TOL_M
    return {
        "solves": int(n), "median_ms": pct(times, 50), "p95_ms": pct(times, 95), "p99_ms": pct(times, 99),
        "max_ms": float(np.max(times)) if times else float("nan"),
        "solver_median_ms": pct(osqp_ms, 50), "solver_p95_ms": pct(osqp_ms, 95), "solver_p99_ms": pct(osqp_ms, 99),
        "cpu_median_ms": pct(cpu, 50), "cpu_p95_ms": pct(cpu, 95), "cpu_p99_ms": pct(cpu, 99),
        "cpu_max_ms": float(np.max(cpu)) if cpu else float("nan"),
        "iterations_median": pct(iters, 50), "iterations_p95": pct(iters, 95), "iterations_max": int(max(iters or [0])),
        # ADMM iterations of all of a solve's attempts (failed ones and the rescue included):
        # machine-independent, unlike the times
        "admm_iterations_median": pct(admm, 50), "admm_iterations_p99": pct(admm, 99),
        "admm_iterations_max": int(max(admm or [0])),
        "statuses": statuses,
        "planned_frames": int(len(any_depth)),
        "footprint_violations": int(viol.sum()),
        "footprint_violations_excluding_overrun": int((viol & ~ovr).sum()),
        "overruns": int(ovr.sum()),
        "overrun_violations": int((viol & ovr).sum()),
        "footprint_violations_lateral": int((lateral > VIOLATION_TOL_M).sum()),
        "footprint_lateral_max_depth_m": float(lateral.max()) if len(lateral) else 0.0,
        "footprint_max_depth_excluding_overrun_m": float(any_depth[~ovr].max()) if (~ovr).any() else 0.0,
        "footprint_max_depth_m": float(any_depth.max()) if len(any_depth) else 0.0,
        "speed_capped_frames": int(n_capped),
        "braked_along_path": int(n_braked),
        "unusable_corridor_brakes": int(n_unusable),
        # violations (overruns excluded) in frames whose corridor holds the expert's own future
        # footprint: those are the planner's; the others' corridors are narrower than the car's path
        "footprint_violations_where_expert_fits": int(sum(1 for b in bad if not b["overrun"]
                                                          and b["expert_depth_m"] <= VIOLATION_TOL_M)),
        # ... and in frames where the reference (CasADi, cold) plans inside the same corridor from
        # the same state: those a planner could have held
        "footprint_violations_where_reference_fits": int(sum(1 for b in bad if not b["overrun"]
                                                              and b["reference_depth_m"] <= VIOLATION_TOL_M)),
        "violating_frames": [b for b in bad if not b["overrun"]][:50],
    }


def _motion(ep, t_prev: int, t: int):
    """Pose of frame t in frame t_prev's ego frame (dx, dy, dyaw)."""
    from perception.geometry import world_to_ego

    p0, p1 = ep["pose"][t_prev], ep["pose"][t]
    d = world_to_ego(p1[None, :2], p0)[0]
    return float(d[0]), float(d[1]), float((p1[2] - p0[2] + math.pi) % (2 * math.pi) - math.pi)


def run_plans(eps, n_plans: int, K: int, seed: int = 0, model: bool = False):
    """CorridorPlanner over recorded frames (logged speed and motion). model=False:
    plan_from_contours with the label and K-1 jittered copies; model=True: plan(image) with the
    shipped ContourDiff checkpoint."""
    rng = np.random.default_rng(seed)
    totals, stages, depth, raw_depth, statuses, ovr = [], {}, [], [], {}, []
    n = 0
    for ep in eps:
        pl = CorridorPlanner(ep["rig"], PlannerConfig())
        ctx = "intersection" if ep["scenario_class"] == "intersection" else "multi_lane"
        images = None
        if model:
            with np.load(ep["file"], allow_pickle=False) as z:
                images = z["image"]
        first, t_prev = True, None
        for t in range(len(ep["valid"])):
            if n >= n_plans:
                break
            if not ep["valid"][t]:
                continue
            kw = dict(speed=float(ep["speed"][t]), target_speed=max(5.0, float(ep["speed"][t])), context=ctx)
            if t_prev is not None:
                kw.update(elapsed_s=float(ep["step"][t] - ep["step"][t_prev]) * ep["dt"], ego_motion=_motion(ep, t_prev, t))
            if model:
                p = pl.plan(images[t], int(ep["command"][t]), **kw)
            else:
                c = ep["contour"][t].astype(np.float64)
                cands = [c]
                for _ in range(K - 1):  # a sampler's spread: small shifts and scalings about the bottom centre
                    shift = rng.normal(0.0, 0.01, 2)
                    scale = 1.0 + rng.normal(0.0, 0.02)
                    cands.append((c - [0.0, 1.0]) * scale + [0.0, 1.0] + shift)
                p = pl.plan_from_contours(np.stack(cands), int(ep["command"][t]), **kw)
            t_prev = t
            statuses[p.status] = statuses.get(p.status, 0) + 1
            if not first:
                totals.append(p.timings["total"])
                for k, v in p.timings.items():
                    stages.setdefault(k, []).append(v)
                n += 1
            first = False
            # the returned trajectory against the returned polygon, checked independently (shapely)
            depth.append(float(np.max(footprint_violation(p.states, shapely.Polygon(p.corridor_ground),
                                                          shapely_only=True)))
                         if len(p.corridor_ground) >= 3 else p.footprint_depth_m)
            ovr.append(p.status == "overrun")
            if p.selected >= 0:
                cor = p.candidates[p.selected].corridor
                raw_depth.append(float(np.max(footprint_violation(p.states, cor.raw_polygon, shapely_only=True))))
        if n >= n_plans:
            break
    d = np.asarray(depth, dtype=float)
    ok = np.isfinite(d)
    viol = ok & (np.nan_to_num(d) > VIOLATION_TOL_M)
    ovr = np.asarray(ovr, bool)
    return {
        "plans": int(n), "candidates": K if not model else PlannerConfig().k,
        "plan_median_ms": pct(totals, 50), "plan_p95_ms": pct(totals, 95), "plan_p99_ms": pct(totals, 99),
        "plan_stage_median_ms": {k: round(pct(v, 50), 3) for k, v in stages.items()},
        "plan_stage_p95_ms": {k: round(pct(v, 95), 3) for k, v in stages.items()},
        "plan_statuses": statuses,
        "plan_footprint_violations": int(viol.sum()),
        "plan_footprint_violations_excluding_overrun": int((viol & ~ovr).sum()),
        "plan_overruns": int(ovr.sum()),
        "plan_footprint_max_depth_excluding_overrun_m": float(np.nan_to_num(d)[~ovr].max()) if (~ovr).any() else 0.0,
        "plan_raw_polygon_depth_p95_m": pct(raw_depth, 95),
        "plan_raw_polygon_depth_max_m": float(np.max(raw_depth)) if raw_depth else 0.0,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="/tmp/planner_data")
    ap.add_argument("--solves", type=int, default=400)
    ap.add_argument("--casadi-solves", type=int, default=200)
    ap.add_argument("--plans", type=int, default=200)
    ap.add_argument("--candidates", type=int, default=6)
    ap.add_argument("--no-model", dest="model", action="store_false",
                    help="skip plan(image) with the shipped checkpoint (plan_p95_ms is then null)")
    ap.add_argument("--model", dest="model", action="store_true", help=argparse.SUPPRESS)  # the default; kept for old commands
    ap.add_argument("--model-plans", type=int, default=100)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    data = Path(args.data)
    ensure_data(data)
    eps = load_episodes(data)
    cfg = MPCConfig()
    load0 = os.getloadavg()
    probe0 = speed_probe()
    t0 = time.perf_counter()
    osqp_closed = run_mpc(eps, "osqp", "closed", args.solves, cfg)
    osqp_rec = run_mpc(eps, "osqp", "recorded", args.solves, cfg)
    cas = run_mpc(eps, "casadi", "closed", args.casadi_solves, cfg) if args.casadi_solves > 0 else {}
    plans = run_plans(eps, args.plans, args.candidates)
    model_plans = None
    if args.model:
        from perception.policy import DEFAULT_CHECKPOINT

        if (DEFAULT_CHECKPOINT / "config.json").exists():
            model_plans = run_plans(eps, args.model_plans, args.candidates, model=True)
        else:
            model_plans = {"skipped": f"no checkpoint at {DEFAULT_CHECKPOINT}"}
    probe1 = speed_probe()
    import casadi
    import osqp

    out = {
        "osqp_median_ms": osqp_closed["median_ms"], "osqp_p95_ms": osqp_closed["p95_ms"],
        "osqp_p99_ms": osqp_closed["p99_ms"], "osqp_max_ms": osqp_closed["max_ms"],
        "osqp_cpu_median_ms": osqp_closed["cpu_median_ms"], "osqp_cpu_p95_ms": osqp_closed["cpu_p95_ms"],
        "osqp_cpu_p99_ms": osqp_closed["cpu_p99_ms"],
        # the part of each MPC.solve spent inside OSQP (matrix updates, warm start, ADMM), summed
        # over its QPs; the rest is the SQP's Python work (stage geometry, linearisation, rollout,
        # footprint verification, braking fallback)
        "osqp_solver_median_ms": osqp_closed["solver_median_ms"], "osqp_solver_p99_ms": osqp_closed["solver_p99_ms"],
        "osqp_solves": osqp_closed["solves"], "osqp_iterations_median": osqp_closed["iterations_median"],
        "osqp_admm_iterations_p99": osqp_closed["admm_iterations_p99"],
        "osqp_admm_iterations_max": osqp_closed["admm_iterations_max"],
        "casadi_median_ms": cas.get("median_ms"), "casadi_p95_ms": cas.get("p95_ms"),
        "casadi_p99_ms": cas.get("p99_ms"), "casadi_solves": cas.get("solves"),
        "footprint_violations": osqp_closed["footprint_violations"],
        "footprint_violations_excluding_overrun": osqp_closed["footprint_violations_excluding_overrun"],
        "overruns": osqp_closed["overruns"],
        "footprint_violations_where_expert_fits": osqp_closed["footprint_violations_where_expert_fits"],
        "footprint_violations_where_reference_fits": osqp_closed["footprint_violations_where_reference_fits"],
        "footprint_lateral_max_depth_m": osqp_closed["footprint_lateral_max_depth_m"],
        "speed_capped_frames": osqp_closed["speed_capped_frames"],
        "recorded_speed_footprint_violations": osqp_rec["footprint_violations"],
        "recorded_speed_footprint_violations_excluding_overrun": osqp_rec["footprint_violations_excluding_overrun"],
        "recorded_speed_overruns": osqp_rec["overruns"],
        "recorded_speed_footprint_violations_where_expert_fits": osqp_rec["footprint_violations_where_expert_fits"],
        "casadi_footprint_violations_excluding_overrun": cas.get("footprint_violations_excluding_overrun"),
        "footprint_violation_tol_m": VIOLATION_TOL_M,
        # plan(image, command) with the model: the library call of the target
        "plan_p95_ms": (model_plans or {}).get("plan_p95_ms"),
        "plan_median_ms": (model_plans or {}).get("plan_median_ms"),
        "plan_model_stage_median_ms": ((model_plans or {}).get("plan_stage_median_ms") or {}).get("model"),
        "plan_from_contours_p95_ms": plans["plan_p95_ms"], "plan_from_contours_median_ms": plans["plan_median_ms"],
        "osqp_closed_speed": osqp_closed, "osqp_recorded_speed": osqp_rec, "casadi_closed_speed": cas,
        "plan_from_contours": plans, "plan_with_model": model_plans,
        "targets": {"osqp_p99_ms": 5.0, "plan_p95_ms": 60.0, "footprint_violations_excluding_overrun": 0},
        "config": {"mpc": cfg.to_dict(), "planner": PlannerConfig().to_dict(), "data": str(data),
                   "episodes": [e["name"] for e in eps], "solves": args.solves,
                   "casadi_solves": args.casadi_solves, "plans": args.plans, "model": bool(args.model),
                   "model_plans": args.model_plans},
        "machine": {"cpus": os.cpu_count(), "loadavg_start": load0, "loadavg_end": os.getloadavg(),
                    "speed_probe_ms_start": probe0, "speed_probe_ms_end": probe1,
                    "python": platform.python_version(), "osqp": osqp.__version__,
                    "casadi": casadi.__version__, "shapely": shapely.__version__, "versions": library_versions()},
        "wall_s": time.perf_counter() - t0,
    }
    text = json.dumps(out, sort_keys=False, default=float)
    if args.out:
        atomic_write_bytes(args.out, lambda f: f.write((json.dumps(out, indent=2, default=float) + "\n").encode()))
    print(text)


if __name__ == "__main__":
    main()
