"""Kinematic-bicycle MPC inside a corridor: OSQP on the linearised problem (default), CasADi/ipopt
on the nonlinear one (reference).

Frames and units: the ego frame (ISO 8855: x forward, y left, yaw CCW positive), metres, seconds,
radians. State x = (x, y, yaw, v) of the vehicle centre (highway-env's `position`), control
u = (a, delta): acceleration (m/s^2) and front-wheel steering angle (rad), delta > 0 turns LEFT.

Model (DESIGN.md, highway-env's kinematic plant, L = vehicle length = 5 m):
    beta = atan(tan(delta) / 2); x' = v cos(yaw + beta); y' = v sin(yaw + beta);
    yaw' = v sin(beta) / (L / 2); v' = a
discretised with one RK4 step per stage (dt).

Sending a control to highway-env: its sim frame has y flipped (y right), so a positive sim
steering turns right; the ContinuousAction steering is the NEGATIVE of the ISO delta
(`to_highway_env_action`).

Problem (one definition, both backends; stage k = 1..T, controls k = 0..T-1):
  cost   sum_k w_lat (n_k . (p_k - r_k))^2 + w_yaw (yaw_k - yaw_ref_k)^2 + w_v (v_k - v_ref_k)^2
         + sum_k w_a a_k^2 + w_d delta_k^2 + w_da (a_k - a_{k-1})^2 + w_dd (delta_k - delta_{k-1})^2
         + sum_k rho_c s_k + q_c s_k^2 + rho_v sv_k + q_v sv_k^2       (terminal stage x terminal_weight)
  s.t.   x_0 = x_init, x_{k+1} = F(x_k, u_k)
         a in [a_min, a_max], delta in [-delta_max, delta_max], |u_k - u_{k-1}| <= rate * dt
         0 <= v_k <= v_max
         v_k - sv_k <= v_cap_k         (stop line: v_cap = sqrt(2 a_stop (s_stop - L/2 - s_k)))
         lo_jk + m - s_k <= n_jk . (c_j(x_k) - r_jk) <= hi_jk - m + s_k   for each body point j
         progress(front corners) - s_k <= s_stop - m_end
         s_k, sv_k >= 0; s_k = 0 for the first `hard_stages` stages (hard near the ego)
The slacks are exact L1 penalties. The corridor geometry of each stage (projection of the centre
and of every body point on the centre line: r, n, bounds, references) is assigned from the current
guess and refreshed every SQP iteration (OSQP) or outer iteration (CasADi).
A failed or infeasible solve returns a braking trajectory with its status; solve() never raises.
"""
from __future__ import annotations

import functools
import math
import time
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import scipy.sparse as sp
import shapely

from corridor_planner import kernels
from corridor_planner.corridor import Corridor
from perception.geometry import box_corners
from perception.labels import EGO_LENGTH, EGO_WIDTH

NX, NU = 4, 2


@dataclass(frozen=True)
class MPCConfig:
    """MPC settings (SI units, ego frame). Defaults: a 3 s horizon in 20 stages of 0.15 s (the
    solve-time target on a 2-core CPU; horizon=30, dt=0.1 works as well at ~1.4x the cost). The
    planner may be called at any rate: warm starts are shifted by the elapsed time."""

    dt: float = 0.15
    horizon: int = 20
    wheelbase_m: float = EGO_LENGTH  # L in the model (highway-env uses the vehicle length)
    length_m: float = EGO_LENGTH
    width_m: float = EGO_WIDTH
    a_min: float = -5.0
    a_max: float = 5.0
    delta_max: float = math.pi / 4
    jerk_max: float = 15.0  # |a_k - a_{k-1}| <= jerk_max * dt
    delta_rate_max: float = 2.0  # rad/s
    v_max: float = 40.0
    a_stop: float = 4.0  # deceleration the stop-line speed cap assumes (m/s^2)
    a_lat_max: float = 3.0  # lateral acceleration for the curvature speed reference
    stop_margin_m: float = 0.3  # front bumper stays this far before the stop line
    overrun_margin_m: float = 1.0  # when stopping in the corridor is impossible: stop line moved to
    # the shortest stop + this margin (status "overrun")
    lat_margin_m: float = 0.02  # body points stay this far inside the lateral bounds
    # on a curve of |curvature| > inside_margin_kappa (1/m) the bound on the inside of the curve
    # moves this far in (m), as far as the section has room beyond the car's width + 0.1 m: a
    # corridor that cuts the corner (its inside edge over the kerb) is not followed to its edge.
    # 0: off (the planner's default config turns it on at junctions: PlannerConfig.mpc,
    # inside_margin_contexts). Right-hand curves only there: on both sides the left turns left the
    # road in 7 of 20 (seeds 9000-9019; docs/experiments/closed_loop.md, session 21)
    inside_margin_m: float = 0.0
    inside_margin_kappa: float = 0.05
    inside_margin_sides: str = "both"  # the curves it applies to: "both", "right" (right-hand) or "left"
    bound_window_m: float = 1.25  # a body point's bounds: the tightest section within +- this
    hard_stages: int = 3  # first stages with hard corridor constraints
    hard_precheck_m: float = 0.05  # guess this far outside in those stages: solve them soft instead
    # weights
    w_lat: float = 2.0
    w_yaw: float = 4.0
    w_v: float = 0.4
    w_a: float = 0.05
    w_delta: float = 0.5
    w_da: float = 0.3
    w_ddelta: float = 40.0
    terminal_weight: float = 3.0
    rho_corridor: float = 50.0  # L1 (exact) penalty per metre of corridor slack
    q_corridor: float = 5000.0  # plus a quadratic term (keeps the QP strongly convex)
    rho_speed: float = 200.0
    q_speed: float = 10.0
    # body points (body frame, m): lateral constraints on all, stop line on the front ones
    lateral_points: tuple[tuple[float, float], ...] = ((2.5, 1.0), (2.5, -1.0), (-2.5, 1.0), (-2.5, -1.0))
    # stop line: the progress of these points along the centre line stays <= s_stop - (L/2 - b_x);
    # the default, the vehicle centre, is what the overrun check and the speed cap assume
    front_points: tuple[tuple[float, float], ...] = ((0.0, 0.0),)
    # SQP / RTI
    sqp_iters_cold: int = 4
    sqp_iters_warm: int = 1
    sqp_extra_iters: int = 1  # more iterations when the rollout leaves the corridor
    violation_tol_m: float = 0.01  # footprint depth outside the polygon counted as a violation
    verify_iters: int = 2  # re-solves with the offending body points' bounds tightened
    verify_margin_m: float = 0.02  # tightening beyond the measured depth
    verify_slack_m: float = 0.03  # ... only where the QP planned at most this much slack there
    verify_brake: bool = True  # still outside: brake along the planned path (when that is inside)
    verify_brake_centre_line: bool = True  # ... and along the corridor's centre line when that leaves less
    verify_rate_relax: float = 4.0  # outside within the first hard_stages: rate limits x this there
    # still outside after the braking fallbacks (OSQP): one more solve, cold, planning to stand
    # still (target speed 0), taken when its footprint leaves the corridor less (info["stop_solve"])
    verify_stop_solve: bool = True
    # a slow car (speed <= verify_creep_mps; 0: off) whose plan leaves the corridor further on
    # drives on along the plan's path at most at that speed and stops before the first offending
    # stage (verify_creep_margin_m short of where the plan's centre is at the last stage inside,
    # braking at verify_creep_decel), instead of braking at once: the car that brakes where it
    # stands re-plans the same departure at the next call, and a car crawling through a tight
    # turn alternated between going and braking for the rest of the episode (info["brake_path"]
    # "creep"; taken only when its own footprint stays inside and it keeps the stop line). With
    # it the right turns of seeds 9000-9019 succeed in 20 of 20 (18 without; turn_right 9004
    # stood mid-turn for 100 steps), ~25 steps sooner (docs/experiments/closed_loop.md, session 23)
    verify_creep_mps: float = 2.0
    verify_creep_decel: float = 1.5
    verify_creep_margin_m: float = 0.3
    relinearize_on_rollout: bool = True  # linearise around the rollout of the last controls
    trust_a: float = 3.0  # trust region of one SQP step on a (m/s^2); <= 0: none
    trust_delta: float = 0.1  # ... and on delta (rad)
    # a solve whose QPs fail with the trust region (hard, then soft: infeasible or not converged)
    # is tried once more without it, soft, before the braking fallback. A trust region around a
    # guess that moves (a shifted or cold guess accelerating or braking) can forbid the plan that
    # the car needs, e.g. standing still or creeping at a low speed in a tight corridor; the
    # rescued plan's footprint is verified like every other (info["trust_relaxed"])
    rescue_without_trust: bool = True
    rescue_sqp_iters: int = 1  # SQP iterations of the rescue solve (within its budget)
    # ADMM iterations of a warm solve's rescue (after a failed attempt; at most iter_budget_warm); 0:
    # iter_budget_warm. 150 (with retry_prim_res_max = 0.15) cut the recorded set's p99 from 4.9 to
    # 4.6 ms, but left a car braking at a junction for 36 steps in closed loop: off
    rescue_iter_budget: int = 0
    # the rescue's linearisation point: "centre_line" (the cold start's: along the corridor's centre
    # line at a speed it admits) or "shifted" (the warm start that failed). A warm start that brakes
    # hard is a poor point to linearise around once its trust region is gone (one SQP iteration
    # from it left a footprint 0.26 m outside where the centre-line start stays inside)
    rescue_guess: str = "centre_line"
    # a warm start already outside the hard (first-stage) bounds by more than hard_precheck_m: its
    # trust-region QP is skipped and the solve goes straight to the rescue (no trust region,
    # linearised on cfg.rescue_guess). Around such a guess the trust region holds the plan near
    # a path that is outside already; on two recorded sets those QPs made most of the solve-time
    # tail: 5 of 34 failed after the whole budget (then rescued: ~500 ADMM iterations, the
    # slowest solves) and 10 more took 200-250 iterations. Skipped, the slowest solve takes 250
    # and the footprint violations stay 0 (info["guess_outside"])
    rescue_when_guess_outside: bool = True
    # a warm solve's hard trust-region QP that stops unconverged at its budget (not detected
    # infeasible) is retried soft under the same trust region (True), or the solve goes on to the
    # rescue (False). On three recorded sets (1,200 solves) this happened once: the soft retry also
    # spent its whole budget, so the solve took 635 ADMM iterations with it and 385 without
    soft_after_max_iter: bool = False
    # a warm start whose rollout leaves the new corridor by more than this (m): the corridor changed
    # under it (a label cut, an obstacle appearing: the shifted plan drives on past the new far
    # end), so the solve is linearised around the cold start's centre-line guess instead when that
    # leaves less (info["guess"]). One SQP iteration from a guess metres outside spent the whole
    # budget without converging and braked out of the corridor, where the same iteration from
    # the centre line stayed inside. <= 0: always the warm start
    rewarm_depth_m: float = 1.0
    # the last plan was a braking fallback (braked along its path after the footprint check, or the
    # braking trajectory of a failed solve), not the optimiser's: its shift is linearised around the
    # centre-line guess instead. Around a trajectory braking to a standstill the linear model has no
    # lateral authority (yaw rate ~ v) and the trust region holds the plan to braking, so every
    # following solve failed its footprint check too and braked again: a car stopping 25 m before a
    # free stop line, frame after frame, each solve spending the whole budget
    rewarm_after_brake: bool = True
    # the warm start stands (its speed stays under rewarm_standing_mps over the horizon) while the
    # centre-line guess at this corridor's stop line drives off (goes faster than twice that): the
    # shift is linearised around the centre-line guess instead, for the same reason as after a
    # brake. A standing warm start on a corridor that opened again (a finished turn, a yield line
    # lifted) left the real-time QPs unconverged at their budget for ~30 calls, their iterates
    # alternating between standing and going: the car crept at 0-0.4 m/s (turn_right 9000)
    rewarm_when_standing: bool = False
    rewarm_standing_mps: float = 0.3
    # OSQP
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 200  # real-time: the iterate at max_iter is used and verified
    polish: bool = False
    osqp_rho: float = 0.1
    osqp_adaptive_rho_tolerance: float = 5.0  # OSQP's default
    osqp_adaptive_rho_interval: int = 50  # ADMM iterations between rho adaptations (OSQP >= 1.0's default)
    osqp_check_termination: int = 5  # ADMM iterations between termination checks
    # OSQP >= 1.0 also stops only once the duality gap is small (check_dualgap). Warm-started
    # (real-time, budgeted) solves stop on the primal and dual residuals alone, as OSQP < 1.0 did:
    # about half the ADMM iterations at the median on recorded QPs (80 -> 35), and every solution's
    # footprint is verified after the solve anyway. Cold starts keep the check (their first control
    # otherwise differs from CasADi's by up to 0.75 m/s^2 on a left turn)
    osqp_check_dualgap: bool = True
    osqp_check_dualgap_warm: bool = False
    warm_duals: bool = True
    cost_scale: float = 1e-3  # the QP's objective is multiplied by this (OSQP's dual tolerance is absolute)
    max_iter_retries: int = 1  # a QP not converged at max_iter continues this many times more
    # ... only when its primal residual is at most this (nearly there); 0: always. 0.15 together with
    # rescue_iter_budget = 150 left a car braking at a junction for 36 steps in closed loop: off
    retry_prim_res_max: float = 0.0
    accept_prim_res: float = 5e-2  # a solve stopped at max_iter is used when its primal residual is this small
    # real-time budget of one warm-started solve, in OSQP (ADMM) iterations summed over its QPs
    # (deterministic, unlike a wall-clock deadline; ~0.01 ms each here): a further SQP iteration,
    # max_iter retry or verification re-solve only runs with the iterations left, and not at all
    # when fewer than budget_min_qp_iters are left (then the footprint check and the braking
    # fallback decide, as for any other iterate). 0: no budget. Cold starts are not budgeted.
    iter_budget_warm: int = 250
    budget_min_qp_iters: int = 25
    budget_safety_iters: int = 100  # the one re-solve beyond the budget when the footprint leaves early
    # CasADi
    ipopt_tol: float = 1e-7
    casadi_outer_cold: int = 3
    casadi_outer_warm: int = 1

    def to_dict(self) -> dict:
        d = asdict(self)
        d["lateral_points"] = [list(p) for p in self.lateral_points]
        d["front_points"] = [list(p) for p in self.front_points]
        return d


