"""Recorded lane-change corridors (two episodes of a 12-episode collect, seed 500, with the
lane-change delay; only the arrays the MPC benchmark replays, no images).

Replayed as `benchmarks/bench_mpc.py` does (closed speed mode, warm-started receding horizon):
each of two safety mechanisms of the MPC's footprint verification keeps a frame inside that
leaves the corridor without it.

With today's OSQP settings (no duality-gap check, a budget of 250 iterations, the rescue
linearised on the centre line) these two episodes no longer reach either mechanism; the
mechanism tests therefore pin the settings under which they were recorded (`RECORDED_WITH`), where
each one decides a frame."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

from corridor_planner import MPCConfig

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(__file__).resolve().parent / "data" / "lane_change_corridors"
RECORDED_WITH = dict(osqp_check_dualgap_warm=True, iter_budget_warm=300, rescue_guess="shifted")


@pytest.fixture(scope="module")
def bench():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc
    return bench_mpc, bench_mpc.load_episodes(DATA)


def _violations(bench, **cfg):
    B, eps = bench
    r = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**cfg))
    assert r["solves"] == 73
    return [(b["episode"], b["frame"]) for b in r["violating_frames"]]


def test_recorded_lane_change_corridors_hold_the_footprint(bench):
    assert _violations(bench) == []
    assert _violations(bench, **RECORDED_WITH) == []


def test_early_violation_gets_a_re_solve_beyond_the_budget(bench):
    # without the extra re-solve, ep_000004 frame 38 leaves the corridor in its first stages
    assert _violations(bench, **RECORDED_WITH, budget_safety_iters=0) == [("ep_000004", 38)]


def test_centre_line_braking_when_braking_along_the_plan_leaves(bench):
    assert _violations(bench, **RECORDED_WITH, verify_brake_centre_line=False) == [("ep_000008", 15), ("ep_000008", 16),
                                                                  ("ep_000008", 17)]


def test_warm_solves_without_the_duality_gap_check_take_fewer_iterations(bench):
    """OSQP >= 1.0 also waits for a small duality gap; warm-started solves do without it (median 45
    against 80 ADMM iterations per solve on these corridors), with the footprint held either way."""
    B, eps = bench
    fast = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig())
    gap = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(osqp_check_dualgap_warm=True))
    assert fast["iterations_median"] <= 0.7 * gap["iterations_median"], (fast["iterations_median"], gap["iterations_median"])
    assert fast["footprint_violations"] == gap["footprint_violations"] == 0
