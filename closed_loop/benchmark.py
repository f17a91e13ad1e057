"""The closed-loop safety benchmark: planners x commands x seeds (x fault settings).

    python -m closed_loop.benchmark --commands all --seeds 1000:1020 --planners contourdiff,oracle,lane,expert
                                    --workers 2 --json OUT.json [--traffic X] [--shard i/n]
                                    [--faults none blank:0.1 noise:8,pitch:2 ...] [--checkpoint DIR]
                                    [--max-steps N] [--keep-crashed]
    python -m closed_loop.benchmark --merge a.json b.json ... --json OUT.json

Seeds: "A:B" is A, A+1, ..., B-1 (Python's range); "A" one seed; "A,B,C" a list. Each fault
setting is one argument (its faults joined by commas, closed_loop.faults); "none" is the clean run.
Every (fault setting, planner, command, seed) is one episode (closed_loop.run.run_episode); the list
is ordered and `--shard i/n` (0 <= i < n) takes every n-th episode starting at the i-th, so shards
are disjoint and together cover the list; `--merge` recomputes every figure from the episode
records of several outputs (duplicates, e.g. an episode in two files, count once).

OUT.json: `config`, `results.<planner>.<command>` (the clean setting, or the first one given) with
episodes, collision_rate, offroad_rate, success_rate (+ `_ci95` Wilson intervals and counts),
latency_p50_ms / latency_p95_ms (pooled over all steps), fallbacks, progress, jerk, min TTC;
`results_by_fault.<setting>.<planner>.<command>` for every setting; `episodes` (one record each).
Beside it: OUT.md (Markdown tables) and OUT_rates.png, OUT_latency.png (and OUT_faults.png).

Rates: collision = the ego crashed (highway-env's `crashed`; split into rear-ended and front/side);
off-road = a corner of its footprint left the road in some step; success = the command was
completed (closed_loop.scenarios.command_completed) without a collision. Latency: wall clock per
planner call, so it depends on the machine and its load (reported with the CPU model).

World: crashed traffic is towed away after the scenario's `tow_crashed_after_s` (5 s;
closed_loop.scenarios.TowCrashedTraffic) so that two traffic cars that crashed into each other do
not block a junction for good; `--keep-crashed` keeps highway-env's own world. Each episode record
says which (`config.tow_crashed_after_s`, null: kept) and how many cars were towed.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from pathlib import Path

import numpy as np

from closed_loop.faults import fault_label, parse_faults
from closed_loop.metrics import wilson_interval
from closed_loop.planners import PLANNERS, YIELD_SOURCE_CHOICES
from closed_loop.scenarios import SCENARIOS
from perception.commands import COMMANDS, command_name
from perception.data import atomic_write_bytes

__all__ = ["parse_seeds", "parse_shard", "episode_list", "aggregate", "aggregate_group", "write_outputs",
           "merge", "main"]

RATE_FIELDS = ("collision", "offroad", "success")


# ----------------------------------------------------------------------------------------------
# the episode list
# ----------------------------------------------------------------------------------------------
def parse_seeds(spec: str) -> list[int]:
    spec = str(spec).strip()
    try:
        if ":" in spec:
            a, b = spec.split(":", 1)
            a, b = int(a), int(b)
            if b <= a:
                raise ValueError
            return list(range(a, b))
        return [int(x) for x in spec.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--seeds {spec!r}: expected A:B (A..B-1, B > A), a seed, or a comma list") from None


def parse_shard(spec: str | None) -> tuple[int, int]:
    if not spec:
        return 0, 1
    try:
        i, n = (int(x) for x in spec.split("/"))
    except ValueError:
        raise ValueError(f"--shard {spec!r}: expected i/n, e.g. 0/4") from None
    if n < 1 or not 0 <= i < n:
        raise ValueError(f"--shard {spec!r}: need 0 <= i < n")
    return i, n


def parse_list(values, allowed, what: str) -> list[str]:
    out: list[str] = []
    for v in values or []:
        for x in str(v).split(","):
            x = x.strip()
            if not x:
                continue
            if x == "all":
                out.extend(a for a in allowed if a not in out)
                continue
            if what == "command":
                x = command_name(x)
            elif x not in allowed:
                raise ValueError(f"unknown {what} {x!r}; expected one of: {', '.join(allowed)}")
            if x not in out:
                out.append(x)
    return out


def episode_list(planners, commands, seeds, fault_settings) -> list[tuple[str, str, str, int]]:
    """(fault setting, planner, command, seed) in a fixed order."""
    return [(f, p, c, s) for f in fault_settings for p in planners for c in commands for s in seeds]


def episode_key(rec: dict) -> tuple:
    c = rec["config"]
    return (c["faults"], c["planner"], c["command"], int(c["seed"]), float(c["traffic"]), c.get("max_steps"),
            tuple(c.get("planner_overrides") or ()), c.get("tow_crashed_after_s"))


# ----------------------------------------------------------------------------------------------
# workers
# ----------------------------------------------------------------------------------------------
_PLANNERS: dict = {}


def _init_worker(threads: int) -> None:
    from closed_loop.workers import exit_with_parent

    exit_with_parent()  # a killed benchmark leaves no worker running on
    if threads >= 1:
        from closed_loop.run import set_torch_threads

        set_torch_threads(threads)


def _run_job(job: tuple, traffic: float, checkpoint: str | None, max_steps: int | None,
             cd_options: dict | None = None, planner_overrides: tuple[str, ...] = (),
             keep_crashed: bool = False) -> dict:
    from closed_loop.planners import make_planner
    from closed_loop.run import MPC_PLANNERS, EpisodeConfig, planner_config_options, run_episode

    faults, planner, command, seed = job
    overrides = tuple(planner_overrides) if planner in MPC_PLANNERS else ()
    key = (planner, checkpoint, overrides)
    if key not in _PLANNERS:
        kw = dict(cd_options or {}) if planner == "contourdiff" else {}
        kw.update(planner_config_options(planner, overrides))
        _PLANNERS[key] = make_planner(planner, checkpoint=checkpoint, **kw)
    cfg = EpisodeConfig(command=command, seed=seed, planner=planner, traffic=traffic, faults=faults,
                        max_steps=max_steps, checkpoint=checkpoint, planner_overrides=overrides,
                        keep_crashed=keep_crashed)
    try:
        return run_episode(cfg, _PLANNERS[key])
    except Exception as e:  # noqa: BLE001 - the harness itself failed: record it, keep going
        import traceback

        return {"config": {**cfg.to_dict(), "faults": fault_label(faults)}, "error": f"{type(e).__name__}: {e}",
                "traceback": traceback.format_exc()[-2000:]}


# ----------------------------------------------------------------------------------------------
# aggregation
# ----------------------------------------------------------------------------------------------
def _rate(k: int, n: int) -> dict:
    lo, hi = wilson_interval(k, n)
    return {"rate": (k / n) if n else None, "count": k, "ci95": [lo, hi]}


def _mean(xs) -> float | None:
    xs = [x for x in xs if x is not None and math.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def aggregate_group(records: list[dict]) -> dict:
    """Figures of a group of episode records (one planner and command, or pooled)."""
    ok = [r for r in records if "error" not in r]
    n = len(ok)
    out: dict = {"episodes": n, "harness_errors": len(records) - n}
    flags = {"collision": [r["collision"] for r in ok], "offroad": [r["offroad"] for r in ok],
             "success": [r["command_completed"] for r in ok],
             "rear_ended": [r.get("collision_kind") == "rear_ended" for r in ok],
             "timeout": [r["outcome"] in ("timeout", "step_limit") for r in ok]}
    for name, v in flags.items():
        r = _rate(int(sum(v)), n)
        out[f"{name}_rate"] = r["rate"]
        out[f"{name}_count"] = r["count"]
        out[f"{name}_rate_ci95"] = r["ci95"]
    lat = np.concatenate([np.asarray(r.get("latencies_ms", []), dtype=np.float64) for r in ok]) if ok else np.zeros(0)
    lat = lat[np.isfinite(lat)]
    out["latency_p50_ms"] = float(np.percentile(lat, 50)) if len(lat) else None
    out["latency_p95_ms"] = float(np.percentile(lat, 95)) if len(lat) else None
    out["latency_max_ms"] = float(lat.max()) if len(lat) else None
    steps = int(sum(r["steps"] for r in ok))
    fb = int(sum(r["fallbacks"] for r in ok))
    reasons: dict[str, int] = {}
    for r in ok:
        for k, v in r["fallback_reasons"].items():
            reasons[k] = reasons.get(k, 0) + v
    out["steps"] = steps
    out["fallbacks"] = fb
    out["fallback_step_rate"] = fb / steps if steps else None
    out["episodes_with_fallback"] = int(sum(r["fallbacks"] > 0 for r in ok))
    out["fallback_reasons"] = dict(sorted(reasons.items(), key=lambda kv: -kv[1]))
    out["progress_m_mean"] = _mean(r["progress_m"] for r in ok)
    out["mean_speed_mps"] = _mean(r["mean_speed_mps"] for r in ok)
    out["jerk_rms_mps3_mean"] = _mean(r["jerk_rms_mps3"] for r in ok)
    ttc = [r["min_ttc_s"] for r in ok if r["min_ttc_s"] is not None]
    out["min_ttc_s_median"] = float(np.median(ttc)) if ttc else None
    out["min_ttc_s_min"] = float(np.min(ttc)) if ttc else None
    out["min_ttc_below_1s_rate"] = (sum(t < 1.0 for t in ttc) / n) if n else None
    out["sim_time_s_mean"] = _mean(r["sim_time_s"] for r in ok)
    return out


def aggregate(records: list[dict]) -> dict:
    """{fault setting: {planner: {command | "all": figures}}}."""
    groups: dict = {}
    for r in records:
        c = r["config"]
        groups.setdefault(c["faults"], {}).setdefault(c["planner"], {}).setdefault(c["command"], []).append(r)
    out: dict = {}
    for f, by_p in groups.items():
        out[f] = {}
        for p, by_c in by_p.items():
            cmds = [c for c in COMMANDS if c in by_c]
            out[f][p] = {c: aggregate_group(by_c[c]) for c in cmds}
            out[f][p]["all"] = aggregate_group([r for c in cmds for r in by_c[c]])
    return out


# ----------------------------------------------------------------------------------------------
# outputs
# ----------------------------------------------------------------------------------------------
def _fmt_rate(g: dict, name: str) -> str:
    r, (lo, hi) = g[f"{name}_rate"], g[f"{name}_rate_ci95"]
    return "-" if r is None else f"{100 * r:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def _f(x, spec=".1f") -> str:
    return "-" if x is None else format(x, spec)


def markdown(by_fault: dict, config: dict) -> str:
    lines = ["# Closed-loop benchmark", "",
             f"Command: `{config.get('command_line', '')}`", "",
             f"Traffic {config.get('traffic')}, seeds {config.get('seeds_spec')}, machine: {config.get('machine', {}).get('cpu', '')}. "
             "Rates in % with 95 % Wilson intervals; latency = wall-clock ms per planner call, pooled over all steps.", ""]
    for f, by_p in by_fault.items():
        lines += [f"## Faults: {f}", "",
                  "| planner | command | episodes | collision % | off-road % | success % | latency p50 / p95 ms | fallback steps | progress m | jerk rms | min TTC median s |",
                  "|---|---|---:|---|---|---|---|---:|---:|---:|---:|"]
        for p, by_c in by_p.items():
            for c, g in by_c.items():
                name = f"**{c}**" if c == "all" else c
                lines.append(f"| {p} | {name} | {g['episodes']} | {_fmt_rate(g, 'collision')} | {_fmt_rate(g, 'offroad')} | "
                             f"{_fmt_rate(g, 'success')} | {_f(g['latency_p50_ms'])} / {_f(g['latency_p95_ms'])} | "
                             f"{g['fallbacks']} ({_f(100 * g['fallback_step_rate'] if g['fallback_step_rate'] is not None else None)} %) | "
                             f"{_f(g['progress_m_mean'])} | {_f(g['jerk_rms_mps3_mean'])} | {_f(g['min_ttc_s_median'], '.2f')} |")
        lines.append("")
        reasons = {(p, c): g["fallback_reasons"] for p, by_c in by_p.items() for c, g in by_c.items()
                   if c == "all" and g["fallback_reasons"]}
        if reasons:
            lines += ["Fallback reasons (all commands):", ""]
            for (p, _), r in reasons.items():
                lines.append(f"- {p}: " + ", ".join(f"{k} x{v}" for k, v in r.items()))
            lines.append("")
    return "\n".join(lines) + "\n"


def plots(by_fault: dict, base: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []

    def save(fig, suffix: str) -> None:
        fig.tight_layout()
        path = str(base.with_name(base.stem + suffix))
        atomic_write_bytes(path, lambda f: fig.savefig(f, dpi=100, format="png"))
        plt.close(fig)
        written.append(path)

    first = next(iter(by_fault))
    by_p = by_fault[first]
    planners = list(by_p)
    cmds = [c for c in [*COMMANDS, "all"] if any(c in by_p[p] for p in planners)]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    w = 0.8 / max(len(planners), 1)
    x = np.arange(len(cmds))
    for ax, name in zip(axes, RATE_FIELDS):
        for i, p in enumerate(planners):
            vals, lo, hi = [], [], []
            for c in cmds:
                g = by_p[p].get(c)
                r = g[f"{name}_rate"] if g else None
                ci = g[f"{name}_rate_ci95"] if g else [0, 0]
                vals.append(np.nan if r is None else 100 * r)
                lo.append(0 if r is None else max(0.0, 100 * (r - ci[0])))
                hi.append(0 if r is None else max(0.0, 100 * (ci[1] - r)))
            ax.bar(x + (i - (len(planners) - 1) / 2) * w, vals, w, yerr=[lo, hi], capsize=2, label=p)
        ax.set_xticks(x)
        ax.set_xticklabels(cmds, rotation=30, ha="right", fontsize=8)
        ax.set_ylabel(f"{name} rate [%]")
        ax.set_ylim(0, 105)
        ax.set_title(f"{name} (faults: {first})")
    axes[0].legend(fontsize=8)
    save(fig, "_rates.png")

    fig, ax = plt.subplots(figsize=(8, 4))
    for i, p in enumerate(planners):
        v = [by_p[p].get(c, {}).get("latency_p95_ms") for c in cmds]
        ax.bar(x + (i - (len(planners) - 1) / 2) * w, [np.nan if y is None else y for y in v], w, label=p)
    ax.axhline(100.0, color="r", ls="--", lw=1, label="100 ms")
    ax.set_xticks(x)
    ax.set_xticklabels(cmds, rotation=30, ha="right", fontsize=8)
    ax.set_ylabel("planner latency p95 [ms]")
    ax.legend(fontsize=8)
    save(fig, "_latency.png")

    if len(by_fault) > 1:
        faults = list(by_fault)
        all_p = sorted({p for f in faults for p in by_fault[f]}, key=lambda p: PLANNERS.index(p) if p in PLANNERS else 99)
        fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
        xf = np.arange(len(faults))
        wf = 0.8 / max(len(all_p), 1)
        for ax, name in zip(axes, ("collision", "success")):
            for i, p in enumerate(all_p):
                v = [by_fault[f].get(p, {}).get("all", {}).get(f"{name}_rate") for f in faults]
                ax.bar(xf + (i - (len(all_p) - 1) / 2) * wf, [np.nan if y is None else 100 * y for y in v], wf, label=p)
            ax.set_xticks(xf)
            ax.set_xticklabels(faults, rotation=30, ha="right", fontsize=8)
            ax.set_ylabel(f"{name} rate [%] (all commands)")
            ax.set_ylim(0, 105)
        axes[0].legend(fontsize=8)
        save(fig, "_faults.png")
    return written



def write_outputs(records: list[dict], config: dict, out: str | Path, make_plots: bool = True) -> dict:
    """Aggregate, write OUT.json, OUT.md and the plots; returns the JSON document."""
    out = Path(out)
    by_fault = aggregate(records)
    settings = list(by_fault)
    main_setting = "none" if "none" in by_fault else (settings[0] if settings else "none")
    doc = {
        "config": {**config, "results_fault_setting": main_setting},
        "results": by_fault.get(main_setting, {}),
        "results_by_fault": by_fault,
        "harness_errors": [r for r in records if "error" in r][:20],
        "episodes": records,
    }
    text = json.dumps(doc, indent=1, allow_nan=False, default=_default)
    atomic_write_bytes(out, lambda f: f.write(text.encode()))
    md = markdown(by_fault, doc["config"])
    atomic_write_bytes(out.with_suffix(".md"), lambda f: f.write(md.encode()))
    if make_plots and by_fault:
        doc["config"]["plots"] = plots(by_fault, out)
    return doc


def _default(x):
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def merge(paths: list[str]) -> tuple[list[dict], dict]:
    """Episode records of several benchmark outputs (deduplicated) and a merged config."""
    seen: dict = {}
    configs = []
    for p in paths:
        doc = json.loads(Path(p).read_text())
        if "episodes" not in doc:
            raise ValueError(f"{p} is not a benchmark output (no 'episodes')")
        configs.append(doc.get("config", {}))
        for r in doc["episodes"]:
            seen.setdefault(episode_key(r), r)
    traffics = {c.get("traffic") for c in configs}
    if len(traffics) > 1:
        raise ValueError(f"cannot merge outputs with different --traffic: {sorted(map(str, traffics))}")
    tows = {bool(c.get("keep_crashed", True)) for c in configs}  # outputs before towing kept them
    if len(tows) > 1:
        raise ValueError("cannot merge outputs with and without --keep-crashed (towed and kept crashed traffic)")
    cfg = dict(configs[0]) if configs else {}
    cfg.pop("shard", None)
    cfg["merged_from"] = [str(p) for p in paths]
    cfg["shards"] = [c.get("shard") for c in configs]
    records = sorted(seen.values(), key=lambda r: (str(episode_key(r)[0]), *episode_key(r)[1:4]))
    return records, cfg


def _machine() -> dict:
    cpu = platform.processor() or ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        load = os.getloadavg()
    except OSError:
        load = None
    try:  # the vector unit torch's own kernels use (oneDNN picks its kernels by the same features)
        import torch

        isa = torch.backends.cpu.get_cpu_capability()
    except (ImportError, AttributeError):
        isa = None
    return {"cpu": cpu, "cores": os.cpu_count(), "cpu_capability": isa, "loadavg_at_start": load,
            "python": platform.python_version()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m closed_loop.benchmark", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--commands", nargs="+", default=["all"], help=f"'all' or names from {', '.join(COMMANDS)}")
    ap.add_argument("--seeds", default="0:10", help="A:B (A..B-1), a seed, or a comma list")
    ap.add_argument("--planners", nargs="+", default=["oracle"], help=f"from {', '.join(PLANNERS)} (or 'all')")
    ap.add_argument("--faults", nargs="+", default=["none"], help="fault settings, one per argument (closed_loop.faults)")
    ap.add_argument("--traffic", type=float, default=1.0)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--shard", default=None, help="i/n: run every n-th episode from the i-th")
    ap.add_argument("--checkpoint", default=None, help="ContourDiff checkpoint (default: the shipped one)")
    ap.add_argument("--max-steps", type=int, default=None, help="cap every episode at this many steps")
    ap.add_argument("--keep-crashed", action="store_true",
                    help="leave crashed traffic on the road for good (highway-env's own world; default: towed)")
    ap.add_argument("--json", required=True, help="output JSON (Markdown and plots go beside it)")
    ap.add_argument("--merge", nargs="+", default=None, help="merge these benchmark outputs instead of running")
    ap.add_argument("--k", type=int, default=None, help="contourdiff: corridors per frame (default: the checkpoint's)")
    ap.add_argument("--ddim-steps", type=int, default=None, help="contourdiff: DDIM steps (default: the checkpoint's)")
    ap.add_argument("--templates", action="store_true", help="contourdiff: start sampling from the command templates")
    ap.add_argument("--torch-kernels", action="store_true",
                    help="contourdiff: torch's default CPU kernels instead of oneDNN's fused ones "
                         "(SamplingConfig.fast_inference; see closed_loop.run --help)")
    ap.add_argument("--yield-source", default="none", choices=YIELD_SOURCE_CHOICES,
                    help="contourdiff: where the junction stop line comes from (expert, oracle, oracle_any: privileged "
                         "upper bounds; oracle_any sweeps the others along every route their lanes allow, "
                         "oracle_priority along those on which they do not give way)")
    ap.add_argument("--planner-set", action="append", default=[], metavar="KEY=VALUE",
                    help="the MPC planners (contourdiff, oracle, lane): a corridor_planner.PlannerConfig field by "
                         "dotted name, e.g. selector.stop_quantile=0.2 (repeatable; recorded in the config)")
    ap.add_argument("--torch-threads", type=int, default=1,
                    help="torch threads per worker (default 1; 0: torch's default)")
    ap.add_argument("--no-plots", action="store_true")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    cmdline = "python -m closed_loop.benchmark " + " ".join(sys.argv[1:] if argv is None else argv)
    try:
        if args.merge:
            records, cfg = merge(args.merge)
            cfg["command_line"] = cmdline
            doc = write_outputs(records, cfg, args.json, not args.no_plots)
            print(markdown(doc["results_by_fault"], doc["config"]))
            return 0
        planners = parse_list(args.planners, PLANNERS, "planner")
        commands = parse_list(args.commands, COMMANDS, "command")
        seeds = parse_seeds(args.seeds)
        settings = [fault_label(parse_faults(f)) for f in args.faults]
        settings = list(dict.fromkeys(settings))
        shard = parse_shard(args.shard)
        if args.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {args.workers}")
        if not (args.traffic >= 0 and math.isfinite(args.traffic)):
            raise ValueError(f"--traffic must be a finite number >= 0, got {args.traffic}")
        from closed_loop.run import contourdiff_options

        cd_options = contourdiff_options("contourdiff", args.k, args.ddim_steps, args.templates, args.yield_source,
                                         args.torch_kernels)
        overrides = tuple(args.planner_set)
        if overrides:
            from closed_loop.run import planner_config_options

            planner_config_options("contourdiff", overrides)  # a bad KEY=VALUE fails here, not in a worker
        if "contourdiff" in planners:
            from closed_loop.planners import check_checkpoint

            ckpt = str(check_checkpoint(args.checkpoint))
        else:
            ckpt = args.checkpoint
    except (ValueError, FileNotFoundError) as e:
        print(f"benchmark: error: {e}", file=sys.stderr)
        return 2
    jobs = episode_list(planners, commands, seeds, settings)
    jobs = jobs[shard[0]::shard[1]]
    from tqdm import tqdm

    from closed_loop.versions import library_versions

    config = {"command_line": cmdline, "planners": planners, "commands": commands, "seeds": seeds,
              "seeds_spec": args.seeds, "fault_settings": settings, "traffic": args.traffic,
              "workers": args.workers, "torch_threads": args.torch_threads, "shard": f"{shard[0]}/{shard[1]}", "checkpoint": ckpt,
              "max_steps": args.max_steps, "keep_crashed": args.keep_crashed,
              "scenarios": {name: asdict(sc) for name, sc in SCENARIOS.items()},
              "contourdiff_options": cd_options, "planner_overrides": list(overrides), "episodes_in_shard": len(jobs), "machine": _machine(),
              "versions": library_versions(),
              "policy_hz": 10, "simulation_hz": 20}
    t0 = time.perf_counter()
    records: list[dict] = []
    bar = tqdm(total=len(jobs), desc="benchmark", unit="ep", file=sys.stderr, disable=args.quiet)
    if args.workers == 1:
        _init_worker(args.torch_threads)
        for job in jobs:
            records.append(_run_job(job, args.traffic, ckpt, args.max_steps, cd_options, overrides,
                                    args.keep_crashed))
            bar.set_postfix_str(f"{job[1]} {job[2]} {records[-1].get('outcome', 'error')}")
            bar.update(1)
    else:
        import multiprocessing as mp

        with ProcessPoolExecutor(max_workers=args.workers, mp_context=mp.get_context("spawn"),
                                 initializer=_init_worker, initargs=(args.torch_threads,)) as ex:
            futs = {ex.submit(_run_job, job, args.traffic, ckpt, args.max_steps, cd_options, overrides,
                              args.keep_crashed): job for job in jobs}
            for fut in as_completed(futs):
                records.append(fut.result())
                bar.update(1)
    bar.close()
    records.sort(key=lambda r: jobs.index((r["config"]["faults"], r["config"]["planner"], r["config"]["command"],
                                           int(r["config"]["seed"]))))
    config["wall_s"] = time.perf_counter() - t0
    doc = write_outputs(records, config, args.json, not args.no_plots)
    print(markdown(doc["results_by_fault"], doc["config"]))
    errors = [r for r in records if "error" in r]
    if errors:
        print(f"benchmark: {len(errors)} episode(s) failed in the harness; see harness_errors in {args.json}",
              file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
