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
# session 8's changes to the rescue path, off: the settings the session-7 tests were recorded with
SESSION7 = dict(rescue_when_guess_outside=False, soft_after_max_iter=True, verify_stop_solve=False)
RECORDED_WITH = dict(osqp_check_dualgap_warm=True, iter_budget_warm=300, rescue_guess="shifted", rewarm_depth_m=0.0,
                     rewarm_after_brake=False, rescue_iter_budget=0, retry_prim_res_max=0.0,
                     rescue_when_guess_outside=False, soft_after_max_iter=True,
                     verify_stop_solve=False)  # session 10's last resort would decide these frames too
# the OSQP settings of session 5 (the centre-line rescue's recording)
SESSION5 = dict(osqp_check_dualgap_warm=True, iter_budget_warm=300, rewarm_after_brake=False, rescue_iter_budget=0,
                retry_prim_res_max=0.0, rescue_when_guess_outside=False, soft_after_max_iter=True,
                verify_stop_solve=False)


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


def test_the_rescue_linearised_on_the_centre_line_stays_inside():
    """Frames 0-13 of a fresh collect's lane-change episode (seed 500 + 5), replayed with the OSQP
    settings of session 5: at frame 12 every trust-region QP fails, and one SQP iteration without
    the trust region around the hard-braking warm start left the corridor by 0.26 m. Linearised
    around the centre-line guess instead (MPCConfig.rescue_guess, the default) it stays inside."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc as B
    eps = B.load_episodes(Path(__file__).resolve().parent / "data" / "rescue_corridors")
    bad = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**SESSION5, rescue_guess="shifted"))
    assert [(b["frame"], round(b["depth_m"], 2)) for b in bad["violating_frames"]] == [(12, 0.26)]
    good = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**SESSION5, rescue_guess="centre_line"))
    assert good["solves"] == 13 and good["violating_frames"] == []


def test_a_warm_start_far_outside_is_replaced_by_the_centre_line():
    """Frames 0-31 of a fresh collect's left turn (seed 500 + 6 of a second collect): at frame 31
    the label is cut short (an obstacle) while the shifted plan drives on through the bend; its
    rollout leaves the new corridor by ~11 m. Linearised there, one SQP iteration spent the budget
    without converging and braked out of the corridor by 0.21 m (CasADi from a cold start stays
    inside); linearised on the centre-line guess (MPCConfig.rewarm_depth_m) it stays inside."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc as B
    eps = B.load_episodes(Path(__file__).resolve().parent / "data" / "rewarm_corridors")
    bad = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(rewarm_depth_m=0.0, **SESSION7))
    assert [(b["frame"], round(b["depth_m"], 2), b["reference_depth_m"]) for b in bad["violating_frames"]] == [(31, 0.21, 0.0)]
    good = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig())
    assert good["solves"] == 31 and good["violating_frames"] == []
    # the warm start is outside the hard first-stage bounds too: MPCConfig.rescue_when_guess_outside
    # alone (session 8) also keeps that frame inside
    alone = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(rewarm_depth_m=0.0))
    assert alone["solves"] == 31 and alone["violating_frames"] == []


