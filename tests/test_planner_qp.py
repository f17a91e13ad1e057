"""The MPC's QP: cvxpy/Clarabel agreement, linearisation, constraints, infeasibility, warm starts."""
import math

import numpy as np
import pytest
import scipy.sparse as sp

from corridor_planner.corridor import build_corridor
from corridor_planner.mpc import (MPC, MPCConfig, OsqpMPC, bicycle_step, braking_trajectory, initial_guess,
                                  linearize, rollout, stage_data, stop_line)
from corridor_planner.synthetic import corridor_polygon, path_poses


@pytest.fixture(scope="module")
def turn_corridor():
    return build_corridor(corridor_polygon(path_poses("left_turn", 50.0), 1.5))


@pytest.fixture(scope="module")
def straight_corridor():
    return build_corridor(corridor_polygon(path_poses("straight", 50.0), 1.5))


def _qp_at_guess(cor, cfg, v0=8.0, u_prev=(0.0, 0.0), hard=None):
    """The step-form QP of the first SQP iteration from the cold guess."""
    x0 = np.array([0.0, 0.0, 0.0, v0])
    up = np.asarray(u_prev, dtype=float)
    stop = stop_line(cor, v0, up[0], cfg)
    X, U = initial_guess(x0, cor, cfg, v0, stop)
    sd = stage_data(cor, X, cfg, v0, None, stop)
    impl = OsqpMPC(cfg)
    qd, _, _ = impl.build(x0, up, X, U, sd, cfg.hard_stages if hard is None else hard)
    return impl, qd, (x0, up, X, U, sd)


def _solve_cvxpy(qd):
    import cvxpy as cp

    P = qd.P + sp.triu(qd.P, 1).T
    z = cp.Variable(qd.P.shape[0])
    lo_f, up_f = np.isfinite(qd.l), np.isfinite(qd.u)
    eq = lo_f & up_f & (np.abs(qd.u - qd.l) < 1e-12)
    ineq_l = lo_f & ~eq
    ineq_u = up_f & ~eq
    A = qd.A.tocsr()
    cons = [A[eq] @ z == qd.l[eq], A[ineq_l] @ z >= qd.l[ineq_l], A[ineq_u] @ z <= qd.u[ineq_u]]
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(P)) + qd.q @ z), cons)
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == "optimal", prob.status
    return z.value, prob.value


@pytest.mark.parametrize("which", ["turn", "straight"])
def test_osqp_matches_clarabel(which, turn_corridor, straight_corridor):
    import osqp

    cor = turn_corridor if which == "turn" else straight_corridor
    cfg = MPCConfig()
    impl, qd, _ = _qp_at_guess(cor, cfg)
    s = osqp.OSQP()
    s.setup(qd.P, qd.q, qd.A, qd.l, qd.u, eps_abs=1e-9, eps_rel=1e-9, max_iter=200000, polishing=True, verbose=False)
    res = s.solve(raise_error=False)
    assert res.info.status_val == 1, res.info.status
    z_ref, obj_ref = _solve_cvxpy(qd)
    # objectives of the step QP plus its constant (the absolute objective at z_bar + dz)
    o_osqp, o_ref = res.info.obj_val + qd.const, obj_ref + qd.const
    assert abs(o_osqp - o_ref) <= 1e-5 * max(1.0, abs(o_ref))
    off = impl.qp.off_u
    u_osqp = (qd.z_bar + res.x)[off:off + 2]
    u_ref = (qd.z_bar + z_ref)[off:off + 2]
    assert np.abs(u_osqp - u_ref).max() <= 1e-3


