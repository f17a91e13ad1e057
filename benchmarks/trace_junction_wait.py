"""Why a ContourDiff episode waits: its planner's per-step decisions. Prints ONE JSON object.

    python benchmarks/trace_junction_wait.py --command go_straight --seed 9905 [--checkpoint CKPT] [--every 10]
                                             [--torch-threads 1] [--traffic X] [--planner-set KEY=VALUE ...]
                                             [--gap-check [--gap-crossing-speed V]]

Runs one closed-loop episode as `closed_loop.run` does (the default ContourDiff planner) and records,
for every planning call, the plan's status, the ego's speed (m/s), the yield head's decision
(`Plan.info["yield"]`: probability, stop distance m, decision) and the obstacle stop line
(`Plan.info["obstacle_stop_m"]`, m), the first planned acceleration (m/s^2), the chosen sample's
usable length, the consensus / memory cap and the departure's reach (`Plan.info["stop_cap_m"]`,
`["departure_m"]`, m) and every candidate's usable length (m). Output: the episode's outcome and steps, per-status counts,
the steps held by each yield decision, the longest run of "yield" decisions, and every
`--every`-th step's row.

--gap-check: beside the yield decision, the privileged gap check of the oracle planner
(closed_loop.oracle: the other vehicles' predicted sweeps against the command's route) at the same
step: `gap_check` "wait" (with `gap_wait_m`, how far ahead of the ego's centre it would stop) or
"go", and the oracle corridor's cut (`gap_cut`: "predicted", the gap check's wait; "footprint", a
vehicle in the route's lanes now, before which the oracle stops; None: uncut) at `gap_cut_m`. Only a probe: it sees the simulator's state, and the ego drives on the model's decisions
alone. The output then also counts the calls on which the model lets the ego go or keep going while
the gap check says wait (`head_go_while_gap_waits`) and lists every resume from a wait (`resumes`:
the step, the probability and the gap check there, and how many steps later the gap check first
said go), and how many calls before the episode's end the gap check last said wait
(`gap_go_streak_at_end`, with the ego's mean speed since, `speed_since_last_wait_mps`).
--gap-crossing-speed V: the probe's gap check assumes the ego crosses at no more than V m/s
(`OracleConfig.crossing_speed_mps`, as `collect --yield-label-crossing-speed`) instead of
accelerating towards the scenario's cruise speed.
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
          overrides: tuple[str, ...] = (), traffic: float = 1.0,
          gap_check: bool = False, gap_crossing_speed: float | None = None) -> tuple[dict, list[dict]]:
    """-> (the episode record, one row per planning call). gap_check: each row also holds the
    oracle's gap check at that step (the module docstring), made with
    OracleConfig(crossing_speed_mps=gap_crossing_speed)."""
    import closed_loop.planners as cpl
    from closed_loop.oracle import CorridorOracle, OracleConfig

    rows: list[dict] = []
    orig = cpm.CorridorPlanner.plan
    gap: dict = {}
    orig_reset, orig_act = cpl.ContourDiffPlanner._reset, cpl.ContourDiffPlanner._act

    def reset(self, env):
        orig_reset(self, env)
        self._trace_gap = CorridorOracle(env, self.command, self.scenario,
                                         OracleConfig(crossing_speed_mps=gap_crossing_speed))

    def act(self, env, frame):
        cor = self._trace_gap.corridor(env)  # the state the model decides on, before it acts
        gap["cut"] = (cor.cut_kind or None, float(cor.length_ahead) if cor.cut_kind else None)
        return orig_act(self, env, frame)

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
        if gap_check:
            seen = "cut" in gap  # the probe ran before this call
            kind, at_m = gap.pop("cut", (None, None))
            wait = kind == "predicted"  # the gap check's wait: a predicted conflict cuts the route
            rows[-1].update(gap_check=("wait" if wait else "go") if seen else None,
                            gap_wait_m=at_m if wait else None, gap_cut=kind, gap_cut_m=at_m)
        return p

    cpm.CorridorPlanner.plan = plan
    if gap_check:
        cpl.ContourDiffPlanner._reset, cpl.ContourDiffPlanner._act = reset, act
    try:
        rec = run_episode(EpisodeConfig(command=command, seed=seed, planner="contourdiff", checkpoint=checkpoint,
                                        planner_overrides=tuple(overrides), traffic=float(traffic)))
    finally:
        cpm.CorridorPlanner.plan = orig
        cpl.ContourDiffPlanner._reset, cpl.ContourDiffPlanner._act = orig_reset, orig_act
    return rec, rows


def gap_summary(rows: list[dict]) -> dict:
    """From rows with a gap check: the calls on which the model goes (or keeps going) while the gap
    check waits, and every resume from a wait ("yield" / "hold" -> "go") with the gap check there."""
    moving = ("go", "going")
    against = sum(1 for r in rows if r.get("yield_decision") in moving and r.get("gap_check") == "wait")
    resumes = []
    for i in range(1, len(rows)):
        if rows[i].get("yield_decision") == "go" and rows[i - 1].get("yield_decision") in ("yield", "hold"):
            later = next((j - i for j in range(i, len(rows)) if rows[j].get("gap_check") == "go"), None)
            resumes.append({"step": i, "yield_prob": rows[i].get("yield_prob"), "gap_check": rows[i].get("gap_check"),
                            "gap_go_after_steps": later})
    streak = 0
    for r in reversed(rows):
        if r.get("gap_check") != "go":
            break
        streak += 1
    since = [r["speed_mps"] for r in rows[len(rows) - streak:] if r.get("speed_mps") is not None]
    return {"head_go_while_gap_waits": against, "resumes": resumes, "gap_go_streak_at_end": streak,
            "speed_since_last_wait_mps": float(sum(since) / len(since)) if since else None}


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
    ap.add_argument("--gap-check", action="store_true",
                    help="also the oracle's privileged gap check per step, and where the model goes against it")
    ap.add_argument("--gap-crossing-speed", type=float, default=None, metavar="V",
                    help="the probe's gap check assumes the ego crosses at no more than V m/s (default: its cruise speed)")
    args = ap.parse_args(argv)
    from closed_loop.run import set_torch_threads

    set_torch_threads(args.torch_threads)
    if args.gap_crossing_speed is not None and not (args.gap_check and args.gap_crossing_speed > 0):
        ap.error("--gap-crossing-speed needs --gap-check and a speed > 0 m/s")
    rec, rows = trace(args.command, args.seed, args.checkpoint, tuple(args.planner_set), args.traffic, args.gap_check,
                      args.gap_crossing_speed)
    status, decisions, run, longest = {}, {}, 0, 0
    for r in rows:
        status[r["status"]] = status.get(r["status"], 0) + 1
        d = r["yield_decision"]
        decisions[str(d)] = decisions.get(str(d), 0) + 1
        run = run + 1 if d == "yield" else 0
        longest = max(longest, run)
    out = {"command": args.command, "seed": args.seed, "checkpoint": args.checkpoint or "shipped",
           "torch_threads": args.torch_threads, "planner_overrides": list(args.planner_set),
           "traffic": args.traffic, "gap_crossing_speed_mps": args.gap_crossing_speed,
           "outcome": rec["outcome"], "steps": rec["steps"], "statuses": status, "yield_decisions": decisions,
           "longest_yield_run_steps": longest,
           **(gap_summary(rows) if args.gap_check else {}),
           "rows": [{"step": i, **r} for i, r in enumerate(rows) if i % max(1, args.every) == 0]}
    print(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