def test_no_braking_spiral_after_a_braking_fallback():
    """A fresh collect's highway episode (seed 500 + 5 of a second collect, 24 frames): one frame's
    footprint check brakes along the plan; shifted, that braking plan was the next frame's
    linearisation point, around which the car has no lateral authority and the trust region holds
    it to braking, so the next nine frames braked too (from 6.8 m/s to a standstill in a free
    corridor). Linearised on the centre-line guess after a braking fallback
    (MPCConfig.rewarm_after_brake), only the first frame brakes."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc as B
    eps = B.load_episodes(Path(__file__).resolve().parent / "data" / "brake_spiral_corridors")
    spiral = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(rewarm_after_brake=False, **SESSION7))
    fixed = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**SESSION7))
    assert spiral["solves"] == fixed["solves"] == 23
    assert (spiral["braked_along_path"], fixed["braked_along_path"]) == (10, 1)
    assert spiral["footprint_violations"] == fixed["footprint_violations"] == 0


def test_a_guess_outside_goes_straight_to_the_rescue():
    """Frames 0-22 of a held-out collect's episode (seed 600 + 7): at the 21st warm solve the
    shifted plan is already outside the first stages' hard bounds. Its trust-region QP (soft:
    the precheck relaxes the hard rows) spent the whole budget of 250 ADMM iterations without
    converging, and the rescue (no trust region, linearised on the centre line) 250 more: the
    slowest solve of the set. Straight to the rescue (MPCConfig.rescue_when_guess_outside), the
    slowest solve takes the budget, 250, and every footprint stays inside in both."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc as B
    import corridor_planner.mpc as M

    eps = B.load_episodes(Path(__file__).resolve().parent / "data" / "guess_outside_corridors")
    infos = []
    real = M.MPC.solve

    def spy(self, *a, **k):
        r = real(self, *a, **k)
        if k.get("guess") is not None:
            infos.append(r.info)
        return r

    M.MPC.solve = spy
    try:
        old = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**SESSION7))
        old_its = [i["admm_iterations"] for i in infos]
        infos.clear()
        new = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig())
        new_its = [i["admm_iterations"] for i in infos]
    finally:
        M.MPC.solve = real
    assert old["solves"] == new["solves"] == 22
    assert max(old_its) == old_its[20] == 500 and infos[20]["guess_outside"] and infos[20]["trust_relaxed"]
    assert max(new_its) == 250
    assert old["violating_frames"] == new["violating_frames"] == []


def test_stop_solve_keeps_a_tight_right_turn_inside():
    """A right turn at a junction (seed 1100, episode 11, frames 10-29 of a 12-episode collect made
    in session 10; no images): at frame 29 the car turns hard (steering -0.54 rad) at 5.4 m/s and
    every plan of the verification leaves the corridor by 7-9 cm, braking along the plan and along the
    centre line included (the reference, ipopt, leaves it by 7.5 cm at the target speed). The
    solve to stand still (`MPCConfig.verify_stop_solve`) stops inside. (7.7 cm until session 27,
    8.5 cm since back-projection repairs folded rings with GEOS's "structure" method.)"""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc as B
    import corridor_planner.mpc as M

    eps = B.load_episodes(Path(__file__).resolve().parent / "data" / "stop_solve_corridors")
    off = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(verify_stop_solve=False))
    assert off["solves"] == 19 and len(off["violating_frames"]) == 1
    bad = off["violating_frames"][0]
    assert bad["frame"] == 19 and bad["depth_m"] == pytest.approx(0.08, abs=0.01)
    infos = []
    real = M.MPC.solve

    def spy(self, *a, **k):
        r = real(self, *a, **k)
        infos.append((r.info.get("stop_solve", False), r.status, r.max_violation_m))
        return r

    M.MPC.solve = spy
    try:
        on = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig())
    finally:
        M.MPC.solve = real
    assert on["violating_frames"] == [] and on["footprint_lateral_max_depth_m"] <= 0.01
    used = [i for i in infos if i[0]]
    assert len(used) >= 1 and all(s == "ok_soft" and d <= 0.01 for _, s, d in used)


@pytest.mark.parametrize("folder, settings, frames", [
    ("lane_change_corridors", dict(RECORDED_WITH, budget_safety_iters=0), [("ep_000004", 38)]),
    ("lane_change_corridors", dict(RECORDED_WITH, verify_brake_centre_line=False),
     [("ep_000008", 15), ("ep_000008", 16), ("ep_000008", 17)]),
    ("rescue_corridors", dict(SESSION5, rescue_guess="shifted"), [("ep_000005", 12)]),
    ("rewarm_corridors", dict(SESSION7, rewarm_depth_m=0.0), [("ep_000006", 31)]),
])
def test_the_stop_solve_alone_keeps_each_recorded_frame_inside(folder, settings, frames):
    """Each earlier mechanism switched off leaves these frames outside; the stop solve alone
    (MPCConfig.verify_stop_solve) keeps every one of them inside."""
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import bench_mpc as B

    eps = B.load_episodes(Path(__file__).resolve().parent / "data" / folder)
    cfg = {k: v for k, v in settings.items() if k != "verify_stop_solve"}
    off = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**cfg, verify_stop_solve=False))
    assert [(v["episode"], v["frame"]) for v in off["violating_frames"]] == frames
    on = B.run_mpc(eps, "osqp", "closed", 400, MPCConfig(**cfg, verify_stop_solve=True))
    assert on["violating_frames"] == [] and on["footprint_lateral_max_depth_m"] <= 0.01