def test_linearisation_matches_finite_differences():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(8, 4)) * [5, 5, 0.7, 4] + [0, 0, 0, 9]
    u = rng.uniform([-5, -0.7], [5, 0.7], (8, 2))
    A, B, c = linearize(x, u, 0.1)
    h = 1e-6
    for i in range(4):
        d = np.zeros(4)
        d[i] = h
        num = (bicycle_step(x + d, u, 0.1) - bicycle_step(x - d, u, 0.1)) / (2 * h)
        assert np.abs(A[:, :, i] - num).max() < 1e-6
    for i in range(2):
        d = np.zeros(2)
        d[i] = h
        num = (bicycle_step(x, u + d, 0.1) - bicycle_step(x, u - d, 0.1)) / (2 * h)
        assert np.abs(B[:, :, i] - num).max() < 1e-6
    # the affine model is exact at the linearisation point
    lin = np.einsum("kij,kj->ki", A, x) + np.einsum("kij,kj->ki", B, u) + c
    assert np.abs(lin - bicycle_step(x, u, 0.1)).max() < 1e-12


def test_model_sign_convention():
    """ISO frame: delta > 0 turns left (yaw grows, y grows)."""
    X = rollout(np.array([0.0, 0.0, 0.0, 10.0]), np.tile([0.0, 0.2], (20, 1)), 0.1)
    assert X[-1, 2] > 0.3 and X[-1, 1] > 1.0
    # kinematic bicycle of DESIGN.md: yaw rate = v sin(beta) / (L / 2)
    beta = math.atan(0.5 * math.tan(0.2))
    assert X[1, 2] == pytest.approx(10.0 * math.sin(beta) / 2.5 * 0.1, rel=1e-9)


def test_every_constraint_holds_at_the_solution(turn_corridor):
    cfg = MPCConfig()
    mpc = MPC(cfg)
    res = mpc.solve(turn_corridor, 8.0, 8.0, u_prev=(0.0, 0.0))
    assert res.ok and res.status in ("ok", "ok_soft")
    qd = mpc.impl.last_qp
    # the last QP's solution satisfies its rows (OSQP tolerance)
    z = mpc.impl._prob.solve(raise_error=False).x
    Az = qd.A @ z
    tol = 5e-3
    assert np.all(Az >= qd.l - tol) and np.all(Az <= qd.u + tol)
    U, X = res.controls, res.states
    assert np.all(U[:, 0] >= cfg.a_min - 1e-9) and np.all(U[:, 0] <= cfg.a_max + 1e-9)
    assert np.all(np.abs(U[:, 1]) <= cfg.delta_max + 1e-9)
    du = np.diff(np.vstack([[0.0, 0.0], U]), axis=0)
    assert np.all(np.abs(du[:, 0]) <= cfg.jerk_max * cfg.dt + tol)
    assert np.all(np.abs(du[:, 1]) <= cfg.delta_rate_max * cfg.dt + tol)
    assert np.all(X[:, 3] >= -tol) and np.all(X[:, 3] <= cfg.v_max + tol)
    # returned states are the nonlinear rollout of the returned controls
    assert np.abs(rollout(X[0], U, cfg.dt) - X).max() < 1e-9
    # the true footprint stays in the corridor
    assert res.max_violation_m <= 0.01


def test_infeasible_qp_is_detected(turn_corridor):
    import osqp

    T = MPCConfig().horizon
    cfg = MPCConfig(hard_stages=T)
    impl, _, (x0, up, X, U, sd) = _qp_at_guess(turn_corridor, cfg)
    # an impossible corridor for the hard stages: lower bound above upper bound
    sd.pt_lo_hard = sd.pt_lo_hard * 0 + 0.5
    sd.pt_hi_hard = sd.pt_hi_hard * 0 + 0.4
    qd, _, _ = impl.build(x0, up, X, U, sd, T)
    s = osqp.OSQP()
    s.setup(qd.P, qd.q, qd.A, qd.l, qd.u, eps_abs=1e-4, eps_rel=1e-4, max_iter=20000, verbose=False)
    res = s.solve(raise_error=False)
    assert res.info.status_val in (3, 4), res.info.status  # primal infeasible
    # the MPC reports an infeasible solve as a braking trajectory, never an exception
    impl2 = MPC(cfg)
    impl2.impl.solve_qp = lambda *a, **k: (None, res)  # every QP infeasible
    out = impl2.solve(turn_corridor, 8.0, 8.0)
    assert not out.ok and out.status.startswith("braking:infeasible")
    assert out.states.shape == (T + 1, 4) and out.controls.shape == (T, 2)
    assert out.controls[-1, 0] == pytest.approx(cfg.a_min) or out.states[-1, 3] <= 1e-9
    assert np.all(np.diff(out.states[:, 3]) <= 1e-9)