# ----------------------------------------------------------------------------------------------
# model
def bicycle_f(x: np.ndarray, u: np.ndarray, L: float = EGO_LENGTH) -> np.ndarray:
    """Continuous dynamics, x (..., 4), u (..., 2) -> x' (..., 4)."""
    beta = np.arctan(0.5 * np.tan(u[..., 1]))
    th = x[..., 2] + beta
    v = x[..., 3]
    return np.stack([v * np.cos(th), v * np.sin(th), v * np.sin(beta) / (L / 2), u[..., 0]], -1)


def bicycle_step(x: np.ndarray, u: np.ndarray, dt: float, L: float = EGO_LENGTH) -> np.ndarray:
    """One RK4 step of length dt (the MPC's discretisation)."""
    k1 = bicycle_f(x, u, L)
    k2 = bicycle_f(x + 0.5 * dt * k1, u, L)
    k3 = bicycle_f(x + 0.5 * dt * k2, u, L)
    k4 = bicycle_f(x + dt * k3, u, L)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def rollout(x0: np.ndarray, controls: np.ndarray, dt: float, L: float = EGO_LENGTH) -> np.ndarray:
    """x0 (4,), controls (T, 2) -> states (T+1, 4) with the RK4 discretisation of bicycle_step
    (compiled, `kernels.rk4_step`: this runs every SQP iteration)."""
    return kernels.rk4_rollout(np.asarray(x0, dtype=np.float64).reshape(NX),
                               np.ascontiguousarray(controls, dtype=np.float64).reshape(-1, NU), float(dt), float(L))


def rollout_clamped(x0: np.ndarray, controls: np.ndarray, dt: float, L: float = EGO_LENGTH):
    """Like rollout, but a deceleration that would make the speed negative within a stage is cut
    to stop exactly (the vehicle brakes to a standstill, it does not reverse). Returns
    (states (T+1, 4), controls (T, 2) as applied)."""
    U = np.array(controls, dtype=np.float64)
    v = float(x0[3])
    a = U[:, 0]
    # v_{k+1} = v_k + dt a_k exactly (RK4 of v' = a): clamp sequentially
    if len(a) and v + dt * float(np.min(np.cumsum(a))) < 0.0:
        for k in range(len(U)):
            if v + dt * a[k] < 0.0:
                a[k] = -v / dt
            v = v + dt * a[k]
    return rollout(x0, U, dt, L), U


def _f_jac(x, u, L):
    psi, v = x[:, 2], x[:, 3]
    td = np.tan(u[:, 1])
    beta = np.arctan(0.5 * td)
    dbeta = 0.5 * (1.0 + td ** 2) / (1.0 + 0.25 * td ** 2)
    th = psi + beta
    c, s = np.cos(th), np.sin(th)
    sb, cb = np.sin(beta), np.cos(beta)
    n = len(x)
    f = np.stack([v * c, v * s, v * sb / (L / 2), u[:, 0]], 1)
    Jx = np.zeros((n, NX, NX))
    Jx[:, 0, 2], Jx[:, 0, 3] = -v * s, c
    Jx[:, 1, 2], Jx[:, 1, 3] = v * c, s
    Jx[:, 2, 3] = sb / (L / 2)
    Ju = np.zeros((n, NX, NU))
    Ju[:, 0, 1] = -v * s * dbeta
    Ju[:, 1, 1] = v * c * dbeta
    Ju[:, 2, 1] = v * cb * dbeta / (L / 2)
    Ju[:, 3, 0] = 1.0
    return f, Jx, Ju


def linearize(xbar: np.ndarray, ubar: np.ndarray, dt: float, L: float = EGO_LENGTH):
    """Jacobians of the RK4 step at (xbar (T, 4), ubar (T, 2)) -> (A (T,4,4), B (T,4,2), c (T,4))
    with F(x, u) ~ A x + B u + c around the given points."""
    h = dt
    eye = np.eye(NX)[None]
    k1, A1, B1 = _f_jac(xbar, ubar, L)
    dk1x, dk1u = A1, B1
    k2, A2, B2 = _f_jac(xbar + 0.5 * h * k1, ubar, L)
    dk2x = A2 @ (eye + 0.5 * h * dk1x)
    dk2u = A2 @ (0.5 * h * dk1u) + B2
    k3, A3, B3 = _f_jac(xbar + 0.5 * h * k2, ubar, L)
    dk3x = A3 @ (eye + 0.5 * h * dk2x)
    dk3u = A3 @ (0.5 * h * dk2u) + B3
    k4, A4, B4 = _f_jac(xbar + h * k3, ubar, L)
    dk4x = A4 @ (eye + h * dk3x)
    dk4u = A4 @ (h * dk3u) + B4
    F = xbar + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    A = eye + h / 6.0 * (dk1x + 2 * dk2x + 2 * dk3x + dk4x)
    B = h / 6.0 * (dk1u + 2 * dk2u + 2 * dk3u + dk4u)
    c = F - np.einsum("kij,kj->ki", A, xbar) - np.einsum("kij,kj->ki", B, ubar)
    return A, B, c


def linearize_fast(xbar: np.ndarray, ubar: np.ndarray, dt: float, L: float = EGO_LENGTH):
    """linearize() exploiting the model's structure (only yaw and speed enter the dynamics):
    -> (A (T, 4, 4), B (T, 4, 2), F (T, 4)) with F the RK4 step at (xbar, ubar) (the affine term
    of linearize() is F - A xbar - B ubar). Compiled (`kernels.rk4_linearize`): it runs every SQP
    iteration; agrees with linearize() to rounding."""
    return kernels.rk4_linearize(np.ascontiguousarray(xbar, dtype=np.float64),
                                 np.ascontiguousarray(ubar, dtype=np.float64), float(dt), float(L))


def steer_for_curvature(kappa: np.ndarray, L: float = EGO_LENGTH, delta_max: float = math.pi / 4) -> np.ndarray:
    """Steady-state steering (rad) for a centre-of-gravity path curvature kappa (1/m)."""
    sb_max = math.sin(math.atan(0.5 * math.tan(delta_max)))
    beta = np.arcsin(np.clip(np.asarray(kappa) * L / 2, -sb_max, sb_max))
    return np.arctan(2.0 * np.tan(beta))


def slip_for_curvature(kappa: np.ndarray, L: float = EGO_LENGTH, delta_max: float = math.pi / 4) -> np.ndarray:
    sb_max = math.sin(math.atan(0.5 * math.tan(delta_max)))
    return np.arcsin(np.clip(np.asarray(kappa) * L / 2, -sb_max, sb_max))


def to_highway_env_action(a: float, delta: float, acceleration_range=(-5.0, 5.0),
                          steering_range=(-math.pi / 4, math.pi / 4)) -> np.ndarray:
    """ISO control (a m/s^2, delta rad, left +) -> highway-env ContinuousAction in [-1, 1]^2.

    highway-env's steering is positive to the RIGHT (its y axis points right), hence -delta.
    """
    def to_unit(x, rng):
        return float(np.clip(2.0 * (x - rng[0]) / (rng[1] - rng[0]) - 1.0, -1.0, 1.0))
    return np.array([to_unit(a, acceleration_range), to_unit(-delta, steering_range)], dtype=np.float32)


# ----------------------------------------------------------------------------------------------
# footprint
def footprint_corners(states: np.ndarray, length: float = EGO_LENGTH, width: float = EGO_WIDTH) -> np.ndarray:
    """states (K, >=3) x, y, yaw -> (K, 4, 2) rectangle corners (rear-right, front-right,
    front-left, rear-left), same frame."""
    return box_corners(np.asarray(states)[:, :3], length, width)


def footprint_violation(states: np.ndarray, polygon, length: float = EGO_LENGTH,
                        width: float = EGO_WIDTH, *, shapely_only: bool = False) -> np.ndarray:
    """Depth (m) by which each state's true footprint rectangle leaves `polygon` (0 when covered).

    states: (K, >=3) x, y, yaw in the polygon's frame (m, rad); polygon: shapely geometry or (M, 2).
    The depth is the larger of (a) the largest distance of a rectangle corner to the polygon (a
    corner outside) and (b) the largest penetration of a polygon vertex (any ring) into the
    rectangle, i.e. its distance to the rectangle's boundary (the polygon's boundary cutting into
    the footprint between the corners: a notch, a thin obstacle). Both are 0 exactly when the
    rectangle is covered. For a Polygon both run in one compiled pass (`kernels.footprint_depths`:
    even-odd point-in-polygon over the rings, point-segment distances), which the tests hold to
    shapely's answer; other geometries, and shapely_only=True (an independent check, e.g. the
    benchmark's), take shapely's point-in-polygon query and distances for the corners outside.
    """
    poly = polygon if isinstance(polygon, shapely.Geometry) else shapely.Polygon(np.asarray(polygon))
    X = np.asarray(states, dtype=np.float64).reshape(-1, np.shape(states)[-1])
    K = len(X)
    if K == 0:
        return np.zeros(0)
    if poly.is_empty:
        return np.full(K, np.inf)
    rings = None if shapely_only else _rings(poly)
    if rings is not None:  # a polygon: corners and vertices in one compiled pass
        return kernels.footprint_depths(np.ascontiguousarray(X[:, :3]), rings[0], rings[1], float(length),
                                        float(width), True)
    depth = _corner_depths(X, poly, length, width, shapely_only=True)
    V = shapely.get_coordinates(poly)  # every ring's vertices
    pen = kernels.vertex_penetration(np.ascontiguousarray(X[:, :3]), np.ascontiguousarray(V), float(length), float(width))
    return np.maximum(depth, pen)


def _rings(poly) -> tuple[np.ndarray, np.ndarray] | None:
    """A shapely Polygon's closed rings for `kernels.footprint_depths`: (coordinates (M, 2), ring
    starts (R+1,)); None for any other geometry (those take the shapely path)."""
    if not isinstance(poly, shapely.Polygon):
        return None
    for p, r in _RINGS_CACHE:  # the same corridor is checked several times per solve
        if p is poly:
            return r
    rings = shapely.get_rings(poly)
    V = np.ascontiguousarray(shapely.get_coordinates(rings))
    starts = np.zeros(len(rings) + 1, dtype=np.int64)
    np.cumsum(shapely.get_num_coordinates(rings), out=starts[1:])
    V.setflags(write=False)
    starts.setflags(write=False)
    _RINGS_CACHE.insert(0, (poly, (V, starts)))
    del _RINGS_CACHE[8:]
    return V, starts


_RINGS_CACHE: list = []  # (polygon, rings) of the last polygons checked, newest first (shapely geometries are immutable)


def _corner_depths(X: np.ndarray, poly, length: float, width: float, shapely_only: bool = False) -> np.ndarray:
    """(K,) the largest distance (m) of each state's footprint corner outside poly (0: all four in):
    one point-in-polygon query for all corners, distances only for those outside (shapely; the
    compiled `kernels.footprint_depths` for a Polygon)."""
    rings = None if shapely_only else _rings(poly)
    if rings is not None:
        return kernels.footprint_depths(np.ascontiguousarray(X[:, :3]), rings[0], rings[1], float(length),
                                        float(width), False)
    corners = footprint_corners(X, length, width).reshape(-1, 2)
    shapely.prepare(poly)
    out = ~shapely.intersects_xy(poly, corners[:, 0], corners[:, 1])
    d = np.zeros(len(corners))
    if out.any():
        d[out] = shapely.distance(shapely.points(corners[out]), poly)
    return d.reshape(len(X), 4).max(1)


def corner_depth(states: np.ndarray, polygon, length: float = EGO_LENGTH, width: float = EGO_WIDTH) -> float:
    """The largest distance (m) of a footprint corner outside `polygon` over all states (K, >=3),
    polygon frame: part (a) of `footprint_violation` alone, a quarter of its cost (a screen for
    guesses metres outside, not a footprint check)."""
    X = np.asarray(states, dtype=np.float64)
    return float(_corner_depths(X, polygon, length, width).max()) if len(X) else 0.0


