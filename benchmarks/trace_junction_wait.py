"""Why a ContourDiff episode waits: its planner's per-step decisions. Prints ONE JSON object.

    python benchmarks/trace_junction_wait.py --command go_straight --seed 9905 [--checkpoint CKPT] [--every 10]
                                             [--torch-threads 1]

Runs one closed-loop episode as `closed_loop.run` does (the default ContourDiff planner) and records,
for every planning call, the plan's status, the ego's speed (m/s), the yield head's decision
(`Plan.info["yield"]`: probability, stop distance m, decision) and the obstacle stop line
(`Plan.info["obstacle_stop_m"]`, m). Output: the episode's outcome and steps, per-status counts,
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


def trace(command: str, seed: int, checkpoint: str | None = None) -> tuple[dict, list[dict]]:
    """-> (the episode record, one row per planning call)."""
    rows: list[dict] = []
    orig = cpm.CorridorPlanner.plan

    def plan(self, *a, **k):
        p = orig(self, *a, **k)
        y = p.info.get("yield") or {}
        rows.append({"status": p.status, "speed_mps": k.get("speed"),
                     "yield_prob": y.get("prob"), "yield_stop_m": y.get("stop_m"), "yield_decision": y.get("decision"),
                     "obstacle_stop_m": p.info.get("obstacle_stop_m")})
        return p

    cpm.CorridorPlanner.plan = plan
    try:
        rec = run_episode(EpisodeConfig(command=command, seed=seed, planner="contourdiff", checkpoint=checkpoint))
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
    args = ap.parse_args(argv)
    from closed_loop.run import set_torch_threads

    set_torch_threads(args.torch_threads)
    rec, rows = trace(args.command, args.seed, args.checkpoint)
    status, decisions, run, longest = {}, {}, 0, 0
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
        d = r["yield_decision"]
        decisions[str(d)] = decisions.get(str(d), 0) + 1
        run = run + 1 if d == "yield" else 0
        longest = max(longest, run)
    out = {"command": args.command, "seed": args.seed, "checkpoint": args.checkpoint or "shipped",
           "torch_threads": args.torch_threads,
           "outcome": rec["outcome"], "steps": rec["steps"], "statuses": status, "yield_decisions": decisions,
           "longest_yield_run_steps": longest,
           "rows": [{"step": i, **r} for i, r in enumerate(rows) if i % max(1, args.every) == 0]}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