def test_solver_errors_become_braking(turn_corridor):
    mpc = MPC()

    def boom(*a, **k):
        raise RuntimeError("solver exploded")

    mpc.impl.solve_qp = boom
    out = mpc.solve(turn_corridor, 12.0, 12.0)
    assert out.status.startswith("braking:error") and not out.ok
    assert np.all(np.diff(out.states[:, 3]) <= 1e-9) and out.states[-1, 3] == pytest.approx(0.0, abs=1e-9)
    # braking straight on would leave the turn; the fallback brakes along the corridor instead
    X, U = braking_trajectory(np.array([0, 0, 0, 12.0]), np.zeros(2), MPCConfig())
    from corridor_planner.mpc import footprint_violation
    straight = footprint_violation(X, turn_corridor.polygon).max()
    assert straight > 0.1 and out.max_violation_m < straight
    # on a straight corridor the fallback is the plain full braking
    cor = build_corridor(corridor_polygon(path_poses("straight", 50.0), 1.5))
    out = mpc.solve(cor, 12.0, 12.0)
    assert np.allclose(out.states, X)


def test_warm_start_cuts_iterations(turn_corridor):
    def run(warm):
        mpc = MPC(MPCConfig(), warm_start=warm)
        cor = turn_corridor
        r = mpc.solve(cor, 8.0, 8.0)
        its = []
        for _ in range(8):  # receding horizon: the corridor seen from where the plan goes
            m = tuple(float(np.interp(0.1, r.times, r.states[:, i])) for i in range(3))
            v = float(np.interp(0.1, r.times, r.states[:, 3]))
            cor = cor.transformed(*m)
            g = mpc.shifted_guess(m, 0.1)
            r = mpc.solve(cor, v, 8.0, u_prev=r.controls[0], guess=g)
            its.append(r.iterations)
        return np.mean(its)

    warm, cold = run(True), run(False)
    assert warm < 0.85 * cold, (warm, cold)


def test_rollout_never_reverses():
    from corridor_planner.mpc import rollout_clamped

    X, U = rollout_clamped(np.array([0.0, 0.0, 0.0, 1.0]), np.tile([-5.0, 0.1], (20, 1)), 0.15)
    assert np.all(X[:, 3] >= -1e-12) and X[-1, 3] == pytest.approx(0.0, abs=1e-12)
    assert np.abs(rollout(X[0], U, 0.15) - X).max() < 1e-12  # the returned controls are the applied ones
    assert U[0, 0] == -5.0 and U[-1, 0] == pytest.approx(0.0)


def test_admissible_speed_is_the_largest_stoppable_one(straight_corridor):
    from corridor_planner.mpc import admissible_speed

    cfg = MPCConfig()
    short = build_corridor(corridor_polygon(path_poses("straight", 18.0), 1.5))
    v = admissible_speed(short, 0.0, cfg)
    assert 3.0 < v < 15.0
    assert not stop_line(short, v - 1e-3, 0.0, cfg).overrun and stop_line(short, v + 0.05, 0.0, cfg).overrun


def test_brake_along_path_stays_on_the_plan(turn_corridor):
    from corridor_planner.mpc import brake_along_path
    from shapely.geometry import LineString, Point

    cfg = MPCConfig()
    r = MPC(cfg).solve(turn_corridor, 8.0, 8.0)
    Xb, Ub = brake_along_path(r.states[0], np.zeros(2), r.states, r.controls, cfg)
    assert np.all(np.diff(Xb[:, 3]) <= 1e-9) and Xb[-1, 3] == pytest.approx(0.0, abs=1e-9)
    line = LineString(r.states[:, :2])
    assert max(line.distance(Point(p)) for p in Xb[:, :2]) < 0.05  # on the planned path


