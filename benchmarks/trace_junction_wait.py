"""Why a ContourDiff episode waits: its planner's per-step decisions. Prints ONE JSON object.

    python benchmarks/trace_junction_wait.py --command go_straight --seed 9905 [--checkpoint CKPT] [--every 10]
                                             [--torch-threads 1] [--traffic X] [--planner-set KEY=VALUE ...]

Runs one closed-loop episode as `closed_loop.run` does (the default ContourDiff planner) and records,
for every planning call, the plan's status, the ego's speed (m/s), the yield head's decision
(`Plan.info["yield"]`: probability, stop distance m, decision) and the obstacle stop line
(`Plan.info["obstacle_stop_m"]`, m), the first planned acceleration (m/s^2), the chosen sample's
usable length, the consensus / memory cap and the departure's reach (`Plan.info["stop_cap_m"]`,
`["departure_m"]`, m) and every candidate's usable length (m). Output: the episode's outcome and steps, per-status counts,
the steps held by each yield decision, the longest run of "yield" decisions, and every
`--every`-th step's row.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import corridor_planner.planner as cpm  # noqa: E402
from closed_loop.run import EpisodeConfig, run_episode  # noqa: E402


def trace(command: str, seed: int, checkpoint: str | None = None,
          overrides: tuple[str, ...] = (), traffic: float = 1.0) -> tuple[dict, list[dict]]:
    """-> (the episode record, one row per planning call)."""
    rows: list[dict] = []
    orig = cpm.CorridorPlanner.plan

    def plan(self, *a, **k):
        p = orig(self, *a, **k)
        y = p.info.get("yield") or {}
        sel = p.candidates[p.selected] if p.selected >= 0 else None
        rows.append({"status": p.status, "speed_mps": k.get("speed"),
                     "yield_prob": y.get("prob"), "yield_stop_m": y.get("stop_m"), "yield_decision": y.get("decision"),
                     "obstacle_stop_m": p.info.get("obstacle_stop_m"),
                     "accel_mps2": float(p.controls[0, 0]),
                     "own_length_m": None if sel is None else sel.features.get("usable_length_m"),
                     "stop_cap_m": p.info.get("stop_cap_m"), "departure_m": p.info.get("departure_m"),
                     "candidate_lengths_m": [c.features.get("usable_length_m") for c in p.candidates]})
        return p

    cpm.CorridorPlanner.plan = plan
    try:
        rec = run_episode(EpisodeConfig(command=command, seed=seed, planner="contourdiff", checkpoint=checkpoint,
                                        planner_overrides=tuple(overrides), traffic=float(traffic)))
    finally:
        cpm.CorridorPlanner.plan = orig
    return rec, rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--command", default="go_straight")
    ap.add_argument("--seed", type=int, default=9905)
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--every", type=int, default=10)
    ap.add_argument("--torch-threads", type=int, default=1, help="as closed_loop.benchmark's default (outcomes depend on it)")
    ap.add_argument("--traffic", type=float, default=1.0, help="traffic density scale, as in closed_loop.run")
    ap.add_argument("--planner-set", action="append", default=[], metavar="KEY=VALUE",
                    help="corridor_planner.PlannerConfig override, as in closed_loop.run (repeatable)")
    args = ap.parse_args(argv)
    from closed_loop.run import set_torch_threads

    set_torch_threads(args.torch_threads)
    rec, rows = trace(args.command, args.seed, args.checkpoint, tuple(args.planner_set), args.traffic)
    status, decisions, run, longest = {}, {}, 0, 0
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
        d = r["yield_decision"]
        decisions[str(d)] = decisions.get(str(d), 0) + 1
        run = run + 1 if d == "yield" else 0
        longest = max(longest, run)
    out = {"command": args.command, "seed": args.seed, "checkpoint": args.checkpoint or "shipped",
           "torch_threads": args.torch_threads, "planner_overrides": list(args.planner_set),
           "traffic": args.traffic,
           "outcome": rec["outcome"], "steps": rec["steps"], "statuses": status, "yield_decisions": decisions,
           "longest_yield_run_steps": longest,
           "rows": [{"step": i, **r} for i, r in enumerate(rows) if i % max(1, args.every) == 0]}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