# ----------------------------------------------------------------------------------------------
# stage geometry (shared by both backends)
@dataclass
class StageData:
    """Per-stage corridor data from the current guess (stages 1..T, ego frame)."""

    r: np.ndarray  # (T, 2) centre-line point of the vehicle centre
    n: np.ndarray  # (T, 2) left normal there
    s: np.ndarray  # (T,) arc length of the vehicle centre
    yaw_ref: np.ndarray  # (T,)
    v_ref: np.ndarray  # (T,)
    v_cap: np.ndarray  # (T,) stop-line speed cap
    pt_n: np.ndarray  # (T, P, 2) normals at the body points' projections
    pt_nr: np.ndarray  # (T, P) n . r at the projections
    pt_lo: np.ndarray  # (T, P) lateral bounds (m, left +), margins applied
    pt_hi: np.ndarray
    pt_lo_hard: np.ndarray  # without margins (hard stages)
    pt_hi_hard: np.ndarray
    fr_t: np.ndarray  # (T, F, 2) tangents at the front points' projections
    fr_off: np.ndarray  # (T, F) progress = fr_off + t . c
    s_stop: float  # the front points' stop line (arc length, margins applied)
    s_pts: np.ndarray
    pt_g0: np.ndarray  # (T, P) lateral offsets of the body points at the guess
    s_all: np.ndarray | None = None  # (T, 1+P+F) projections (centre, body points): the next estimate

    def hard_violation(self, hard_stages: int) -> float:
        """How far (m) the guess's body points are outside the hard (margin-free) bounds in the
        first `hard_stages` stages."""
        k = max(0, min(int(hard_stages), len(self.pt_g0)))
        if k == 0:
            return 0.0
        g = self.pt_g0[:k]
        return float(max(0.0, np.max(self.pt_lo_hard[:k] - g), np.max(g - self.pt_hi_hard[:k])))  # (T, P) projections, for the next guess's search window


@dataclass(frozen=True)
class StopLine:
    """Where the front bumper must stop (arc length along the centre line, m) and the deceleration
    the speed cap assumes. overrun: the corridor is shorter than the shortest possible stop from
    the current speed, so the line was moved to that stop (the plan leaves the corridor's far end
    and says so)."""

    s_front: float
    a_cap: float
    overrun: bool
    s_nominal: float


def braking_distance(v0: float, a0: float, cfg: MPCConfig) -> float:
    """Distance (m) to stand still braking as hard as allowed (jerk-limited ramp from a0 to a_min)."""
    v, a, d = max(0.0, float(v0)), float(a0), 0.0
    for _ in range(10000):
        if v <= 0.0:
            break
        a = max(cfg.a_min, a - cfg.jerk_max * cfg.dt)
        vn = max(0.0, v + a * cfg.dt)
        d += 0.5 * (v + vn) * cfg.dt
        v = vn
    return d


def stop_line(cor: Corridor, v0: float, a_prev: float, cfg: MPCConfig) -> StopLine:
    nominal = float(cor.usable_length) - cfg.stop_margin_m
    s_min = cfg.length_m / 2 + braking_distance(v0, a_prev, cfg) + cfg.overrun_margin_m
    if s_min > nominal:
        return StopLine(s_min, abs(cfg.a_min), True, nominal)
    return StopLine(nominal, cfg.a_stop, False, nominal)


def admissible_speed(cor: Corridor, a_prev: float, cfg: MPCConfig, v_hi: float = 60.0) -> float:
    """The largest speed (m/s) from which the car can still stop inside the corridor (the stop line
    of `stop_line` is then not an overrun), for the current acceleration a_prev."""
    nominal = float(cor.usable_length) - cfg.stop_margin_m
    room = nominal - cfg.length_m / 2 - cfg.overrun_margin_m
    if room <= 0.0:
        return 0.0
    lo, hi = 0.0, float(v_hi)
    if braking_distance(hi, a_prev, cfg) <= room:
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if braking_distance(mid, a_prev, cfg) <= room:
            lo = mid
        else:
            hi = mid
    return lo


@functools.lru_cache(maxsize=16)
def _body_points(lateral_points: tuple, front_points: tuple):
    """(P (nP, 2), F (nF, 2), front points all at the centre?, body points B: P, then F unless
    they are at the centre) of the config's point tuples, body frame m (built once per config)."""
    P = np.asarray(lateral_points, dtype=np.float64)
    F = np.asarray(front_points, dtype=np.float64)
    f_is_c = bool(np.all(F == 0.0))  # front point(s) at the centre: the centre's projection
    B = P if f_is_c else np.concatenate([P, F], 0)
    for a in (P, F, B):
        a.setflags(write=False)
    return P, F, f_is_c, B