def test_too_tight_turn_is_verified_and_braked_inside():
    """A 4 m radius turn is tighter than the bicycle can follow at 8 m/s: the footprint check after
    the solve finds the plan outside; the MPC then brakes along its path and stops inside."""
    cor = build_corridor(corridor_polygon(path_poses("left_turn", 40.0, radius_m=4.0, lead_in_m=8.0), 1.3))
    unverified = MPC(MPCConfig(verify_iters=0, verify_brake=False, verify_stop_solve=False)).solve(cor, 8.0, 8.0)
    assert unverified.max_violation_m > 0.05
    r = MPC(MPCConfig()).solve(cor, 8.0, 8.0)
    assert r.ok and r.max_violation_m <= 0.01 and r.info["braked_along_path"]
    assert r.states[-1, 3] == pytest.approx(0.0, abs=1e-6)


def test_creep_along_path_stops_where_asked_on_the_plan(turn_corridor):
    from corridor_planner.mpc import creep_along_path
    from shapely.geometry import LineString, Point

    cfg = MPCConfig()
    r = MPC(cfg).solve(turn_corridor, 8.0, 8.0)
    x0 = r.states[0].copy()
    x0[3] = 0.0
    Xc, Uc = creep_along_path(x0, np.zeros(2), r.states, r.controls, 2.0, 2.0, 1.5, cfg)
    d = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(Xc[:, :2], axis=0).T))])
    assert d[-1] == pytest.approx(2.0, abs=0.1) and Xc[-1, 3] == pytest.approx(0.0, abs=1e-9)
    assert Xc[:, 3].max() <= 2.0 + 1e-9 and np.all(Uc[:, 0] <= cfg.a_max + 1e-12)
    line = LineString(r.states[:, :2])
    assert max(line.distance(Point(p)) for p in Xc[:, :2]) < 0.05  # on the planned path
    # far enough ahead it keeps its speed cap and can still stop in the room left at 1.5 m/s^2
    Xf, _ = creep_along_path(x0, np.zeros(2), r.states, r.controls, 30.0, 2.0, 1.5, cfg)
    df = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(Xf[:, :2], axis=0).T))])
    assert Xf[-1, 3] == pytest.approx(2.0, abs=1e-6) and 30.0 - df[-1] >= 2.0 ** 2 / (2 * 1.5)


def test_a_slow_car_in_a_too_tight_turn_creeps_on_instead_of_standing():
    """Standing in front of a turn it cannot follow inside the corridor, the MPC's braking
    fallback keeps the car where it is (and the next call plans the same); with
    verify_creep_mps it drives on along the plan's path, inside the corridor, at most at that
    speed, and can stop before the plan's first stage outside."""
    cor = build_corridor(corridor_polygon(path_poses("left_turn", 40.0, radius_m=4.0, lead_in_m=8.0), 1.3))
    assert MPCConfig().verify_creep_mps == 2.0  # on by default (measured: the README's Closed loop)
    for v0 in (0.0, 1.0):
        stay = MPC(MPCConfig(verify_creep_mps=0.0)).solve(cor, v0, 8.0)
        assert stay.info["brake_path"] == "plan" and stay.states[-1, 3] == pytest.approx(0.0, abs=1e-9)
        assert np.hypot(*(stay.states[-1, :2] - stay.states[0, :2])) < 0.2
        r = MPC(MPCConfig(verify_creep_mps=2.0)).solve(cor, v0, 8.0)
        assert r.ok and r.info["brake_path"] == "creep" and r.max_violation_m <= 0.01
        assert r.states[:, 3].max() <= 2.0 + 1e-9
        d = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(r.states[:, :2], axis=0).T))])
        assert d[-1] > 4.0  # on along the path, not braked where it stands
    # a fast car is not slowed to a creep: above verify_creep_mps it brakes as before
    fast = MPC(MPCConfig(verify_creep_mps=2.0)).solve(cor, 8.0, 8.0)
    assert fast.info["brake_path"] != "creep" and fast.states[-1, 3] == pytest.approx(0.0, abs=1e-6)


