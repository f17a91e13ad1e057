"""Benchmark the rule-based expert: collision / success rates and cost per step, per command.

    python benchmarks/bench_expert.py [--episodes N] [--seed S] [--traffic X] [--commands a,b]
                                      [--workers W] [--out result.json]

Runs N episodes per command (seeds S .. S+N-1; the scenario of a follow_lane episode is chosen by
its seed, see ``closed_loop.scenarios.scenario_for_command``) and prints ONE JSON object to
stdout: per command {episodes, collisions, collision_rate (+ 95 % Wilson interval),
success_rate, timeouts, mean_steps, mean_ms_per_step, ...} plus the config. A tqdm progress
bar goes to stderr. ``mean_ms_per_step`` is wall time per policy step, expert + ``env.step``
(``mean_ms_expert_per_step``: the expert alone), weighted by steps; with ``--workers`` > 1 the
processes share the cores, so take timings from ``--workers 1``.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tqdm import tqdm  # noqa: E402

from closed_loop.workers import exit_with_parent  # noqa: E402
from perception.commands import COMMANDS, command_name  # noqa: E402
from perception.data import atomic_write_bytes  # noqa: E402


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % Wilson score interval of a rate k / n."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, centre - half), min(1.0, centre + half))


def _episode(args: tuple[str, int, float]) -> dict:
    command, seed, traffic = args
    from closed_loop.expert import rollout
    from closed_loop.scenarios import scenario_for_command

    sc = scenario_for_command(command, seed)
    r = rollout(sc, command, seed, traffic)
    return {"command": command, "seed": seed, "scenario": sc.name, "steps": r.steps, "crashed": r.crashed,
            "success": r.success, "timeout": r.timeout, "ms_per_step": r.ms_per_step,
            "ms_expert_per_step": r.ms_expert_per_step}


def summarize(rows: list[dict]) -> dict:
    n = len(rows)
    k = sum(r["crashed"] for r in rows)
    s = sum(r["success"] for r in rows)
    out = {
        "episodes": n,
        "collisions": k,
        "collision_rate": k / n if n else None,
        "collision_rate_wilson95": wilson(k, n),
        "no_collision_rate": 1 - k / n if n else None,
        "success_rate": s / n if n else None,
        "success_rate_wilson95": wilson(s, n),
        "timeouts": sum(r["timeout"] for r in rows),
        "mean_steps": sum(r["steps"] for r in rows) / n if n else None,
        "mean_steps_success": (sum(r["steps"] for r in rows if r["success"]) / s) if s else None,
        "max_steps_success": max((r["steps"] for r in rows if r["success"]), default=None),
        "mean_ms_per_step": sum(r["ms_per_step"] * r["steps"] for r in rows) / max(sum(r["steps"] for r in rows), 1),
        "mean_ms_expert_per_step": (sum(r["ms_expert_per_step"] * r["steps"] for r in rows)
                                    / max(sum(r["steps"] for r in rows), 1)),
        "scenarios": {name: sum(r["scenario"] == name for r in rows) for name in sorted({r["scenario"] for r in rows})},
        "crashed_seeds": [r["seed"] for r in rows if r["crashed"]],
        "timeout_seeds": [r["seed"] for r in rows if r["timeout"]],
    }
    return out


def main(argv: list[str] | None = None) -> dict:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=20, help="episodes per command")
    p.add_argument("--seed", type=int, default=0, help="first seed")
    p.add_argument("--traffic", type=float, default=1.0, help="traffic density scale (1 = scenario default)")
    p.add_argument("--commands", default=",".join(COMMANDS), help="comma-separated names or ids")
    p.add_argument("--workers", type=int, default=1, help="processes (timings are per process)")
    p.add_argument("--out", type=Path, default=None, help="also write the JSON here")
    a = p.parse_args(argv)
    commands = [command_name(c.strip()) for c in a.commands.split(",") if c.strip()]
    jobs = [(c, a.seed + i, a.traffic) for c in commands for i in range(a.episodes)]

    from closed_loop.expert import ExpertConfig
    from closed_loop.scenarios import SCENARIOS

    t0 = time.perf_counter()
    rows: list[dict] = []
    with tqdm(total=len(jobs), file=sys.stderr, desc="expert episodes") as bar:
        if a.workers > 1:
            with ProcessPoolExecutor(a.workers, initializer=exit_with_parent) as ex:
                for r in ex.map(_episode, jobs, chunksize=1):
                    rows.append(r)
                    bar.update()
        else:
            for j in jobs:
                rows.append(_episode(j))
                bar.update()
    result = {
        "benchmark": "bench_expert",
        "config": {
            "episodes_per_command": a.episodes, "first_seed": a.seed, "traffic": a.traffic, "workers": a.workers,
            "commands": commands,
            "scenarios": {k: {f: v for f, v in asdict(s).items()} for k, s in SCENARIOS.items()},
            "expert": asdict(ExpertConfig()),
            "python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
        },
        "per_command": {c: summarize([r for r in rows if r["command"] == c]) for c in commands},
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    text = json.dumps(result, indent=1, default=str)
    print(text)
    if a.out:
        atomic_write_bytes(a.out, lambda f: f.write(text.encode()))
    return result


if __name__ == "__main__":
    main()