def inside_margin(lo: np.ndarray, hi: np.ndarray, kappa: np.ndarray, cfg: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Section bounds (lo right, hi left of the centre line, m) with the bound on the inside of each
    curve (curvature kappa (1/m): > 0 left-hand, inside on the left) moved in by
    cfg.inside_margin_m where |kappa| > cfg.inside_margin_kappa (on the curves of
    cfg.inside_margin_sides), as far as the section is wider than the car + 0.1 m."""
    if cfg.inside_margin_sides not in ("both", "right", "left"):
        raise ValueError(f"unknown MPCConfig.inside_margin_sides {cfg.inside_margin_sides!r}; "
                         f"expected 'both', 'right' or 'left'")
    room = np.maximum(hi - lo - (cfg.width_m + 0.1), 0.0)
    add = np.minimum(float(cfg.inside_margin_m), room)
    k = float(cfg.inside_margin_kappa)
    right = (kappa < -k) & (cfg.inside_margin_sides != "left")
    left = (kappa > k) & (cfg.inside_margin_sides != "right")
    return lo + np.where(right, add, 0.0), hi - np.where(left, add, 0.0)


def stage_data(cor: Corridor, X: np.ndarray, cfg: MPCConfig, target_speed: float,
               s_pts_guess: np.ndarray | None = None, stop: StopLine | None = None,
               tight: np.ndarray | None = None) -> StageData:
    """Assign the corridor geometry to the stages of the guess X (T+1, 4) (ego frame: m, rad, m/s).

    Per stage k = 1..T: the vehicle centre and the body points are projected onto the centre line
    (a local search from the previous assignment `s_pts_guess` (T, 1+P+F), its `s_all`, or else
    from the guess's own path length); at the centre's projection the reference point, normal,
    yaw (heading minus the steady-state slip for the curvature) and speed (the target, the
    curvature limit a second ahead and the stop-line cap, whichever is least); at each lateral
    body point's projection its normal and lateral bounds (the tightest windowed section there,
    and never past the last passable section), at each front point's the tangent and progress
    offset. tight (T, P, 2): extra margins on the body points' lower / upper lateral bounds
    (footprint verification). The arithmetic runs in one compiled pass (`kernels.stage_geometry`)."""
    T = cfg.horizon
    X = np.asarray(X, dtype=np.float64)
    P, F, f_is_c, B = _body_points(cfg.lateral_points, cfg.front_points)
    nP, nF, nB = len(P), len(F), len(B)
    if s_pts_guess is not None and np.shape(s_pts_guess) == (T, 1 + nP + nF):
        est = s_pts_guess[:, :1 + nB]
    else:
        s_est = np.cumsum(np.hypot(np.diff(X[:, 0]), np.diff(X[:, 1])))
        est = np.concatenate([s_est[:, None], s_est[:, None] + B[None, :, 0]], 1)
    if stop is None:
        stop = stop_line(cor, float(X[0, 3]), 0.0, cfg)
    lo_w, hi_w = cor.windowed_bounds(cfg.bound_window_m)
    if cfg.inside_margin_m > 0:
        lo_w, hi_w = inside_margin(lo_w, hi_w, cor.curvature, cfg)
    M, DM = cor.fields()
    D, L2s, LOT, HIT = cor.segments()
    # beyond the last passable section (the usable length) the corridor is too narrow or unknown:
    # points there (an overrun) keep the bounds of the last passable section
    s_pass = max(cor.s[0], min(cor.usable_length, cor.length) - 1e-6)
    e = np.empty
    r, n, ptn, ft = e((T, 2)), e((T, 2)), e((T, nP, 2)), e((T, nF, 2))
    s_c, yaw, vref, vcap = e(T), e(T), e(T), e(T)
    nr, lo, hi, lo_h, hi_h, g0 = e((T, nP)), e((T, nP)), e((T, nP)), e((T, nP)), e((T, nP)), e((T, nP))
    foff, s_all = e((T, nF)), e((T, 1 + nP + nF))
    kernels.stage_geometry(
        X, B, nP, nF, f_is_c, np.ascontiguousarray(est, dtype=np.float64),
        cor.centre, cor.s, D, L2s, LOT, HIT, M, DM, lo_w, hi_w, cor.curvature,
        float(s_pass), float(stop.s_front), float(stop.a_cap), cfg.length_m / 2, cfg.wheelbase_m, cfg.delta_max,
        float(target_speed), cfg.a_lat_max, cfg.lat_margin_m,
        _NO_TIGHT if tight is None else np.asarray(tight, dtype=np.float64),
        r, n, s_c, yaw, vref, vcap, ptn, nr, lo, hi, lo_h, hi_h, ft, foff, g0, s_all)
    return StageData(r=r, n=n, s=s_c, yaw_ref=yaw, v_ref=vref, v_cap=vcap, pt_n=ptn, pt_nr=nr,
                     pt_lo=lo, pt_hi=hi, pt_lo_hard=lo_h, pt_hi_hard=hi_h, fr_t=ft, fr_off=foff,
                     s_stop=stop.s_front, s_pts=s_all[:, 1:1 + nP], pt_g0=g0, s_all=s_all)


_NO_TIGHT = np.zeros((0, 0, 0))


# ----------------------------------------------------------------------------------------------
# the linearised QP
class LinearMPCQP:
    """Sparse structure of the linearised MPC QP, built once per configuration.

    Variables z = [x_0..x_T (4 each), u_0..u_{T-1} (2 each), s_1..s_T (corridor slacks),
    sv_1..sv_T (speed-cap slacks)]; OSQP form: min 1/2 z'Pz + q'z s.t. l <= Az <= u.
    `values_step(...)` fills P's and A's data in the CSC order of the matrices built here (index
    maps and constant parts prepared once), so OSQP is updated in place (`update(Px=..., Ax=...)`)
    without re-analysing the pattern.
    """

    def __init__(self, cfg: MPCConfig):
        self.cfg = cfg
        T = cfg.horizon
        self.T = T
        self.nP = len(cfg.lateral_points)
        self.nF = len(cfg.front_points)
        self.ix = lambda k: NX * k
        self.off_u = NX * (T + 1)
        self.off_sc = self.off_u + NU * T
        self.off_sv = self.off_sc + T
        self.n = self.off_sv + T
        self._build_A()
        self._build_P()
        self._prepare_fast()

    # --- A -----------------------------------------------------------------------------------
    def _build_A(self):
        T = self.T
        rows, cols = [], []
        row = 0
        blocks = {}

        def add(r, c):
            rows.append(np.asarray(r).ravel())
            cols.append(np.asarray(c).ravel())

        def start(name):
            blocks[name] = [sum(len(r) for r in rows), None, row]

        def end(name, nrows):
            blocks[name][1] = sum(len(r) for r in rows)
            blocks[name].append(nrows)

        # init
        start("init")
        add(np.arange(NX), np.arange(NX))
        end("init", NX)
        row += NX
        self.row_init = slice(0, NX)
        # dynamics: x_{k+1} - A x_k - B u_k = c
        start("dyn_eye")
        k = np.arange(T)
        r_dyn = row + NX * k[:, None] + np.arange(NX)[None]  # (T, 4)
        add(r_dyn, NX * (k[:, None] + 1) + np.arange(NX)[None])
        end("dyn_eye", 0)
        start("dyn_A")
        add(np.broadcast_to(r_dyn[:, :, None], (T, NX, NX)),
            np.broadcast_to((NX * k)[:, None, None] + np.arange(NX)[None, None, :], (T, NX, NX)))
        end("dyn_A", 0)
        start("dyn_B")
        add(np.broadcast_to(r_dyn[:, :, None], (T, NX, NU)),
            np.broadcast_to((self.off_u + NU * k)[:, None, None] + np.arange(NU)[None, None, :], (T, NX, NU)))
        end("dyn_B", 0)
        self.row_dyn = slice(row, row + NX * T)
        row += NX * T
        # input bounds
        start("inp")
        add(row + np.arange(NU * T), self.off_u + np.arange(NU * T))
        end("inp", NU * T)
        self.row_inp = slice(row, row + NU * T)
        row += NU * T
        # rates
        start("rate")
        add(row + np.arange(NU * T), self.off_u + np.arange(NU * T))
        add(row + np.arange(NU, NU * T), self.off_u + np.arange(NU * (T - 1)))
        end("rate", NU * T)
        self.row_rate = slice(row, row + NU * T)
        row += NU * T
        # speed: 0 <= v_k - sv_k <= min(cap_k, v_max) (hard v >= 0, soft stop-line cap; since
        # cap >= 0 the optimal slack max(0, v - cap) never exceeds v)
        ks = np.arange(1, T + 1)
        start("cap")
        add(row + np.arange(T), NX * ks + 3)
        add(row + np.arange(T), self.off_sv + np.arange(T))
        end("cap", T)
        self.row_cap = slice(row, row + T)
        row += T
        # corridor rows per stage: P lower, P upper, F stop
        nP, nF = self.nP, self.nF
        per = 2 * nP + nF
        rc = row + per * np.arange(T)[:, None] + np.arange(per)[None]  # (T, per)
        start("corr_x")
        add(np.broadcast_to(rc[:, :, None], (T, per, 3)),
            np.broadcast_to((NX * ks)[:, None, None] + np.arange(3)[None, None, :], (T, per, 3)))
        end("corr_x", 0)
        start("corr_s")
        add(rc, np.broadcast_to((self.off_sc + np.arange(T))[:, None], (T, per)))
        end("corr_s", per * T)
        self.row_corr = slice(row, row + per * T)
        self.corr_per = per
        row += per * T
        # slack bounds
        start("slack")
        add(row + np.arange(2 * T), self.off_sc + np.arange(2 * T))
        end("slack", 2 * T)
        self.row_slack = slice(row, row + 2 * T)
        row += 2 * T
        self.m = row
        R = np.concatenate(rows)
        C = np.concatenate(cols)
        nnz = len(R)
        M = sp.csc_matrix((np.arange(1, nnz + 1, dtype=np.float64), (R, C)), shape=(self.m, self.n))
        if M.nnz != nnz:
            raise RuntimeError("duplicate entries in the QP pattern")
        self.A_perm = (M.data - 1).astype(np.int64)  # csc position -> coo index
        self.A_indices, self.A_indptr = M.indices.copy(), M.indptr.copy()
        self.A_blocks = {kname: slice(v[0], v[1]) for kname, v in blocks.items()}
        self._A_coo_vals = np.zeros(nnz)
        # fixed values
        v = self._A_coo_vals
        v[self.A_blocks["init"]] = 1.0
        v[self.A_blocks["dyn_eye"]] = 1.0
        v[self.A_blocks["inp"]] = 1.0
        rb = self.A_blocks["rate"]
        v[rb.start:rb.start + NU * T] = 1.0
        v[rb.start + NU * T:rb.stop] = -1.0
        cb = self.A_blocks["cap"]
        v[cb.start:cb.start + T] = 1.0
        v[cb.start + T:cb.stop] = -1.0
        sgn = np.concatenate([np.ones(nP), -np.ones(nP), -np.ones(nF)])
        v[self.A_blocks["corr_s"]] = np.broadcast_to(sgn[None], (T, per)).ravel()
        v[self.A_blocks["slack"]] = 1.0

    # --- P -----------------------------------------------------------------------------------
    def _build_P(self):
        T = self.T
        ks = np.arange(1, T + 1)
        rows, cols = [], []
        # per stage: (x,x), (x,y), (y,y), (yaw,yaw), (v,v)
        b = NX * ks
        rows += [b, b, b + 1, b + 2, b + 3]
        cols += [b, b + 1, b + 1, b + 2, b + 3]
        iu = self.off_u + np.arange(NU * T)
        rows += [iu]
        cols += [iu]
        rows += [iu[:-NU]]
        cols += [iu[NU:]]
        isl = self.off_sc + np.arange(2 * T)
        rows += [isl]
        cols += [isl]
        R = np.concatenate(rows)
        C = np.concatenate(cols)
        nnz = len(R)
        M = sp.csc_matrix((np.arange(1, nnz + 1, dtype=np.float64), (R, C)), shape=(self.n, self.n))
        if M.nnz != nnz:
            raise RuntimeError("duplicate entries in the P pattern")
        self.P_perm = (M.data - 1).astype(np.int64)
        self.P_indices, self.P_indptr = M.indices.copy(), M.indptr.copy()
        self._P_nnz = nnz

    # --- values --------------------------------------------------------------------------------
    def stage_weights(self) -> np.ndarray:
        w = np.ones(self.T)
        w[-1] = self.cfg.terminal_weight
        return w

    # --- fast per-iteration assembly (step form) ---------------------------------------------
    def _prepare_fast(self):
        """Constant parts and CSC index maps of the step-form QP data (computed once)."""
        cfg, T = self.cfg, self.T
        cs = cfg.cost_scale
        w = self.stage_weights()
        self._w = w
        # P: constant entries (scaled) in CSC order; the position block is filled per solve
        inv = np.empty(self._P_nnz, dtype=np.int64)
        inv[self.P_perm] = np.arange(self._P_nnz)
        coo = np.zeros(self._P_nnz)
        o = 3 * T
        coo[o:o + T] = 2.0 * cfg.w_yaw * w; o += T
        coo[o:o + T] = 2.0 * cfg.w_v * w; o += T
        du = np.tile([cfg.w_a, cfg.w_delta], T) + 2 * np.tile([cfg.w_da, cfg.w_ddelta], T)
        du[-NU:] -= np.array([cfg.w_da, cfg.w_ddelta])
        coo[o:o + NU * T] = 2.0 * du; o += NU * T
        coo[o:o + NU * (T - 1)] = -2.0 * np.tile([cfg.w_da, cfg.w_ddelta], T - 1); o += NU * (T - 1)
        coo[o:o + T] = 2.0 * cfg.q_corridor; o += T
        coo[o:o + T] = 2.0 * cfg.q_speed
        self._Px0 = (coo * cs)[self.P_perm]
        self._pi_xx, self._pi_xy, self._pi_yy = inv[0:T], inv[T:2 * T], inv[2 * T:3 * T]
        # A: constant values in CSC order, index maps of the variable blocks
        invA = np.empty(len(self.A_perm), dtype=np.int64)
        invA[self.A_perm] = np.arange(len(self.A_perm))
        self._Ax0 = self._A_coo_vals.copy()
        self._Ax0[self.A_blocks["dyn_A"]] = 0.0
        self._Ax0[self.A_blocks["dyn_B"]] = 0.0
        self._Ax0[self.A_blocks["corr_x"]] = 0.0
        self._Ax0 = self._Ax0[self.A_perm]
        self._ai_dynA = invA[np.arange(self.A_blocks["dyn_A"].start, self.A_blocks["dyn_A"].stop)]
        self._ai_dynB = invA[np.arange(self.A_blocks["dyn_B"].start, self.A_blocks["dyn_B"].stop)]
        self._ai_corr = invA[np.arange(self.A_blocks["corr_x"].start, self.A_blocks["corr_x"].stop)]
        # the dynamics' identity and B entries that never change: A[3,3] = 1 etc. are all filled
        # per solve from linearize (A, B dense 4x4 / 4x2 blocks)
        # bounds: constant parts (absolute values; the row values at z_bar are subtracted per solve)
        inf = np.inf
        l0 = np.zeros(self.m)
        u0 = np.zeros(self.m)
        self._umin = np.tile([cfg.a_min, -cfg.delta_max], T)
        self._umax = np.tile([cfg.a_max, cfg.delta_max], T)
        rate = np.array([cfg.jerk_max, cfg.delta_rate_max]) * cfg.dt
        self._lr = np.tile(-rate, T)
        self._ur = np.tile(rate, T)
        l0[self.row_slack] = 0.0
        u0[self.row_slack] = inf
        self._l0, self._u0 = l0, u0
        self._Pb = np.asarray(cfg.lateral_points, dtype=np.float64)
        self._Fb = np.asarray(cfg.front_points, dtype=np.float64)
        self._Pb.setflags(write=False)
        self._Fb.setflags(write=False)
        self._stop_off = cfg.length_m / 2 - self._Fb[:, 0]
        self._wdu = np.array([cfg.w_da, cfg.w_ddelta])

    def values_step(self, x0, u_prev, A, B, F, Xbar, Ubar, sd: StageData, hard_stages: int, trust=None,
                    rate_relax: tuple[int, float] | None = None):
        """The step-form QP data at z_bar = (Xbar, Ubar, 0, 0), in this structure's CSC order:
        -> (Px, q, Ax, l, u, J_bar) for min 1/2 dz'P dz + q'dz s.t. l <= A dz <= u, where q is
        the cost gradient at z_bar and l, u the bounds minus the rows' values at z_bar (all
        scaled by cost_scale where the cost enters), J_bar the unscaled absolute cost at z_bar.
        F: the RK4 steps at (Xbar[:-1], Ubar) (linearize_fast). trust: (a, delta) half-widths of
        the trust region around Ubar (None: none); rate_relax: (stages, factor), wider rate
        limits for the first stages. Filled in one compiled pass (`kernels.qp_step_values`)."""
        cfg = self.cfg
        f64 = np.float64
        Px, g, Ax = np.empty(self._P_nnz), np.empty(self.n), np.empty(len(self.A_perm))
        l, u = np.empty(self.m), np.empty(self.m)
        ta, td = (-1.0, -1.0) if trust is None else (float(trust[0]), float(trust[1]))
        rs, rf = (0, 1.0) if rate_relax is None else (int(rate_relax[0]), float(rate_relax[1]))
        J = kernels.qp_step_values(
            np.asarray(x0, dtype=f64), np.asarray(u_prev, dtype=f64), A, B, F, Xbar, Ubar,
            sd.r, sd.n, sd.yaw_ref, sd.v_ref, sd.v_cap, sd.pt_n, sd.pt_nr, sd.pt_lo, sd.pt_hi, sd.pt_lo_hard,
            sd.pt_hi_hard, sd.fr_t, sd.fr_off, float(sd.s_stop), int(hard_stages), ta, td, rs, rf,
            self._w, self._Px0, self._pi_xx, self._pi_xy, self._pi_yy, self._Ax0, self._ai_dynA, self._ai_dynB,
            self._ai_corr, self._l0, self._u0, self._umin, self._umax, self._lr, self._ur, self._Pb, self._Fb,
            self._stop_off, self._wdu, cfg.w_lat, cfg.w_yaw, cfg.w_v, cfg.w_a, cfg.w_delta, cfg.rho_corridor,
            cfg.rho_speed, cfg.v_max, cfg.cost_scale, self.row_dyn.start, self.row_inp.start, self.row_rate.start,
            self.row_cap.start, self.row_corr.start, self.row_slack.start, self.off_u, self.off_sc, self.off_sv,
            self.n, Px, g, Ax, l, u)
        return Px, g, Ax, l, u, J

    def dual_shift_index(self, n_shift: int) -> np.ndarray:
        """Index idx (m,) so that y_new = y_old[idx] moves the constraint duals `n_shift` stages
        earlier (the last stages repeat the old last stage), matching a shifted primal guess.
        Built once per shift (read-only)."""
        n_shift = max(0, int(n_shift))
        cache = self.__dict__.setdefault("_shift_cache", {})
        idx = cache.get(n_shift)
        if idx is None:
            idx = cache[n_shift] = self._dual_shift_index(n_shift)
            idx.setflags(write=False)
        return idx

    def _dual_shift_index(self, n_shift: int) -> np.ndarray:
        idx = np.arange(self.m)
        if n_shift <= 0:
            return idx
        T = self.T
        def shift(block: slice, per: int):
            rows = np.arange(block.start, block.stop).reshape(T, per)
            src = np.minimum(np.arange(T) + n_shift, T - 1)
            idx[block.start:block.stop] = rows[src].ravel()
        shift(self.row_dyn, NX)
        shift(self.row_inp, NU)
        shift(self.row_rate, NU)
        shift(self.row_cap, 1)
        shift(self.row_corr, self.corr_per)
        shift(slice(self.row_slack.start, self.row_slack.start + T), 1)
        shift(slice(self.row_slack.start + T, self.row_slack.stop), 1)
        return idx

    def matrices(self, Px, Ax):
        """scipy CSC matrices (P upper triangular, A) from data vectors in this structure's order."""
        P = sp.csc_matrix((Px, self.P_indices, self.P_indptr), shape=(self.n, self.n))
        A = sp.csc_matrix((Ax, self.A_indices, self.A_indptr), shape=(self.m, self.n))
        return P, A

    def unpack(self, z):
        T = self.T
        X = z[:self.off_u].reshape(T + 1, NX)
        U = z[self.off_u:self.off_sc].reshape(T, NU)
        return X, U, z[self.off_sc:self.off_sv], z[self.off_sv:]

    def pack(self, X, U, sc=None, sv=None):
        T = self.T
        return np.concatenate([X.ravel(), U.ravel(), np.zeros(T) if sc is None else sc,
                               np.zeros(T) if sv is None else sv])


# ----------------------------------------------------------------------------------------------
@dataclass
class MPCResult:
    """MPC output. states (T+1, 4): x, y, yaw, v (ego frame) from rolling the controls through the
    nonlinear model; controls (T, 2): a, delta (ISO, left +); times (T+1,) s.

    ok: a usable solution (possibly with slack); status: "ok", "ok_soft" (slack used or hard stages
    relaxed), "braking:<reason>" for the fallback. footprint_depth (T+1,) m outside the corridor.
    """

    states: np.ndarray
    controls: np.ndarray
    times: np.ndarray
    ok: bool
    status: str
    backend: str
    iterations: int = 0  # solver iterations (sum over SQP / outer iterations)
    sqp_iterations: int = 0
    solve_ms: float = 0.0
    objective: float = float("nan")
    max_slack_m: float = 0.0
    max_speed_slack: float = 0.0
    footprint_depth: np.ndarray | None = None
    solver_status: str = ""
    qp_states: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    @property
    def max_violation_m(self) -> float:
        return float(np.max(self.footprint_depth)) if self.footprint_depth is not None else float("nan")