def test_local_projection_matches_the_global_one(turn_corridor):
    rng = np.random.default_rng(0)
    s = rng.uniform(-1.0, turn_corridor.s[-1] + 3.0, 300)
    g = turn_corridor.interp(s)
    nrm = np.stack([-np.sin(g["heading"]), np.cos(g["heading"])], 1)
    pts = g["centre"] + rng.uniform(-1.5, 1.5, (300, 1)) * nrm
    s_ref, e_ref = turn_corridor.project(pts)
    s_loc, e_loc = turn_corridor.project_local(pts, s + rng.normal(0.0, 1.5, 300))
    assert np.abs(s_loc - s_ref).max() < 1e-6 and np.abs(e_loc - e_ref).max() < 1e-6


@pytest.mark.parametrize("budget", [60, 300])
def test_warm_solves_keep_to_the_iteration_budget(budget):
    """The real-time budget caps the ADMM iterations of every warm solve (QPs, retries and
    verification re-solves together); a tight budget still returns a plan held inside the corridor
    (verified, braking along the path where the iterate is not good enough)."""
    cor0 = build_corridor(corridor_polygon(path_poses("left_turn", 40.0, radius_m=4.0, lead_in_m=8.0), 1.3))
    mpc = MPC(MPCConfig(iter_budget_warm=budget))
    r = mpc.solve(cor0, 8.0, 8.0)
    cor, spent = cor0, []
    for _ in range(6):
        m = tuple(float(np.interp(0.1, r.times, r.states[:, i])) for i in range(3))
        v = float(np.interp(0.1, r.times, r.states[:, 3]))
        cor = cor.transformed(*m)
        r = mpc.solve(cor, v, 8.0, u_prev=r.controls[0], guess=mpc.shifted_guess(m, 0.1))
        assert r.iterations <= budget, r.iterations
        assert r.max_violation_m <= 0.01
        spent.append(r.info.get("budget_spent", False))
    if budget == 60:
        assert any(spent)  # this turn needs more than 60 iterations somewhere: the budget acted


def test_footprint_violation_known_shapes():
    """Depths (m) on a 20 m x 6 m corridor with a triangular notch (apex 3 m deep, at x = 10) cut
    into its left edge: a corner outside counts its distance, the notch counts how far its apex
    reaches into the 5 m x 2 m rectangle even with all four corners inside."""
    import shapely

    from corridor_planner.mpc import footprint_violation
    poly = shapely.Polygon([(0, -3), (20, -3), (20, 3), (11, 3), (10, 0), (9, 3), (0, 3)])
    states = np.array([
        [10.0, 0.0, 0.0],  # apex at the centre: 1.0 m from the long sides (corners all inside)
        [10.0, -0.6, 0.0],  # apex 0.4 m inside the left side
        [10.0, -1.0, 0.0],  # apex on the left side: covered
        [3.0, 0.0, 0.0],  # clear of the notch: covered
        [19.0, 0.0, 0.0],  # front corners 1.5 m past the far end
        [3.0, 2.5, 0.0],  # left corners 0.5 m past the left edge
        [3.0, 1.0, np.pi / 2],  # across the corridor: its front 0.5 m past the left edge
    ])
    d = footprint_violation(states, poly)
    assert d == pytest.approx([1.0, 0.4, 0.0, 0.0, 1.5, 0.5, 0.5], abs=1e-9)
    assert footprint_violation(states[:0], poly).shape == (0,)


def test_osqp_time_is_reported_per_solve(turn_corridor):
    """info["osqp_ms"]: the wall time inside OSQP for this solve, part of solve_ms; None for CasADi."""
    mpc = MPC()
    r1 = mpc.solve(turn_corridor, 8.0, 8.0)
    r2 = mpc.solve(turn_corridor, 8.0, 8.0, guess=mpc.shifted_guess(None, 0.1))
    for r in (r1, r2):
        assert 0.0 < r.info["osqp_ms"] < r.solve_ms
    assert MPC(backend="casadi").solve(turn_corridor, 8.0, 8.0).info["osqp_ms"] is None


def test_solves_the_trust_region_forbids_are_rescued_without_it():
    """Two solves recorded in closed loop (go_straight seed 9102, the model's corridors): braking at
    1.9 m/s into a corridor that bends left, warm-started from the shifted braking plan, and standing
    still at an angle to a corridor whose right edge cuts the front-right corner's way, cold. The
    trust region around the guess (+-3 m/s^2 about a guess that brakes or accelerates) forbids the
    plans the car needs, so every QP fails (infeasible, or not converged at max_iter), hard and
    soft, and the car used to brake - for 80 frames in a row where it stood still. Without the
    trust region the soft QP solves, and the rollout stays inside the corridor."""
    from dataclasses import replace
    from pathlib import Path

    d = np.load(Path(__file__).parent / "data" / "mpc_trust_rescue.npz")
    warm = build_corridor(d["warm_polygon"])
    still = build_corridor(d["still_polygon"])
    off = replace(MPCConfig(), rescue_without_trust=False)
    guess = (d["warm_X"], d["warm_U"])
    for cfg, want_ok in ((off, False), (MPCConfig(), True)):
        r = MPC(cfg).solve(warm, float(d["warm_speed"]), float(d["warm_target"]), u_prev=d["warm_u_prev"],
                           guess=tuple(np.array(g) for g in guess))
        r0 = MPC(cfg).solve(still, 0.0, float(d["still_target"]), u_prev=(0.0, 0.0))
        for res in (r, r0):
            if want_ok:
                assert res.ok and res.status == "ok_soft" and res.info["trust_relaxed"], res.status
                assert float(res.footprint_depth.max()) <= cfg.violation_tol_m
                assert res.states[:, 3].min() >= -1e-9
            else:
                assert res.status.startswith("braking:infeasible"), res.status
    # the rescued standstill plan moves off along the corridor (it is not only a safe stop)
    assert r0.states[-1, 0] > 1.0


def test_a_car_already_partly_outside_still_gets_a_plan():
    """The ego's rear sticks out of the corridor now (stage 0, which no plan can change): the solve
    plans from there instead of failing (the footprint verification once took the maximum of an
    empty selection and the car braked, `braking:error:ValueError`; seen in closed loop at 1.5x
    traffic). From 10 m/s every later stage is inside."""
    from shapely.geometry import box

    cor = build_corridor(box(-1.0, -1.5, 50.0, 1.5))
    r = MPC(MPCConfig()).solve(cor, 10.0, 10.0)
    assert r.ok and r.status == "ok", r.status
    assert r.footprint_depth[0] > 0.1  # reported as it is
    assert float(r.footprint_depth[1:].max()) <= MPCConfig().violation_tol_m
    assert r.states[-1, 0] > 20.0


def test_duality_gap_check_is_off_only_for_warm_solves(turn_corridor):
    """Cold solves stop on OSQP's full criterion (residuals and duality gap), warm-started ones on
    the residuals alone (MPCConfig.osqp_check_dualgap / _warm; the iterations it saves are measured
    on recorded corridors in test_planner_recorded.py); the receding-horizon run stays inside."""
    cfg = MPCConfig()
    mpc = MPC(cfg)
    cor = turn_corridor
    r = mpc.solve(cor, 8.0, 8.0)
    assert mpc.impl._prob.settings.check_dualgap == 1
    for _ in range(10):
        m = tuple(float(np.interp(0.1, r.times, r.states[:, i])) for i in range(3))
        v = float(np.interp(0.1, r.times, r.states[:, 3]))
        cor = cor.transformed(*m)
        r = mpc.solve(cor, v, 8.0, u_prev=r.controls[0], guess=mpc.shifted_guess(m, 0.1))
        assert mpc.impl._prob.settings.check_dualgap == 0
        assert r.ok and float(r.footprint_depth[1:].max()) <= cfg.violation_tol_m
    mpc.solve(cor, v, 8.0)  # cold again
    assert mpc.impl._prob.settings.check_dualgap == 1