def braking_trajectory(x0: np.ndarray, u_prev: np.ndarray, cfg: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Full braking (jerk-limited ramp to a_min) holding the current steering; stops at v = 0."""
    T = cfg.horizon
    U = np.zeros((T, NU))
    a = float(np.clip(u_prev[0], cfg.a_min, cfg.a_max))
    X = np.empty((T + 1, NX))
    X[0] = x0
    X[0, 3] = max(0.0, X[0, 3])
    d = float(np.clip(u_prev[1], -cfg.delta_max, cfg.delta_max))
    for k in range(T):
        a = max(cfg.a_min, a - cfg.jerk_max * cfg.dt)
        v = X[k, 3]
        ak = a if v + a * cfg.dt >= 0 else -v / cfg.dt
        U[k] = (ak, d)
        X[k + 1] = bicycle_step(X[k], U[k], cfg.dt, cfg.wheelbase_m)
        X[k + 1, 3] = max(0.0, X[k + 1, 3])
    return X, U


def rate_feasible(U: np.ndarray, u_prev: np.ndarray, cfg: MPCConfig) -> np.ndarray:
    """U (T, 2) clipped into the input bounds and, stage by stage, into the rate limits from u_prev."""
    lo = np.array([cfg.a_min, -cfg.delta_max])
    hi = np.array([cfg.a_max, cfg.delta_max])
    r = np.array([cfg.jerk_max, cfg.delta_rate_max]) * cfg.dt
    out = np.clip(np.asarray(U, dtype=np.float64), lo, hi)
    prev = np.asarray(u_prev, dtype=np.float64)
    du = np.diff(np.vstack([prev[None], out]), axis=0)
    if np.all(np.abs(du) <= r + 1e-12):
        return out
    # sequential, in scalar maths (numpy's per-call overhead dominates on 2-vectors)
    (ra, rd), (la, ld), (ha, hd) = r.tolist(), lo.tolist(), hi.tolist()
    pa, pd = prev.tolist()
    rows = out.tolist()
    for k, (a, d) in enumerate(rows):
        pa = min(max(a, max(pa - ra, la)), min(pa + ra, ha))
        pd = min(max(d, max(pd - rd, ld)), min(pd + rd, hd))
        rows[k] = (pa, pd)
    return np.array(rows, dtype=np.float64).reshape(out.shape)


def path_distance(X: np.ndarray) -> np.ndarray:
    """Cumulative distance travelled along the states X (T+1, >= 2: x, y in m) per stage (T+1,) m,
    0 at stage 0."""
    X = np.asarray(X)
    return np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(X[:, 0]), np.diff(X[:, 1])))])


def brake_along_path(x0: np.ndarray, u_prev: np.ndarray, X: np.ndarray, U: np.ndarray, cfg: MPCConfig):
    """Brake as hard as allowed (jerk-limited ramp from u_prev's acceleration to a_min) while
    steering as the planned trajectory (X, U) does at the same distance travelled: for the
    kinematic bicycle the path depends on the steering per distance only, so the car follows the
    planned path and stops on it after its braking distance. Returns (states, controls)."""
    T, dt = cfg.horizon, cfg.dt
    d_plan = path_distance(X)
    U_delta = np.ascontiguousarray(np.asarray(U, dtype=np.float64)[:, 1])
    a0 = float(np.clip(u_prev[0], cfg.a_min, cfg.a_max))
    d0 = float(np.clip(u_prev[1], -cfg.delta_max, cfg.delta_max))
    # the scalar loop, compiled (corridor_planner.kernels)
    return kernels.brake_along_path(np.asarray(x0, dtype=np.float64).reshape(NX), a0, d0, d_plan, U_delta, int(T),
                                    float(dt), float(cfg.a_min), float(cfg.jerk_max), float(cfg.delta_rate_max * dt),
                                    float(cfg.wheelbase_m))


def creep_along_path(x0: np.ndarray, u_prev: np.ndarray, X: np.ndarray, U: np.ndarray, s_stop: float,
                     v_max: float, decel: float, cfg: MPCConfig) -> tuple[np.ndarray, np.ndarray]:
    """Drive along the planned path of (X, U) (ego frame, m, rad, m/s; steering as the plan does at
    the same distance travelled, as `brake_along_path`) at most at v_max (m/s), and stop once
    s_stop metres are covered, braking at `decel` (m/s^2 > 0) towards it (so at the horizon's end
    it can still stop before s_stop at that rate); accelerations within [a_min, a_max], increases
    jerk-limited from u_prev's. Returns (states (T+1, 4), controls (T, 2))."""
    T, dt, L = cfg.horizon, cfg.dt, cfg.wheelbase_m
    X = np.asarray(X, dtype=np.float64)
    d_plan = path_distance(X)
    U_delta = np.asarray(U, dtype=np.float64)[:, 1]
    Xc = np.empty((T + 1, NX))
    Uc = np.zeros((T, NU))
    Xc[0] = np.asarray(x0, dtype=np.float64).reshape(NX)
    Xc[0, 3] = max(0.0, Xc[0, 3])
    a = float(np.clip(u_prev[0], cfg.a_min, cfg.a_max))
    d_prev = float(np.clip(u_prev[1], -cfg.delta_max, cfg.delta_max))
    rate, jerk = float(cfg.delta_rate_max * dt), float(cfg.jerk_max * dt)
    dist = 0.0
    for k in range(T):
        v = float(Xc[k, 3])
        room = max(0.0, float(s_stop) - dist)
        v_ok = min(float(v_max), math.sqrt(2.0 * float(decel) * room))
        a_want = float(np.clip((v_ok - v) / dt, cfg.a_min, cfg.a_max))
        a = min(a_want, a + jerk)  # jerk-limited up, not down (it is a fallback: braking comes first)
        if v + a * dt < 0.0:
            a = -v / dt
        d_mid = dist + 0.5 * max(0.0, v * dt + 0.5 * a * dt * dt)
        j = min(max(int(np.searchsorted(d_plan, d_mid, side="right")) - 1, 0), T - 1)
        dk = min(max(float(U_delta[j]), d_prev - rate), d_prev + rate)
        Uc[k] = a, dk
        nx, ny, npsi, nv = kernels.rk4_step(Xc[k, 0], Xc[k, 1], Xc[k, 2], v, a, dk, dt, L)
        Xc[k + 1] = nx, ny, npsi, max(0.0, nv)
        dist += math.hypot(nx - Xc[k, 0], ny - Xc[k, 1])
        d_prev = dk
    return Xc, Uc


def braked_along(x0: np.ndarray, u_prev: np.ndarray, X: np.ndarray, U: np.ndarray, cor: Corridor,
                 cfg: MPCConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """brake_along_path on the path of (X, U) and its footprint depth in `cor`: (states, controls,
    depth per stage (m)); the candidates of the braking fallbacks."""
    Xb, Ub = brake_along_path(x0, u_prev, np.asarray(X), U, cfg)
    return Xb, Ub, footprint_violation(Xb, cor.polygon, cfg.length_m, cfg.width_m)


def initial_guess(x0: np.ndarray, cor: Corridor, cfg: MPCConfig, target_speed: float,
                  stop: StopLine | None = None):
    """Cold start: drive along the centre line at a feasible speed profile with feed-forward steering."""
    T, dt = cfg.horizon, cfg.dt
    X = np.empty((T + 1, NX))
    U = np.zeros((T, NU))
    X[0] = x0
    s = 0.0
    v = float(x0[3])
    if stop is None:
        stop = stop_line(cor, float(x0[3]), 0.0, cfg)
    # the speed profile (scalar maths), then the geometry at all its arc lengths at once
    s_k, acc = np.empty(T), np.empty(T)
    for k in range(T):
        room = max(0.0, stop.s_front - cfg.length_m / 2 - s)
        vc = min(target_speed, math.sqrt(2 * stop.a_cap * room))
        a = min(max((vc - v) / dt, cfg.a_min), cfg.a_max)
        vn = max(0.0, v + a * dt)
        s += 0.5 * (v + vn) * dt
        v = vn
        s_k[k], acc[k] = s, a
        X[k + 1, 3] = v
    f = cor.interp_fields(s_k)  # centre x, y, heading, curvature, lo, hi
    kap = f[:, 3]
    U[:, 0] = acc
    U[:, 1] = steer_for_curvature(kap, cfg.wheelbase_m, cfg.delta_max)
    X[1:, :2] = f[:, :2]
    X[1:, 2] = f[:, 2] - slip_for_curvature(kap, cfg.wheelbase_m, cfg.delta_max)
    return X, U


# ----------------------------------------------------------------------------------------------
class QPData:
    """One QP as handed to OSQP, in step form: z = z_bar + dz, min 1/2 dz'P dz + q'dz s.t.
    l <= A dz <= u (P upper triangular CSC). The step form keeps every row's magnitude small, so
    OSQP's relative tolerances mean millimetres, not a fraction of the distance from the ego.
    Px, Ax: the matrices' data in the structure's CSC order (P, A are built from them on use).
    const: objective of the absolute problem at z_bar (objective = const + step objective);
    P, q and const include MPCConfig.cost_scale (MPCResult.objective divides it out)."""

    __slots__ = ("Px", "q", "Ax", "l", "u", "z_bar", "const", "_qp", "_P", "_A")

    def __init__(self, Px, q, Ax, l, u, z_bar, const, qp):
        self.Px, self.q, self.Ax, self.l, self.u = Px, q, Ax, l, u
        self.z_bar, self.const, self._qp = z_bar, const, qp
        self._P = self._A = None

    @property
    def P(self) -> sp.csc_matrix:
        if self._P is None:
            self._P, self._A = self._qp.matrices(self.Px, self.Ax)
        return self._P

    @property
    def A(self) -> sp.csc_matrix:
        if self._A is None:
            self._P, self._A = self._qp.matrices(self.Px, self.Ax)
        return self._A


class OsqpMPC:
    """The default backend: SQP (RTI when warm) on the linearised problem, OSQP, matrices set up
    once and updated in place (`update(Px=..., Ax=..., q=..., l=..., u=...)`), warm-started."""

    name = "osqp"

    def __init__(self, cfg: MPCConfig = MPCConfig(), warm_start: bool = True):
        import osqp

        self.cfg = cfg
        self.qp = LinearMPCQP(cfg)
        self.warm = warm_start
        self._osqp = osqp
        self._prob = None
        self.last_qp: QPData | None = None
        self.setups = 0
        self._settings_set = {"max_iter": cfg.max_iter, "check_dualgap": bool(cfg.osqp_check_dualgap)}
        self._y: np.ndarray | None = None
        self.osqp_ms = 0.0  # wall time inside OSQP (setup/update, warm start, solve), summed since creation

    def reset_warm_start(self):
        """Forget the primal/dual iterate (after a failed solve)."""
        self._y = None
        if self._prob is not None:
            self._prob.warm_start(x=np.zeros(self.qp.n), y=np.zeros(self.qp.m))

    def settings(self) -> dict:
        c = self.cfg
        return dict(eps_abs=c.eps_abs, eps_rel=c.eps_rel, max_iter=c.max_iter, polishing=c.polish, verbose=False,
                    warm_starting=True, adaptive_rho=True, check_termination=c.osqp_check_termination, rho=c.osqp_rho,
                    check_dualgap=c.osqp_check_dualgap, adaptive_rho_tolerance=c.osqp_adaptive_rho_tolerance,
                    adaptive_rho_interval=c.osqp_adaptive_rho_interval)

    def build(self, x0, u_prev, Xbar, Ubar, sd: StageData, hard_stages: int,
              relax: float = 1.0, trust_region: bool = True) -> tuple[QPData, np.ndarray, np.ndarray]:
        """The step-form QP at the linearisation point (Xbar, Ubar); also returns Px, Ax data.
        relax > 1: the first hard_stages' rate limits are that much wider and there is no trust
        region (footprint verification: the car must get back inside at once); trust_region=False:
        no trust region either (the rescue solve)."""
        A, B, F = linearize_fast(Xbar[:-1], Ubar, self.cfg.dt, self.cfg.wheelbase_m)
        off = self.cfg.trust_a <= 0 or relax > 1.0 or not trust_region
        trust = None if off else (self.cfg.trust_a, self.cfg.trust_delta)
        Px, q, Ax, l, u, J = self.qp.values_step(x0, u_prev, A, B, F, Xbar, Ubar, sd, hard_stages, trust,
                                                  (max(1, self.cfg.hard_stages), relax) if relax > 1.0 else None)
        cs = self.cfg.cost_scale
        self.qp.last_const = 0.0
        zb = self.qp.pack(Xbar, Ubar)
        return QPData(Px, q, Ax, l, u, zb, J * cs, self.qp), Px, Ax

    def _set(self, name: str, value) -> None:
        """An OSQP setting updated only when it changes (update_settings costs a call per QP)."""
        if self._settings_set.get(name) != value:
            self._prob.update_settings(**{name: value})
            self._settings_set[name] = value

    def solve_qp(self, x0, u_prev, Xbar, Ubar, sd: StageData, hard_stages: int, z_warm=None,
                 dual_shift: int = 0, relax: float = 1.0, max_iter: int | None = None, trust_region: bool = True,
                 warm: bool = False):
        """One QP at the linearisation (Xbar, Ubar) -> (z (absolute), OSQP result).

        z_warm: primal warm start (absolute); dual_shift: stages the previous duals are moved by
        (a new frame: the guess was shifted by that many stages); relax: see build(); max_iter:
        the ADMM iterations this QP may use in all (its retries included; default: the config's);
        warm: a warm-started (real-time) solve, with its own duality-gap setting."""
        qd, Px, Ax = self.build(x0, u_prev, Xbar, Ubar, sd, hard_stages, relax, trust_region)
        self.last_qp = qd
        t_osqp = time.perf_counter()
        if self._prob is None:
            self._prob = self._osqp.OSQP()
            self._prob.setup(qd.P, qd.q, qd.A, qd.l, qd.u, **self.settings())
            self.setups += 1
        else:
            self._prob.update(Px=Px, Ax=Ax, q=qd.q, l=qd.l, u=qd.u)
        if not self.warm:
            self._prob.warm_start(x=np.zeros(self.qp.n), y=np.zeros(self.qp.m))
        elif z_warm is not None:
            y = None
            if self._y is not None and self.cfg.warm_duals:
                y = self._y[self.qp.dual_shift_index(dual_shift)] if dual_shift else self._y
            elif not self.cfg.warm_duals:
                y = np.zeros(self.qp.m)
            self._prob.warm_start(x=z_warm - qd.z_bar, y=y)
        self._set("check_dualgap", bool(self.cfg.osqp_check_dualgap_warm if warm else self.cfg.osqp_check_dualgap))
        cap = self.cfg.max_iter * (1 + self.cfg.max_iter_retries) if max_iter is None else int(max_iter)
        self._set("max_iter", min(self.cfg.max_iter, cap))
        res = self._prob.solve(raise_error=False)
        total = int(res.info.iter)
        for _ in range(self.cfg.max_iter_retries):  # hard QP: keep iterating from where it stopped
            if res.info.status_val != 7 or res.info.prim_res <= self.cfg.accept_prim_res:
                break
            if 0.0 < self.cfg.retry_prim_res_max < res.info.prim_res:
                break  # far from converged: the caller's next attempt, not more of the same
            more = min(self.cfg.max_iter, cap - total)
            if more < self.cfg.budget_min_qp_iters:
                break
            self._set("max_iter", more)
            res = self._prob.solve(raise_error=False)
            total += int(res.info.iter)
        self.osqp_ms += (time.perf_counter() - t_osqp) * 1e3
        res.info.iter = total
        if res.y is not None and np.all(np.isfinite(res.y)):
            self._y = np.array(res.y)
        z = None if res.x is None or not np.all(np.isfinite(res.x)) else qd.z_bar + res.x
        return z, res


class CasadiMPC:
    """The reference backend: the nonlinear problem (RK4 dynamics, exact body-point positions) in
    CasADi, solved by ipopt; the corridor geometry is assigned per stage from the guess and
    refreshed between outer iterations."""

    name = "casadi"

    def __init__(self, cfg: MPCConfig = MPCConfig()):
        self.cfg = cfg
        self.qp = LinearMPCQP(cfg)  # for the variable layout
        self._build()

    def _build(self):
        import casadi as ca

        cfg = self.cfg
        T, nP, nF = cfg.horizon, len(cfg.lateral_points), len(cfg.front_points)
        L = cfg.wheelbase_m
        n = self.qp.n
        z = ca.SX.sym("z", n)
        X = ca.reshape(z[:self.qp.off_u], NX, T + 1)
        U = ca.reshape(z[self.qp.off_u:self.qp.off_sc], NU, T)
        Sc = z[self.qp.off_sc:self.qp.off_sv]
        Sv = z[self.qp.off_sv:]
        # parameters
        npar_stage = 7  # r(2) n(2) yaw_ref v_ref v_cap
        npar_pt = 5  # n(2) nr lo hi
        npar_fr = 3  # t(2) off
        self._np = NX + NU + 1 + T * npar_stage + T * nP * npar_pt + T * nF * npar_fr
        p = ca.SX.sym("p", self._np)
        x0 = p[0:NX]
        up = p[NX:NX + NU]
        s_stop = p[NX + NU]
        o = NX + NU + 1
        ST = ca.reshape(p[o:o + T * npar_stage], npar_stage, T); o += T * npar_stage
        PT = ca.reshape(p[o:o + T * nP * npar_pt], npar_pt, T * nP); o += T * nP * npar_pt
        FR = ca.reshape(p[o:o + T * nF * npar_fr], npar_fr, T * nF)

        x = ca.SX.sym("x", NX)
        u = ca.SX.sym("u", NU)
        beta = ca.atan(0.5 * ca.tan(u[1]))
        f = ca.vertcat(x[3] * ca.cos(x[2] + beta), x[3] * ca.sin(x[2] + beta), x[3] * ca.sin(beta) / (L / 2), u[0])
        fF = ca.Function("f", [x, u], [f])
        h = cfg.dt
        k1 = fF(x, u)
        k2 = fF(x + h / 2 * k1, u)
        k3 = fF(x + h / 2 * k2, u)
        k4 = fF(x + h * k3, u)
        Fd = ca.Function("F", [x, u], [x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])

        w = np.ones(T)
        w[-1] = cfg.terminal_weight
        J = 0
        g, lbg, ubg = [], [], []
        self._g_kind = []
        g.append(X[:, 0] - x0)
        lbg += [0.0] * NX
        ubg += [0.0] * NX
        Pb = np.asarray(cfg.lateral_points)
        Fb = np.asarray(cfg.front_points)
        rate = np.array([cfg.jerk_max, cfg.delta_rate_max]) * cfg.dt
        for k in range(T):
            g.append(X[:, k + 1] - Fd(X[:, k], U[:, k]))
            lbg += [0.0] * NX
            ubg += [0.0] * NX
            du = U[:, k] - (up if k == 0 else U[:, k - 1])
            g.append(du)
            lbg += list(-rate)
            ubg += list(rate)
            J += cfg.w_a * U[0, k] ** 2 + cfg.w_delta * U[1, k] ** 2
            J += cfg.w_da * du[0] ** 2 + cfg.w_ddelta * du[1] ** 2
            xk = X[:, k + 1]
            st = ST[:, k]
            e = st[2] * (xk[0] - st[0]) + st[3] * (xk[1] - st[1])
            J += w[k] * (cfg.w_lat * e ** 2 + cfg.w_yaw * (xk[2] - st[4]) ** 2 + cfg.w_v * (xk[3] - st[5]) ** 2)
            J += cfg.rho_corridor * Sc[k] + cfg.q_corridor * Sc[k] ** 2
            J += cfg.rho_speed * Sv[k] + cfg.q_speed * Sv[k] ** 2
            g.append(xk[3] - Sv[k] - st[6])
            lbg.append(-np.inf)
            ubg.append(0.0)
            cs, sn = ca.cos(xk[2]), ca.sin(xk[2])
            for j in range(nP):
                pt = PT[:, k * nP + j]
                cx = xk[0] + cs * Pb[j, 0] - sn * Pb[j, 1]
                cy = xk[1] + sn * Pb[j, 0] + cs * Pb[j, 1]
                lat = pt[0] * cx + pt[1] * cy - pt[2]
                g.append(lat + Sc[k] - pt[3])
                lbg.append(0.0)
                ubg.append(np.inf)
                g.append(lat - Sc[k] - pt[4])
                lbg.append(-np.inf)
                ubg.append(0.0)
            for j in range(nF):
                fr = FR[:, k * nF + j]
                cx = xk[0] + cs * Fb[j, 0] - sn * Fb[j, 1]
                cy = xk[1] + sn * Fb[j, 0] + cs * Fb[j, 1]
                prog = fr[2] + fr[0] * cx + fr[1] * cy
                g.append(prog - Sc[k] - (s_stop - (cfg.length_m / 2 - Fb[j, 0])))
                lbg.append(-np.inf)
                ubg.append(0.0)
        nlp = {"x": z, "p": p, "f": J, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": cfg.ipopt_tol,
                "ipopt.max_iter": 300, "ipopt.mu_strategy": "adaptive"}
        self.solver = ca.nlpsol("mpc", "ipopt", nlp, opts)
        self.lbg = np.array(lbg)
        self.ubg = np.array(ubg)
        lbx = np.full(n, -np.inf)
        ubx = np.full(n, np.inf)
        o = self.qp.off_u
        lbx[o:o + NU * T] = np.tile([cfg.a_min, -cfg.delta_max], T)
        ubx[o:o + NU * T] = np.tile([cfg.a_max, cfg.delta_max], T)
        vi = NX * np.arange(1, T + 1) + 3
        lbx[vi] = 0.0
        ubx[vi] = cfg.v_max
        lbx[self.qp.off_sc:] = 0.0
        self.lbx, self.ubx = lbx, ubx
        self._lam_g = None
        self._lam_x = None

    def params(self, x0, u_prev, sd: StageData, hard_stages: int):
        T = self.cfg.horizon
        ST = np.stack([sd.r[:, 0], sd.r[:, 1], sd.n[:, 0], sd.n[:, 1], sd.yaw_ref, sd.v_ref, sd.v_cap], 0)
        hard = (np.arange(T) < hard_stages)[:, None]
        lo = np.where(hard, sd.pt_lo_hard, sd.pt_lo)
        hi = np.where(hard, sd.pt_hi_hard, sd.pt_hi)
        PT = np.stack([sd.pt_n[..., 0], sd.pt_n[..., 1], sd.pt_nr, lo, hi], -1).reshape(-1, 5).T
        FR = np.stack([sd.fr_t[..., 0], sd.fr_t[..., 1], sd.fr_off], -1).reshape(-1, 3).T
        return np.concatenate([x0, u_prev, [sd.s_stop], ST.T.ravel(), PT.T.ravel(), FR.T.ravel()])

    def solve_nlp(self, x0, u_prev, z_guess, sd: StageData, hard_stages: int, warm_duals: bool):
        p = self.params(x0, u_prev, sd, hard_stages)
        ubx = self.ubx.copy()
        ubx[self.qp.off_sc:self.qp.off_sc + hard_stages] = 0.0
        args = dict(x0=z_guess, p=p, lbx=self.lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        sol = self.solver(**args)
        stats = self.solver.stats()
        return np.asarray(sol["x"]).ravel(), float(sol["f"]), stats


# ----------------------------------------------------------------------------------------------
@dataclass
class _SQPState:
    """What one MPC.solve carries between its SQP iterations."""

    cor: Corridor
    x0: np.ndarray
    vt: float
    u_prev: np.ndarray
    hard: int
    stop: StopLine
    cold: bool
    Xq: np.ndarray  # linearisation point (T+1, 4)
    Uq: np.ndarray  # (T, 2) current controls
    X: np.ndarray  # rollout of Uq
    Xz: np.ndarray  # the QP's own states
    sc: np.ndarray | None = None
    sv: np.ndarray | None = None
    s_pts: np.ndarray | None = None
    tight: np.ndarray | None = None
    it: int = 0
    total_iter: int = 0
    status: str = ""
    obj: float = float("nan")
    relaxed: bool = False
    rate_relax: float = 1.0  # > 1: first stages' rate limits widened, no trust region
    trust_region: bool = True  # False: the rescue solve, without the SQP trust region
    budget: int = 0  # ADMM iterations this solve may use (0: unlimited)
    budget_spent: bool = False  # an iteration was skipped for the budget
    budget_overrun: bool = False  # the budget was extended for an early footprint violation

    def may_iterate(self, min_iters: int) -> bool:
        """Whether one more QP fits the budget (the first QP always runs)."""
        if self.it == 0:
            return True
        ok = not self.budget or self.budget - self.total_iter >= min_iters
        self.budget_spent |= not ok
        return ok

    def qp_iters(self) -> int | None:
        return None if not self.budget else self.budget - self.total_iter


class MPC:
    """Facade over both backends with SQP/RTI iterations, warm starts across calls, footprint
    verification and the braking fallback. `solve()` never raises.

    Typical use per frame: `mpc.solve(corridor, speed, target_speed, u_prev, shift=...)` where the
    previous solution, moved into the current ego frame, is the warm start.
    """

    def __init__(self, cfg: MPCConfig = MPCConfig(), backend: str = "osqp", warm_start: bool = True):
        if backend not in ("osqp", "casadi"):
            raise ValueError(f"unknown MPC backend {backend!r}; expected 'osqp' or 'casadi'")
        if cfg.rescue_guess not in ("centre_line", "shifted"):
            raise ValueError(f"unknown MPCConfig.rescue_guess {cfg.rescue_guess!r}; expected 'centre_line' or 'shifted'")
        self.cfg = cfg
        self.backend = backend
        self.warm = warm_start
        self.impl = OsqpMPC(cfg, warm_start) if backend == "osqp" else CasadiMPC(cfg)
        self._inside_on = True  # this solve applies cfg.inside_margin_m (solve(inside_margin=))
        self._cfg_no_inside = replace(cfg, inside_margin_m=0.0)
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None  # X, U, z
        self._fail_status = ""
        self._fail_soft = False  # the failed QP had no hard corridor rows
        self._admm_iters = 0  # ADMM iterations of the current solve, all attempts
        self._prev_braked = False  # the last result was a braking fallback
        self._shifted: tuple | None = None  # the last shifted_guess (X, U) and whether it shifts a brake
        self._qp_gap = 0.0
        self._pending_shift = 0
        self._s_pts: np.ndarray | None = None

    def reset(self):
        self._prev = None
        self._s_pts = None
        self._prev_braked = False
        self._shifted = None

    def times(self) -> np.ndarray:
        return np.arange(self.cfg.horizon + 1) * self.cfg.dt

    # ---- warm start bookkeeping --------------------------------------------------------------
    def shifted_guess(self, motion: tuple[float, float, float] | None, elapsed: float):
        """The previous solution moved `elapsed` s forward in time and into the new ego frame.

        motion: the new ego pose (dx, dy, dyaw) in the previous ego frame; None: assume the
        vehicle followed the previous solution.
        """
        if self._prev is None:
            return None
        X, U, _ = self._prev
        self._pending_shift = int(round(elapsed / self.cfg.dt))
        cfg = self.cfg
        T = cfg.horizon
        t = np.arange(T + 1) * cfg.dt
        tq = np.minimum(t + elapsed, t[-1])
        Xs = np.stack([np.interp(tq, t, X[:, i]) for i in range(NX)], 1)
        tu = t[:-1]
        Us = np.stack([np.interp(np.minimum(tu + elapsed, tu[-1]), tu, U[:, i]) for i in range(NU)], 1)
        # extend the tail beyond the old horizon with the last control
        n_ext = int(round(elapsed / cfg.dt))
        if n_ext > 0:
            last = X[-1]
            ext = [last]
            for _ in range(n_ext):
                ext.append(bicycle_step(ext[-1], U[-1], cfg.dt, cfg.wheelbase_m))
            Xe = np.vstack([X, np.asarray(ext[1:])])
            te = np.arange(len(Xe)) * cfg.dt
            Xs = np.stack([np.interp(t + elapsed, te, Xe[:, i]) for i in range(NX)], 1)
        if motion is None:
            motion = (float(np.interp(elapsed, t, X[:, 0])), float(np.interp(elapsed, t, X[:, 1])),
                      float(np.interp(elapsed, t, X[:, 2])))
        dx, dy, dyaw = motion
        c, s = math.cos(dyaw), math.sin(dyaw)
        px, py = Xs[:, 0] - dx, Xs[:, 1] - dy
        Xn = Xs.copy()
        Xn[:, 0] = c * px + s * py
        Xn[:, 1] = -s * px + c * py
        Xn[:, 2] = Xs[:, 2] - dyaw
        Xn[:, 3] = np.maximum(Xn[:, 3], 0.0)
        self._shifted = (Xn, Us, self._prev_braked)
        return Xn, Us

    # ---- solve --------------------------------------------------------------------------------
    def solve(self, corridor: Corridor, speed: float, target_speed: float,
              u_prev=(0.0, 0.0), guess=None, iterations: int | None = None,
              hard_stages: int | None = None, rewarm_after_brake: bool | None = None,
              inside_margin: bool = True) -> MPCResult:
        """Plan from the ego state (0, 0, 0, speed) inside `corridor`.

        guess: (X (T+1, 4), U (T, 2)) linearisation/initial point in this ego frame (e.g. from
        `shifted_guess`); None: cold start along the centre line. iterations: SQP iterations
        (OSQP) or outer iterations (CasADi); default cold/warm counts from the config.
        rewarm_after_brake: this solve's MPCConfig.rewarm_after_brake (None: the config's).
        inside_margin: False: this solve ignores MPCConfig.inside_margin_m.
        """
        rewarm = self.cfg.rewarm_after_brake if rewarm_after_brake is None else bool(rewarm_after_brake)
        self._inside_on = bool(inside_margin)
        osqp_ms0 = getattr(self.impl, "osqp_ms", None)
        res = self._solve_safe(corridor, speed, target_speed, u_prev, guess, iterations, hard_stages, rewarm)
        # wall time inside OSQP itself (matrix updates, warm start, ADMM) for this solve; None for CasADi
        res.info["osqp_ms"] = None if osqp_ms0 is None else float(self.impl.osqp_ms - osqp_ms0)
        # ADMM iterations over all of this solve's attempts (failed ones included; OSQP only)
        res.info["admm_iterations"] = self._admm_iters if self.backend == "osqp" else None
        return res

    def _solve_safe(self, corridor, speed, target_speed, u_prev, guess, iterations, hard_stages,
                    rewarm: bool) -> MPCResult:
        t0 = time.perf_counter()
        cfg = self.cfg
        self._admm_iters = 0
        if guess is None:
            self._pending_shift = 0
        x0 = np.array([0.0, 0.0, 0.0, max(0.0, float(speed))])
        u_prev = np.asarray(u_prev, dtype=np.float64).reshape(NU)
        u_prev = np.clip(u_prev, [cfg.a_min, -cfg.delta_max], [cfg.a_max, cfg.delta_max])
        hard = cfg.hard_stages if hard_stages is None else int(hard_stages)
        try:
            if not corridor.ok:
                return self._brake(x0, u_prev, corridor, f"corridor_{corridor.reason}", t0)
            # attempts in order: as asked; soft (skipped when the first one's hard rows were
            # relaxed already: the same QP); (OSQP) soft without the trust region, linearised
            # around cfg.rescue_guess. When all fail, the last trust-region attempt's status is
            # reported
            attempts = [(hard, iterations, True)] + ([(0, iterations, True)] if hard > 0 else [])
            if self.backend == "osqp" and cfg.rescue_without_trust and cfg.trust_a > 0:
                attempts.append((0, cfg.rescue_sqp_iters if iterations is None else iterations, False))
            res, fail, failed_soft = None, None, False
            for k, (h, its, trust) in enumerate(attempts):
                if trust and h == 0 and failed_soft:
                    continue  # the attempt before was this same QP: its hard rows were relaxed already
                if not trust:
                    self.impl.reset_warm_start()
                g = guess
                if not trust and guess is not None and cfg.rescue_guess == "centre_line":
                    stop = stop_line(corridor, float(x0[3]), float(u_prev[0]), cfg)
                    g = initial_guess(x0, corridor, cfg, float(target_speed), stop)
                res = self._solve(corridor, x0, float(target_speed), u_prev, g, its, h, t0, trust_region=trust,
                                  rewarm=rewarm)
                if res is not None:
                    if k > 0:
                        if res.status == "ok":
                            res.status = "ok_soft"
                        res.info["hard_relaxed"] = True
                    res.info["trust_relaxed"] = not trust
                    res.info["guess_outside"] = fail == "guess_outside"
                    break
                if trust:
                    fail = self._fail_status
                    failed_soft = self._fail_soft
            if res is None:
                self._fail_status = fail
                return self._brake(x0, u_prev, corridor, f"infeasible:{self._fail_status}", t0, guess)
            return res
        except Exception as e:  # never raise to the caller
            return self._brake(x0, u_prev, corridor, f"error:{type(e).__name__}:{e}", t0)

    def _brake(self, x0, u_prev, corridor, reason, t0, guess=None) -> MPCResult:
        """The braking fallback: full braking holding the steering, or braking along the guess's
        path or along the corridor's centre line (when the corridor is usable), whichever leaves
        the corridor least."""
        cfg = self.cfg
        X, U = braking_trajectory(x0, u_prev, cfg)
        depth = None
        try:
            if corridor is not None and not corridor.polygon.is_empty:
                depth = footprint_violation(X, corridor.polygon, cfg.length_m, cfg.width_m)
                if depth.max() > cfg.violation_tol_m and corridor.ok:
                    paths = [] if guess is None else [guess]
                    paths.append(initial_guess(x0, corridor, cfg, float(x0[3])))
                    for Xg, Ug in paths:
                        Ug = rate_feasible(np.asarray(Ug, dtype=np.float64), u_prev, cfg)
                        Xb, Ub, db = braked_along(x0, u_prev, Xg, Ug, corridor, cfg)
                        if db.max() < depth.max():
                            X, U, depth = Xb, Ub, db
        except Exception:
            depth = None
        self._prev = (X, U, None)
        self._prev_braked = True
        return MPCResult(X, U, self.times(), False, f"braking:{reason}", self.backend,
                         solve_ms=(time.perf_counter() - t0) * 1e3, footprint_depth=depth, solver_status=reason)

    def _solve(self, cor, x0, vt, u_prev, guess, iterations, hard, t0, trust_region: bool = True,
               rewarm: bool = True, stop_solve: bool = False):
        """stop_solve: this is the verification's solve to stand still (no further one from it)."""
        cfg = self.cfg
        stop = stop_line(cor, float(x0[3]), float(u_prev[0]), cfg)
        guess_kind = "cold" if guess is None else "warm"
        if guess is None:
            Xq, Uq = initial_guess(x0, cor, cfg, vt, stop)
            n_it = cfg.sqp_iters_cold if self.backend == "osqp" else cfg.casadi_outer_cold
        else:
            Xq, Uq = (np.array(a, dtype=np.float64) for a in guess)
            # inside the input and rate limits from u_prev (the trust region then meets them)
            Uq = rate_feasible(Uq, u_prev, cfg)
            n_it = cfg.sqp_iters_warm if self.backend == "osqp" else cfg.casadi_outer_warm
            if cfg.relinearize_on_rollout:
                Xq, Uq = rollout_clamped(x0, Uq, cfg.dt, cfg.wheelbase_m)
            shifted = self._shifted is not None and guess[0] is self._shifted[0]
            after_brake = rewarm and shifted and self._shifted[2]
            standing = (cfg.rewarm_when_standing and shifted and not after_brake
                        and float(np.max(Xq[:, 3])) < cfg.rewarm_standing_mps)
            if after_brake or standing or cfg.rewarm_depth_m > 0:
                Xq, Uq, guess_kind = self._choose_guess(cor, x0, vt, u_prev, stop, Xq, Uq, after_brake, standing)
        Xq[0] = x0
        if iterations is not None:
            n_it = max(1, int(iterations))
        st = _SQPState(cor=cor, x0=x0, vt=vt, u_prev=u_prev, hard=hard, stop=stop, cold=guess is None,
                       Xq=Xq, Uq=Uq, X=Xq, Xz=Xq, trust_region=trust_region,
                       budget=0 if guess is None or self.backend != "osqp" else (
                           min(cfg.rescue_iter_budget, cfg.iter_budget_warm or cfg.rescue_iter_budget)
                           if not trust_region and cfg.rescue_iter_budget > 0 else cfg.iter_budget_warm))
        max_it = n_it + cfg.sqp_extra_iters
        depth = None
        while st.it < max_it and st.may_iterate(cfg.budget_min_qp_iters):
            r = self._sqp_iteration(st)
            if r == "fail":
                return None
            if r == "stop":
                break
            if st.it >= n_it:
                depth = footprint_violation(st.X, cor.polygon, cfg.length_m, cfg.width_m)
                if stop.overrun:
                    break  # it brakes as hard as it may: past the far end is expected
                # iterate further only when the rollout leaves the corridor by more than the
                # solution itself planned to (linearisation error), not when the corridor is
                # simply too tight
                planned = float(np.max(st.sc)) + cfg.lat_margin_m if st.sc is not None else 0.0
                if depth[1:].max() <= max(cfg.violation_tol_m, planned + cfg.violation_tol_m):
                    break
        if depth is None:
            depth = footprint_violation(st.X, cor.polygon, cfg.length_m, cfg.width_m)
        # verification of the true footprint (corners and edges against the polygon): where the
        # rollout still leaves the corridor although the QP planned to stay inside (linearisation
        # or bound-representation error), the offending body points' bounds are tightened by the
        # measured depth and the QP re-solved; where it cannot stay inside at this state (slack
        # used), the car brakes along the planned path and stops before the first offending stage
        n_verify, verify_stop = 0, None
        tol = cfg.violation_tol_m
        relaxed_rates = False
        # stage 0 is the car as it is now: no plan changes it, so only stages 1.. decide (the
        # reported depth keeps stage 0)
        while depth[1:].max() > tol and not stop.overrun and n_verify < cfg.verify_iters:
            if not st.may_iterate(cfg.budget_min_qp_iters):
                # out of budget: only a footprint leaving within the first stages (no time left to
                # brake) buys one re-solve beyond it, of budget_safety_iters iterations
                k_first = 1 + int(np.argmax(depth[1:] > tol))
                if relaxed_rates or cfg.budget_safety_iters <= 0 or k_first > max(1, cfg.hard_stages):
                    break
                st.budget = st.total_iter + cfg.budget_safety_iters
                st.budget_overrun = True
            bad = depth > tol
            bad[0] = False
            k0 = int(np.argmax(bad))
            planned = float(np.max(st.sc[bad[1:]])) if st.sc is not None else 0.0
            early = k0 <= max(1, cfg.hard_stages) and self.backend == "osqp" and cfg.verify_rate_relax > 1.0
            if planned > cfg.verify_slack_m and not (early and not relaxed_rates):
                break
            n_verify += 1
            X_old, U_old, d_old = st.X, st.Uq, depth
            if early and not relaxed_rates:
                # outside within the first stages: the steering must change faster than its comfort
                # rate (safety first; highway-env's actions have no rate limit)
                relaxed_rates, st.rate_relax = True, cfg.verify_rate_relax
            st.tight = self._tightening(cor, st.X, depth, st.tight)
            if self._sqp_iteration(st) != "ok":
                break
            depth = footprint_violation(st.X, cor.polygon, cfg.length_m, cfg.width_m)
            if depth[1:].max() > d_old[1:].max():  # keep the better one
                st.X, st.Uq, depth = X_old, U_old, d_old
        brake_path = None
        if depth[1:].max() > tol and not stop.overrun and cfg.verify_creep_mps > 0 \
                and float(x0[3]) <= cfg.verify_creep_mps:
            # slow: drive on along the plan's path to just before its first offending stage
            k1 = 1 + int(np.argmax(depth[1:] > tol))
            s_go = float(path_distance(st.X)[k1 - 1]) - cfg.verify_creep_margin_m
            if s_go > 0.05:
                Xc, Uc = creep_along_path(x0, u_prev, st.X, st.Uq, s_go, cfg.verify_creep_mps,
                                          cfg.verify_creep_decel, cfg)
                dc = footprint_violation(Xc, cor.polygon, cfg.length_m, cfg.width_m)
                s_c, _ = cor.project(Xc[-1:, :2])
                front = float(s_c[0]) + cfg.length_m / 2
                if dc[1:].max() <= tol and front <= stop.s_front + tol:
                    st.X, st.Uq, depth, verify_stop, brake_path = Xc, Uc, dc, front, "creep"
        if depth[1:].max() > tol and not stop.overrun and cfg.verify_brake:
            brake_path = "plan"
            Xb, Ub, db = braked_along(x0, u_prev, st.X, st.Uq, cor, cfg)
            if db[1:].max() > tol and cfg.verify_brake_centre_line:  # still outside: the centre line may stay in
                Xg, Ug = initial_guess(x0, cor, cfg, float(x0[3]))
                Xc, Uc, dc = braked_along(x0, u_prev, Xg, rate_feasible(Ug, u_prev, cfg), cor, cfg)
                if dc[1:].max() < db[1:].max():
                    Xb, Ub, db, brake_path = Xc, Uc, dc, "centre_line"
            if db[1:].max() < depth[1:].max():
                s_c, _ = cor.project(Xb[-1:, :2])
                verify_stop = float(s_c[0]) + cfg.length_m / 2
                st.X, st.Uq, depth = Xb, Ub, db
        if depth[1:].max() > tol and not stop.overrun and cfg.verify_stop_solve and not stop_solve \
                and self.backend == "osqp":
            # still outside: a plan to stand still, cold, soft and without the trust region (as the
            # rescue solve; the warm start holds the path that leaves)
            prev = (self._prev, self._prev_braked, self.impl._y)
            self.impl.reset_warm_start()
            alt = self._solve(cor, x0, 0.0, u_prev, None, None, 0, t0, trust_region=False, rewarm=rewarm,
                              stop_solve=True)
            if alt is not None and alt.footprint_depth[1:].max() < depth[1:].max():
                alt.status = "overrun" if alt.status == "overrun" else "ok_soft"
                alt.iterations += st.total_iter  # info["stop_solve"] is set by the nested solve
                return alt
            self._prev, self._prev_braked, self.impl._y = prev
        if stop.overrun:
            # the car cannot stop inside the corridor any more: it brakes as hard as it may along
            # the plan's path. The QP's own speed profile does not: its stop line, moved out to the
            # shortest stop + overrun_margin_m to keep it feasible, moves on with the car at every
            # replan, and a car at a standstill line at walking pace crept on for ever (the cost's
            # differences there are below the solver's tolerance)
            st.X, st.Uq, depth = braked_along(x0, u_prev, st.X, st.Uq, cor, cfg)
            brake_path = "overrun"
        X, Uq, sc, sv = st.X, st.Uq, st.sc, st.sv
        self._prev = (X.copy(), Uq.copy(), None)
        self._prev_braked = verify_stop is not None
        max_sc = float(np.max(sc)) if sc is not None else 0.0
        max_sv = float(np.max(sv)) if sv is not None else 0.0
        soft = max_sc > 1e-3 or max_sv > 1e-2 or st.relaxed or verify_stop is not None
        status = "overrun" if stop.overrun else ("ok_soft" if soft else "ok")
        return MPCResult(X, Uq.copy(), self.times(), True, status, self.backend,
                         iterations=st.total_iter, sqp_iterations=st.it, solve_ms=(time.perf_counter() - t0) * 1e3,
                         objective=st.obj, max_slack_m=max_sc, max_speed_slack=max_sv, footprint_depth=depth,
                         solver_status=st.status, qp_states=st.Xz.copy(),
                         info={"hard_stages": 0 if st.relaxed else hard, "hard_relaxed": st.relaxed,
                               "qp_rollout_gap_m": self._qp_gap, "stop_line_m": st.stop.s_front,
                               "overrun": stop.overrun, "corridor_stop_m": stop.s_nominal, "guess": guess_kind,
                               "verify_iterations": n_verify, "verify_stop_m": verify_stop,
                               "budget_spent": st.budget_spent, "budget_overrun": st.budget_overrun,
                               "braked_along_path": verify_stop is not None, "stop_solve": stop_solve,
                               "brake_path": brake_path if verify_stop is not None else None, "rates_relaxed": relaxed_rates,
                               "corridor_slack": None if sc is None else np.asarray(sc).copy(),
                               "speed_slack": None if sv is None else np.asarray(sv).copy()})

    def _choose_guess(self, cor, x0, vt, u_prev, stop, Xq, Uq, after_brake: bool = False,
                      standing: bool = False):
        """The warm start (Xq, Uq: rolled out from x0), or the centre-line guess: after a braking
        fallback (after_brake), when the warm start stands and the centre-line guess drives off
        (standing: the warm start stays under cfg.rewarm_standing_mps), and where the warm start's
        footprint leaves the corridor by more than cfg.rewarm_depth_m and the centre line's leaves
        less -> (X, U, "warm" | "centre_line" | "centre_line_after_brake" | "centre_line_standing")."""
        cfg = self.cfg

        def centre_line():
            Xc, Uc = initial_guess(x0, cor, cfg, vt, stop)
            Uc = rate_feasible(Uc, u_prev, cfg)
            if cfg.relinearize_on_rollout:
                Xc, Uc = rollout_clamped(x0, Uc, cfg.dt, cfg.wheelbase_m)
            return Xc, Uc

        if standing:
            Xc, Uc = centre_line()
            if float(np.max(Xc[:, 3])) > 2.0 * cfg.rewarm_standing_mps:
                return Xc, Uc, "centre_line_standing"
        if not after_brake:
            d_warm = corner_depth(Xq[1:], cor.polygon, cfg.length_m, cfg.width_m)
            if d_warm <= cfg.rewarm_depth_m:
                return Xq, Uq, "warm"
        Xc, Uc = centre_line()
        if after_brake:
            return Xc, Uc, "centre_line_after_brake"
        d_c = corner_depth(Xc[1:], cor.polygon, cfg.length_m, cfg.width_m)
        return (Xc, Uc, "centre_line") if d_c < d_warm else (Xq, Uq, "warm")

    def _sqp_iteration(self, st: "_SQPState") -> str:
        """One SQP (OSQP) or outer (CasADi) iteration at st.Xq/st.Uq; updates st. Returns "ok",
        "fail" (no usable first solution: the caller brakes) or "stop" (keep the last iterate)."""
        cfg = self.cfg
        sd = stage_data(st.cor, st.Xq, cfg if self._inside_on else self._cfg_no_inside, st.vt, st.s_pts, st.stop,
                        st.tight)
        st.s_pts = sd.s_all
        hard_k = st.hard
        if st.hard > 0 and sd.hard_violation(st.hard) > cfg.hard_precheck_m:
            hard_k, st.relaxed = 0, True  # the guess is already too far out: hard rows would be infeasible
            if st.it == 0 and st.trust_region and not st.cold and cfg.rescue_when_guess_outside \
                    and self.backend == "osqp" and cfg.rescue_without_trust:
                # ... and a trust region around it holds the plan near that guess: straight to the
                # rescue (no trust region, linearised on the centre line)
                self._fail_status, self._fail_soft = "guess_outside", True
                return "fail"
        z_warm = self.qp_pack(st.Xq, st.Uq, st.sc, st.sv)
        first = st.it == 0
        if self.backend == "osqp":
            shift = self._pending_shift if first else 0
            if first and st.cold:
                self.impl._y = None  # cold start: no duals to reuse
            z, res = self.impl.solve_qp(st.x0, st.u_prev, st.Xq, st.Uq, sd, hard_k, z_warm, shift, st.rate_relax,
                                        max_iter=st.qp_iters(), trust_region=st.trust_region, warm=not st.cold)
            st.status = str(res.info.status)
            st.total_iter += int(res.info.iter)
            self._admm_iters += int(res.info.iter)
            st.budget_spent |= bool(st.budget) and st.total_iter >= st.budget
            # max_iter: the iterate is used (real-time iteration); the rollout's footprint is
            # verified like every other solution
            usable = res.info.status_val in (1, 2) or (
                res.info.status_val == 7 and res.info.prim_res <= cfg.accept_prim_res)
            if usable and z is not None:
                _, _, scz, svz = self.impl.qp.unpack(z)
                usable = bool(np.abs(z).max() < 1e4 and scz.max() < 50.0 and svz.max() < 100.0)
            if not usable or z is None:
                self.impl.reset_warm_start()
                # a hard QP stopped unconverged at its budget: soft under the same trust region is
                # not tried (cfg.soft_after_max_iter); detected infeasible, it is
                self._fail_status = st.status
                self._fail_soft = hard_k == 0 or (res.info.status_val == 7 and not cfg.soft_after_max_iter
                                                  and st.trust_region and not st.cold)
                return "fail" if (res.info.status_val in (3, 4) or first) else "stop"
            st.obj = (float(res.info.obj_val) + self.impl.last_qp.const) / cfg.cost_scale + self.impl.qp.last_const
        else:
            z, st.obj, stats = self.impl.solve_nlp(st.x0, st.u_prev, z_warm, sd, hard_k, self.warm)
            st.status = str(stats.get("return_status", ""))
            st.total_iter += int(stats.get("iter_count", 0))
            if not stats.get("success", False):
                self._fail_status, self._fail_soft = st.status, hard_k == 0
                return "fail" if (st.status == "Infeasible_Problem_Detected" or first) else "stop"
        Xz, Uq, st.sc, st.sv = self.impl.qp.unpack(z)
        Uq = np.clip(Uq, [cfg.a_min, -cfg.delta_max], [cfg.a_max, cfg.delta_max])
        st.X, st.Uq = rollout_clamped(st.x0, Uq, cfg.dt, cfg.wheelbase_m)
        st.Xz = Xz
        self._qp_gap = float(np.abs(st.X[:, :2] - Xz[:, :2]).max())
        # next linearisation point: the rollout (dynamically consistent) unless told otherwise
        st.Xq = st.X if cfg.relinearize_on_rollout else Xz
        st.it += 1
        return "ok"

    def _tightening(self, cor, X, depth, tight):
        """(T, P, 2) extra lower/upper margins of the body points' lateral bounds: for every stage
        whose footprint leaves the polygon by d, the body points on the offending side get d more
        (accumulated over calls)."""
        cfg = self.cfg
        T = cfg.horizon
        P = np.asarray(cfg.lateral_points, dtype=np.float64)
        out = np.zeros((T, len(P), 2)) if tight is None else tight.copy()
        bad = np.nonzero(depth[1:] > cfg.violation_tol_m)[0]
        if len(bad) == 0:
            return out
        poly = cor.polygon
        shapely.prepare(poly)
        Xs = X[1:][bad]
        c, s_ = np.cos(Xs[:, 2]), np.sin(Xs[:, 2])
        pts = np.stack([Xs[:, None, 0] + c[:, None] * P[None, :, 0] - s_[:, None] * P[None, :, 1],
                        Xs[:, None, 1] + s_[:, None] * P[None, :, 0] + c[:, None] * P[None, :, 1]], -1)
        d = shapely.distance(shapely.points(pts.reshape(-1, 2)), poly).reshape(len(bad), len(P))
        _, e_pts = cor.project(pts.reshape(-1, 2))
        _, e_cen = cor.project(Xs[:, :2])
        side = (e_pts.reshape(len(bad), len(P)) > e_cen[:, None]).astype(int)  # 1: left (upper bound)
        extra = cfg.verify_margin_m
        for i, k in enumerate(bad):
            dk = float(depth[k + 1])
            if (d[i] > 1e-9).any():
                for j in np.nonzero(d[i] > 1e-9)[0]:
                    out[k, j, side[i, j]] += max(d[i, j], 0.0) + extra
            else:  # an edge cuts a notch of the polygon: both points on that side of the body
                lat = np.sign(P[:, 1])
                rect = shapely.polygons(footprint_corners(X[k + 1:k + 2], cfg.length_m, cfg.width_m))[0]
                rp = shapely.get_coordinates(shapely.point_on_surface(shapely.difference(rect, poly)))[0]
                left = (-(rp[0] - X[k + 1, 0]) * math.sin(X[k + 1, 2]) + (rp[1] - X[k + 1, 1]) * math.cos(X[k + 1, 2])) > 0
                for j in np.nonzero(lat == (1 if left else -1))[0]:
                    out[k, j, side[i, j]] += dk + extra
        return out

    def qp_pack(self, X, U, sc, sv):
        return self.impl.qp.pack(X, U, sc, sv)