def test_unknown_rescue_guess_is_refused():
    with pytest.raises(ValueError, match="rescue_guess"):
        MPC(MPCConfig(rescue_guess="nearest"))


def test_inside_margin_moves_only_the_inside_bound_of_a_curve():
    from corridor_planner.mpc import inside_margin

    cfg = MPCConfig(inside_margin_m=0.25, inside_margin_sides="both")  # room beyond the car's width + 0.1 m
    w = cfg.width_m
    lo = np.array([-1.75, -1.75, -1.75, -(w + 0.2) / 2])
    hi = np.array([1.75, 1.75, 1.75, (w + 0.2) / 2])
    kappa = np.array([0.0, -0.12, 0.12, -0.12])  # straight, right-hand, left-hand, right-hand but narrow
    lo2, hi2 = inside_margin(lo, hi, kappa, cfg)
    np.testing.assert_allclose(lo2 - lo, [0.0, 0.25, 0.0, 0.1], atol=1e-12)  # the narrow one: its room only
    np.testing.assert_allclose(hi - hi2, [0.0, 0.0, 0.25, 0.0], atol=1e-12)
    assert (hi2 - lo2 >= w + 0.1 - 1e-12).all()
    # a gentle curve (under inside_margin_kappa) leaves the bounds alone
    lo3, hi3 = inside_margin(lo, hi, np.full(4, -0.04), cfg)
    np.testing.assert_array_equal(lo3, lo)
    np.testing.assert_array_equal(hi3, hi)
    # one side only: the right-hand curves' inside bound moves, the left-hand curve's stays
    lo4, hi4 = inside_margin(lo, hi, kappa, MPCConfig(inside_margin_m=0.25, inside_margin_sides="right"))
    np.testing.assert_allclose(lo4 - lo, [0.0, 0.25, 0.0, 0.1], atol=1e-12)
    np.testing.assert_array_equal(hi4, hi)
    with pytest.raises(ValueError, match="inside_margin_sides"):
        inside_margin(lo, hi, kappa, MPCConfig(inside_margin_m=0.25, inside_margin_sides="inner"))
    assert MPCConfig().inside_margin_m == 0.0  # the MPC alone: off
    from corridor_planner import PlannerConfig

    d = PlannerConfig().mpc  # the planner's: right-hand curves at junctions (docs/experiments/closed_loop.md, session 21)
    assert (d.inside_margin_m, d.inside_margin_sides) == (0.25, "right")
    assert PlannerConfig().inside_margin_contexts == ("intersection",)


def test_a_solve_without_the_inside_margin_is_the_plain_solve():
    """MPC.solve(inside_margin=False) (the planner outside PlannerConfig.inside_margin_contexts)
    plans exactly as a config without the margin, on a right turn whose curvature (0.069 1/m)
    is above inside_margin_kappa."""
    cor = build_corridor(corridor_polygon(path_poses("right_turn", 60.0), 1.75))
    on = MPCConfig(inside_margin_m=0.25, inside_margin_sides="right")
    assert float(cor.curvature.min()) < -on.inside_margin_kappa
    mpc = MPC(on)
    a = mpc.solve(cor, 5.0, 5.0, inside_margin=False)
    b = MPC(MPCConfig(inside_margin_m=0.0)).solve(cor, 5.0, 5.0)
    assert a.ok and b.ok
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.controls, b.controls)
