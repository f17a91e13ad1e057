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

import math
import time
from dataclasses import asdict, dataclass, field

import numpy as np
import scipy.sparse as sp
import shapely

from corridor_planner.corridor import Corridor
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
    relinearize_on_rollout: bool = True  # linearise around the rollout of the last controls
    trust_a: float = 3.0  # trust region of one SQP step on a (m/s^2); <= 0: none
    trust_delta: float = 0.1  # ... and on delta (rad)
    # OSQP
    eps_abs: float = 1e-3
    eps_rel: float = 1e-3
    max_iter: int = 200  # real-time: the iterate at max_iter is used and verified
    polish: bool = False
    osqp_rho: float = 0.1
    warm_duals: bool = True
    cost_scale: float = 1e-3  # the QP's objective is multiplied by this (OSQP's dual tolerance is absolute)
    max_iter_retries: int = 1  # a QP not converged at max_iter continues this many times more
    accept_prim_res: float = 5e-2  # a solve stopped at max_iter is used when its primal residual is this small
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
    """x0 (4,), controls (T, 2) -> states (T+1, 4) with the RK4 discretisation (scalar maths:
    this runs every solve)."""
    out = [tuple(float(v) for v in x0)]
    px, py, psi, v = out[0]
    h2, h6, k_ = 0.5 * dt, dt / 6.0, 2.0 / L
    cos, sin, atan, tan = math.cos, math.sin, math.atan, math.tan
    for a, d in np.asarray(controls, dtype=np.float64).tolist():
        beta = atan(0.5 * tan(d))
        sb = sin(beta) * k_
        # k1..k4 (x, y, psi, v); the position terms depend on psi and v only
        v1, p1 = v, psi
        v2, p2 = v + h2 * a, psi + h2 * v1 * sb
        v3, p3 = v + h2 * a, psi + h2 * v2 * sb
        v4, p4 = v + dt * a, psi + dt * v3 * sb
        px += h6 * (v1 * cos(p1 + beta) + 2 * v2 * cos(p2 + beta) + 2 * v3 * cos(p3 + beta) + v4 * cos(p4 + beta))
        py += h6 * (v1 * sin(p1 + beta) + 2 * v2 * sin(p2 + beta) + 2 * v3 * sin(p3 + beta) + v4 * sin(p4 + beta))
        psi += h6 * sb * (v1 + 2 * v2 + 2 * v3 + v4)
        v += dt * a
        out.append((px, py, psi, v))
    return np.array(out)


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
    from perception.geometry import box_corners
    return box_corners(np.asarray(states)[:, :3], length, width)


def footprint_violation(states: np.ndarray, polygon, length: float = EGO_LENGTH,
                        width: float = EGO_WIDTH) -> np.ndarray:
    """Depth (m) by which each state's true footprint rectangle leaves `polygon` (0 when covered).

    The depth is the largest distance to the polygon of a vertex of the part of the rectangle
    outside it (corners outside, or the rectangle cutting through a notch of the polygon).
    """
    poly = polygon if isinstance(polygon, shapely.Geometry) else shapely.Polygon(np.asarray(polygon))
    corners = footprint_corners(states, length, width)
    rects = shapely.polygons(corners)
    shapely.prepare(poly)
    covered = shapely.covers(poly, rects)
    depth = np.zeros(len(states))
    for i in np.nonzero(~covered)[0]:
        diff = shapely.difference(rects[i], poly)
        if diff.is_empty or diff.area < 1e-9:
            continue
        pts = shapely.get_coordinates(diff)
        depth[i] = float(shapely.distance(shapely.points(pts), poly).max())
    return depth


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

    def hard_violation(self, hard_stages: int) -> float:
        """How far (m) the guess's body points are outside the hard (margin-free) bounds in the
        first `hard_stages` stages."""
        k = max(0, min(int(hard_stages), len(self.pt_g0)))
        if k == 0:
            return 0.0
        g = self.pt_g0[:k]
        return float(max(0.0, np.max(self.pt_lo_hard[:k] - g), np.max(g - self.pt_hi_hard[:k])))  # (T, P) projections, for the next guess's search window


def _conservative_bounds(cor: Corridor, s: np.ndarray, window_m: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """lo/hi at arc lengths s: the tightest section within +-window_m (and at least the two
    neighbouring samples), so that the boundary between the constrained body points is respected."""
    lo_w, hi_w = cor.windowed_bounds(window_m)
    sc = np.clip(s, cor.s[0], cor.s[-1])
    i = np.clip(np.searchsorted(cor.s, sc, side="right") - 1, 0, len(cor.s) - 1)
    j = np.minimum(i + 1, len(cor.s) - 1)
    lo = np.maximum(lo_w[i], lo_w[j])
    hi = np.minimum(hi_w[i], hi_w[j])
    return lo, hi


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


def stage_data(cor: Corridor, X: np.ndarray, cfg: MPCConfig, target_speed: float,
               s_pts_guess: np.ndarray | None = None, stop: StopLine | None = None) -> StageData:
    """Assign the corridor geometry to the stages of the guess X (T+1, 4)."""
    T = cfg.horizon
    Xs = X[1:]
    P = np.asarray(cfg.lateral_points, dtype=np.float64)
    F = np.asarray(cfg.front_points, dtype=np.float64)
    c, s_ = np.cos(Xs[:, 2]), np.sin(Xs[:, 2])
    R = np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], -2)  # (T, 2, 2)
    # all points of a stage in one projection: centre, lateral body points, front points
    pts = Xs[:, None, :2] + np.einsum("kij,pj->kpi", R, P)  # (T, P, 2)
    fpts = Xs[:, None, :2] + np.einsum("kij,pj->kpi", R, F)  # (T, F, 2)
    allp = np.concatenate([Xs[:, None, :2], pts, fpts], 1)  # (T, 1+P+F, 2)
    guess = None
    if s_pts_guess is not None:
        gc = s_pts_guess.mean(1, keepdims=True)
        guess = np.concatenate([gc, s_pts_guess, np.broadcast_to(gc, (T, len(F)))], 1).reshape(-1)
    s_all, _ = cor.project(allp.reshape(-1, 2), guess)
    g_all = cor.interp(s_all)
    nQ = 1 + len(P) + len(F)
    head = g_all["heading"].reshape(T, nQ)
    cen = g_all["centre"].reshape(T, nQ, 2)
    s_all = s_all.reshape(T, nQ)
    s_c = s_all[:, 0]
    kappa = g_all["curvature"].reshape(T, nQ)[:, 0]
    yaw_ref = head[:, 0] - slip_for_curvature(kappa, cfg.wheelbase_m, cfg.delta_max)
    nrm = np.stack([-np.sin(head[:, 0]), np.cos(head[:, 0])], 1)
    g = {"centre": cen[:, 0]}
    # lateral body points
    sp_ = s_all[:, 1:1 + len(P)].reshape(-1)
    hp = head[:, 1:1 + len(P)].reshape(-1)
    pn = np.stack([-np.sin(hp), np.cos(hp)], 1)
    # beyond the last passable section (the usable length) the corridor is too narrow or unknown:
    # points there (an overrun) keep the bounds of the last passable section
    s_pass = max(cor.s[0], min(cor.usable_length, cor.length) - 1e-6)
    lo, hi = _conservative_bounds(cor, np.minimum(sp_, s_pass), cfg.bound_window_m)
    nr = (pn * cen[:, 1:1 + len(P)].reshape(-1, 2)).sum(1)
    g0 = (pn * pts.reshape(-1, 2)).sum(1) - nr
    # front points: progress along the centre line; beyond the ends it continues along the end
    # tangent: progress = off + t . c
    sf = s_all[:, 1 + len(P):].reshape(-1)
    hf = head[:, 1 + len(P):].reshape(-1)
    ft = np.stack([np.cos(hf), np.sin(hf)], 1)
    foff = sf - (ft * fpts.reshape(-1, 2)).sum(1)
    if stop is None:
        stop = stop_line(cor, float(X[0, 3]), 0.0, cfg)
    s_stop = stop.s_front
    room = np.maximum(0.0, s_stop - cfg.length_m / 2 - s_c)
    v_cap = np.sqrt(2.0 * stop.a_cap * room)
    # curvature speed limit, looking ahead one second along the path
    ahead = np.maximum(1.0, X[0, 3]) * 1.0
    look = s_c[:, None] + np.linspace(0.0, ahead, 6)[None]
    kmax = np.abs(cor.interp(look.reshape(-1))["curvature"]).reshape(look.shape).max(1)
    v_curv = np.sqrt(cfg.a_lat_max / np.maximum(kmax, 1e-6))
    v_ref = np.minimum(np.minimum(target_speed, v_curv), v_cap)
    m = cfg.lat_margin_m
    return StageData(
        r=g["centre"], n=nrm, s=s_c, yaw_ref=yaw_ref, v_ref=v_ref, v_cap=v_cap,
        pt_n=pn.reshape(T, len(P), 2), pt_nr=nr.reshape(T, len(P)),
        pt_lo=(lo + m).reshape(T, len(P)), pt_hi=(hi - m).reshape(T, len(P)),
        pt_lo_hard=lo.reshape(T, len(P)), pt_hi_hard=hi.reshape(T, len(P)),
        fr_t=ft.reshape(T, len(F), 2), fr_off=foff.reshape(T, len(F)), s_stop=s_stop,
        s_pts=sp_.reshape(T, len(P)), pt_g0=g0.reshape(T, len(P)))


# ----------------------------------------------------------------------------------------------
# the linearised QP
class LinearMPCQP:
    """Sparse structure of the linearised MPC QP, built once per configuration.

    Variables z = [x_0..x_T (4 each), u_0..u_{T-1} (2 each), s_1..s_T (corridor slacks),
    sv_1..sv_T (speed-cap slacks)]; OSQP form: min 1/2 z'Pz + q'z s.t. l <= Az <= u.
    `values(...)` fills P's and A's data in the CSC order of the matrices built here, so OSQP
    can be updated in place (`update(Px=..., Ax=...)`) without re-analysing the pattern.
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

    # --- A -----------------------------------------------------------------------------------
    def _build_A(self):
        cfg, T = self.cfg, self.T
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

    def values(self, x0, u_prev, A, B, c, Xbar, sd: StageData, hard_stages: int, Ubar=None, trust=None):
        """-> (Px, q, Ax, l, u) for OSQP, in the CSC order of this structure."""
        cfg, T, nP, nF = self.cfg, self.T, self.nP, self.nF
        w = self.stage_weights()
        # ---- cost
        nx_, ny_ = sd.n[:, 0], sd.n[:, 1]
        wl = 2.0 * cfg.w_lat * w
        Pv = np.empty(self._P_nnz)
        o = 0
        Pv[o:o + T] = wl * nx_ * nx_; o += T
        Pv[o:o + T] = wl * nx_ * ny_; o += T
        Pv[o:o + T] = wl * ny_ * ny_; o += T
        Pv[o:o + T] = 2.0 * cfg.w_yaw * w; o += T
        Pv[o:o + T] = 2.0 * cfg.w_v * w; o += T
        du = np.tile([cfg.w_a, cfg.w_delta], T) + 2 * np.tile([cfg.w_da, cfg.w_ddelta], T)
        du[-NU:] -= np.array([cfg.w_da, cfg.w_ddelta])  # the last control has one rate term
        Pv[o:o + NU * T] = 2.0 * du; o += NU * T
        Pv[o:o + NU * (T - 1)] = -2.0 * np.tile([cfg.w_da, cfg.w_ddelta], T - 1); o += NU * (T - 1)
        Pv[o:o + T] = 2.0 * cfg.q_corridor; o += T
        Pv[o:o + T] = 2.0 * cfg.q_speed; o += T
        q = np.zeros(self.n)
        nr = (sd.n * sd.r).sum(1)
        xs = NX * np.arange(1, T + 1)
        q[xs] = -wl * nr * nx_
        q[xs + 1] = -wl * nr * ny_
        q[xs + 2] = -2.0 * cfg.w_yaw * w * sd.yaw_ref
        q[xs + 3] = -2.0 * cfg.w_v * w * sd.v_ref
        q[self.off_u:self.off_u + NU] = -2.0 * np.array([cfg.w_da, cfg.w_ddelta]) * u_prev
        q[self.off_sc:self.off_sc + T] = cfg.rho_corridor
        q[self.off_sv:self.off_sv + T] = cfg.rho_speed
        # the constant terms of the cost (so that objectives compare with the NLP's)
        self.last_const = float(np.sum(w * (cfg.w_lat * nr ** 2 + cfg.w_yaw * sd.yaw_ref ** 2 + cfg.w_v * sd.v_ref ** 2))
                                + cfg.w_da * u_prev[0] ** 2 + cfg.w_ddelta * u_prev[1] ** 2)
        # ---- constraints
        v = self._A_coo_vals
        v[self.A_blocks["dyn_A"]] = -A.ravel()
        v[self.A_blocks["dyn_B"]] = -B.ravel()
        Xs = Xbar[1:]
        cs, sn = np.cos(Xs[:, 2]), np.sin(Xs[:, 2])
        Pb = np.asarray(cfg.lateral_points)
        Fb = np.asarray(cfg.front_points)
        # d c / d yaw for body point b: (-sin b_x - cos b_y, cos b_x - sin b_y)
        def dyaw(bp):
            return np.stack([-sn[:, None] * bp[None, :, 0] - cs[:, None] * bp[None, :, 1],
                             cs[:, None] * bp[None, :, 0] - sn[:, None] * bp[None, :, 1]], -1)
        def pos(bp):
            return np.stack([Xs[:, 0, None] + cs[:, None] * bp[None, :, 0] - sn[:, None] * bp[None, :, 1],
                             Xs[:, 1, None] + sn[:, None] * bp[None, :, 0] + cs[:, None] * bp[None, :, 1]], -1)
        dP, cP = dyaw(Pb), pos(Pb)  # (T, nP, 2)
        dF, cF = dyaw(Fb), pos(Fb)
        Gp = np.concatenate([sd.pt_n, (sd.pt_n * dP).sum(-1, keepdims=True)], -1)  # (T, nP, 3)
        Gf = np.concatenate([sd.fr_t, (sd.fr_t * dF).sum(-1, keepdims=True)], -1)
        G = np.concatenate([Gp, Gp, Gf], 1)  # (T, per, 3)
        v[self.A_blocks["corr_x"]] = G.ravel()
        Ax = v[self.A_perm]
        # bounds
        inf = np.inf
        l = np.empty(self.m)
        u = np.empty(self.m)
        l[self.row_init] = u[self.row_init] = x0
        l[self.row_dyn] = u[self.row_dyn] = c.ravel()
        umin = np.array([cfg.a_min, -cfg.delta_max])
        umax = np.array([cfg.a_max, cfg.delta_max])
        lu, uu = np.tile(umin, T), np.tile(umax, T)
        if trust is not None and Ubar is not None:
            # trust region on the step of the inputs (keeps the linearisation valid)
            tr = np.tile(np.asarray(trust, dtype=np.float64), T)
            ub = Ubar.ravel()
            lu = np.minimum(np.maximum(lu, ub - tr), uu)
            uu = np.maximum(np.minimum(uu, ub + tr), lu)
        l[self.row_inp] = lu
        u[self.row_inp] = uu
        rate = np.array([cfg.jerk_max, cfg.delta_rate_max]) * cfg.dt
        lr = np.tile(-rate, T)
        ur = np.tile(rate, T)
        lr[:NU] += u_prev
        ur[:NU] += u_prev
        l[self.row_rate], u[self.row_rate] = lr, ur
        l[self.row_cap], u[self.row_cap] = 0.0, np.minimum(sd.v_cap, cfg.v_max)
        # corridor: linearised g(x) = n.(c(x) - r): constant part
        Xb3 = Xs[:, None, :3]
        gz_p = (Gp * Xb3).sum(-1)  # G xbar
        g0_p = (sd.pt_n * cP).sum(-1) - sd.pt_nr  # g(xbar)
        lo = np.where(np.arange(T)[:, None] < hard_stages, sd.pt_lo_hard, sd.pt_lo)
        hi = np.where(np.arange(T)[:, None] < hard_stages, sd.pt_hi_hard, sd.pt_hi)
        lo_row = lo - g0_p + gz_p
        hi_row = hi - g0_p + gz_p
        gz_f = (Gf * Xs[:, None, :3]).sum(-1)
        h0_f = sd.fr_off + (sd.fr_t * cF).sum(-1)  # progress at xbar
        stop_row = sd.s_stop - (cfg.length_m / 2 - Fb[None, :, 0]) - h0_f + gz_f
        lc = np.concatenate([lo_row, np.full((T, nP), -inf), np.full((T, nF), -inf)], 1)
        uc = np.concatenate([np.full((T, nP), inf), hi_row, stop_row], 1)
        l[self.row_corr] = lc.ravel()
        u[self.row_corr] = uc.ravel()
        ls = np.zeros(2 * T)
        us = np.full(2 * T, inf)
        us[:min(hard_stages, T)] = 0.0
        l[self.row_slack], u[self.row_slack] = ls, us
        return Pv[self.P_perm], q, Ax, l, u

    def dual_shift_index(self, n_shift: int) -> np.ndarray:
        """Index idx (m,) so that y_new = y_old[idx] moves the constraint duals `n_shift` stages
        earlier (the last stages repeat the old last stage), matching a shifted primal guess."""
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
    for k in range(T):
        room = max(0.0, stop.s_front - cfg.length_m / 2 - s)
        vc = min(target_speed, math.sqrt(2 * stop.a_cap * room))
        a = float(np.clip((vc - v) / dt, cfg.a_min, cfg.a_max))
        vn = max(0.0, v + a * dt)
        s += 0.5 * (v + vn) * dt
        v = vn
        g = cor.interp(np.array([s]))
        kap = float(g["curvature"][0])
        U[k] = (a, float(steer_for_curvature(kap, cfg.wheelbase_m, cfg.delta_max)))
        X[k + 1, :2] = g["centre"][0]
        X[k + 1, 2] = float(g["heading"][0] - slip_for_curvature(kap, cfg.wheelbase_m, cfg.delta_max))
        X[k + 1, 3] = v
    return X, U


# ----------------------------------------------------------------------------------------------
@dataclass
class QPData:
    """One QP as handed to OSQP, in step form: z = z_bar + dz, min 1/2 dz'P dz + q'dz s.t.
    l <= A dz <= u (P upper triangular CSC). The step form keeps every row's magnitude small, so
    OSQP's relative tolerances mean millimetres, not a fraction of the distance from the ego."""

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    z_bar: np.ndarray
    const: float  # objective of the absolute problem at z_bar (objective = const + step objective)
    # (P, q and const include MPCConfig.cost_scale; MPCResult.objective divides it out)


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
        self._y: np.ndarray | None = None

    def reset_warm_start(self):
        """Forget the primal/dual iterate (after a failed solve)."""
        self._y = None
        if self._prob is not None:
            self._prob.warm_start(x=np.zeros(self.qp.n), y=np.zeros(self.qp.m))

    def settings(self) -> dict:
        c = self.cfg
        return dict(eps_abs=c.eps_abs, eps_rel=c.eps_rel, max_iter=c.max_iter, polishing=c.polish, verbose=False,
                    warm_starting=True, adaptive_rho=True, check_termination=5, rho=c.osqp_rho)

    def build(self, x0, u_prev, Xbar, Ubar, sd: StageData, hard_stages: int) -> tuple[QPData, np.ndarray, np.ndarray]:
        """The step-form QP at the linearisation point (Xbar, Ubar); also returns Px, Ax data."""
        A, B, c = linearize(Xbar[:-1], Ubar, self.cfg.dt, self.cfg.wheelbase_m)
        trust = None if self.cfg.trust_a <= 0 else (self.cfg.trust_a, self.cfg.trust_delta)
        Px, q, Ax, l, u = self.qp.values(x0, u_prev, A, B, c, Xbar, sd, hard_stages, Ubar, trust)
        cs = self.cfg.cost_scale
        if cs != 1.0:
            Px, q = Px * cs, q * cs
        P, Am = self.qp.matrices(Px, Ax)
        zb = self.qp.pack(Xbar, Ubar)
        Pz = P @ zb + P.T @ zb - P.diagonal() * zb
        Az = Am @ zb
        const = float(0.5 * zb @ Pz + q @ zb)
        return QPData(P, q + Pz, Am, l - Az, u - Az, zb, const), Px, Ax

    def solve_qp(self, x0, u_prev, Xbar, Ubar, sd: StageData, hard_stages: int, z_warm=None,
                 dual_shift: int = 0):
        """One QP at the linearisation (Xbar, Ubar) -> (z (absolute), OSQP result).

        z_warm: primal warm start (absolute); dual_shift: stages the previous duals are moved by
        (a new frame: the guess was shifted by that many stages)."""
        qd, Px, Ax = self.build(x0, u_prev, Xbar, Ubar, sd, hard_stages)
        self.last_qp = qd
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
        res = self._prob.solve(raise_error=False)
        total = int(res.info.iter)
        for _ in range(self.cfg.max_iter_retries):  # hard QP: keep iterating from where it stopped
            if res.info.status_val != 7 or res.info.prim_res <= self.cfg.accept_prim_res:
                break
            res = self._prob.solve(raise_error=False)
            total += int(res.info.iter)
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
class MPC:
    """Facade over both backends with SQP/RTI iterations, warm starts across calls, footprint
    verification and the braking fallback. `solve()` never raises.

    Typical use per frame: `mpc.solve(corridor, speed, target_speed, u_prev, shift=...)` where the
    previous solution, moved into the current ego frame, is the warm start.
    """

    def __init__(self, cfg: MPCConfig = MPCConfig(), backend: str = "osqp", warm_start: bool = True):
        if backend not in ("osqp", "casadi"):
            raise ValueError(f"unknown MPC backend {backend!r}; expected 'osqp' or 'casadi'")
        self.cfg = cfg
        self.backend = backend
        self.warm = warm_start
        self.impl = OsqpMPC(cfg, warm_start) if backend == "osqp" else CasadiMPC(cfg)
        self._prev: tuple[np.ndarray, np.ndarray, np.ndarray | None] | None = None  # X, U, z
        self._fail_status = ""
        self._qp_gap = 0.0
        self._pending_shift = 0
        self._s_pts: np.ndarray | None = None

    def reset(self):
        self._prev = None
        self._s_pts = None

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
        return Xn, Us

    # ---- solve --------------------------------------------------------------------------------
    def solve(self, corridor: Corridor, speed: float, target_speed: float,
              u_prev=(0.0, 0.0), guess=None, iterations: int | None = None,
              hard_stages: int | None = None) -> MPCResult:
        """Plan from the ego state (0, 0, 0, speed) inside `corridor`.

        guess: (X (T+1, 4), U (T, 2)) linearisation/initial point in this ego frame (e.g. from
        `shifted_guess`); None: cold start along the centre line. iterations: SQP iterations
        (OSQP) or outer iterations (CasADi); default cold/warm counts from the config.
        """
        t0 = time.perf_counter()
        cfg = self.cfg
        if guess is None:
            self._pending_shift = 0
        x0 = np.array([0.0, 0.0, 0.0, max(0.0, float(speed))])
        u_prev = np.asarray(u_prev, dtype=np.float64).reshape(NU)
        u_prev = np.clip(u_prev, [cfg.a_min, -cfg.delta_max], [cfg.a_max, cfg.delta_max])
        hard = cfg.hard_stages if hard_stages is None else int(hard_stages)
        try:
            if not corridor.ok:
                return self._brake(x0, u_prev, corridor, f"corridor_{corridor.reason}", t0)
            res = self._solve(corridor, x0, float(target_speed), u_prev, guess, iterations, hard, t0)
            if res is None and hard > 0:
                res = self._solve(corridor, x0, float(target_speed), u_prev, guess, iterations, 0, t0)
                if res is not None:
                    if res.status == "ok":
                        res.status = "ok_soft"
                    res.info["hard_relaxed"] = True
            if res is None:
                return self._brake(x0, u_prev, corridor, f"infeasible:{self._fail_status}", t0)
            return res
        except Exception as e:  # never raise to the caller
            return self._brake(x0, u_prev, corridor, f"error:{type(e).__name__}:{e}", t0)

    def _brake(self, x0, u_prev, corridor, reason, t0) -> MPCResult:
        X, U = braking_trajectory(x0, u_prev, self.cfg)
        depth = None
        try:
            if corridor is not None and not corridor.polygon.is_empty:
                depth = footprint_violation(X, corridor.polygon, self.cfg.length_m, self.cfg.width_m)
        except Exception:
            depth = None
        self._prev = (X, U, None)
        return MPCResult(X, U, self.times(), False, f"braking:{reason}", self.backend,
                         solve_ms=(time.perf_counter() - t0) * 1e3, footprint_depth=depth, solver_status=reason)

    def _solve(self, cor, x0, vt, u_prev, guess, iterations, hard, t0):
        cfg = self.cfg
        stop = stop_line(cor, float(x0[3]), float(u_prev[0]), cfg)
        if guess is None:
            Xq, Uq = initial_guess(x0, cor, cfg, vt, stop)
            n_it = cfg.sqp_iters_cold if self.backend == "osqp" else cfg.casadi_outer_cold
        else:
            Xq, Uq = (np.array(a, dtype=np.float64) for a in guess)
            Uq = np.clip(Uq, [cfg.a_min, -cfg.delta_max], [cfg.a_max, cfg.delta_max])
            n_it = cfg.sqp_iters_warm if self.backend == "osqp" else cfg.casadi_outer_warm
            if cfg.relinearize_on_rollout:
                Xq = rollout(x0, Uq, cfg.dt, cfg.wheelbase_m)
        Xq[0] = x0
        if iterations is not None:
            n_it = max(1, int(iterations))
        total_iter, status, obj = 0, "", float("nan")
        sc = sv = None
        s_pts = None
        it = 0
        max_it = n_it + cfg.sqp_extra_iters
        depth = None
        relaxed = False
        X = Xz = Xq
        while it < max_it:
            sd = stage_data(cor, Xq, cfg, vt, s_pts, stop)
            s_pts = sd.s_pts
            hard_k = hard
            if hard > 0 and sd.hard_violation(hard) > cfg.hard_precheck_m:
                hard_k, relaxed = 0, True  # the guess is already too far out: hard rows would be infeasible
            z_warm = self.qp_pack(Xq, Uq, sc, sv)
            if self.backend == "osqp":
                shift = self._pending_shift if it == 0 else 0
                if it == 0 and guess is None:
                    self.impl._y = None  # cold start: no duals to reuse
                z, res = self.impl.solve_qp(x0, u_prev, Xq, Uq, sd, hard_k, z_warm, shift)
                status = str(res.info.status)
                total_iter += int(res.info.iter)
                # max_iter: the iterate is used (real-time iteration); the rollout's footprint is
                # verified below like every other solution
                usable = res.info.status_val in (1, 2) or (
                    res.info.status_val == 7 and res.info.prim_res <= cfg.accept_prim_res)
                if usable and z is not None:
                    _, Uz, scz, svz = self.impl.qp.unpack(z)
                    usable = bool(np.abs(z).max() < 1e4 and scz.max() < 50.0 and svz.max() < 100.0)
                if not usable or z is None:  # solved / solved inaccurate / good enough at max_iter
                    self.impl.reset_warm_start()
                    self._fail_status = status
                    if res.info.status_val in (3, 4) or it == 0:
                        return None
                    break
                obj = (float(res.info.obj_val) + self.impl.last_qp.const) / cfg.cost_scale + self.impl.qp.last_const
            else:
                z, obj, stats = self.impl.solve_nlp(x0, u_prev, z_warm, sd, hard_k, self.warm)
                status = str(stats.get("return_status", ""))
                total_iter += int(stats.get("iter_count", 0))
                if not stats.get("success", False):
                    self._fail_status = status
                    if status in ("Infeasible_Problem_Detected",) or it == 0:
                        return None
                    break
            Xz, Uq, sc, sv = self.impl.qp.unpack(z)
            Uq = np.clip(Uq, [cfg.a_min, -cfg.delta_max], [cfg.a_max, cfg.delta_max])
            X = rollout(x0, Uq, cfg.dt, cfg.wheelbase_m)
            self._qp_gap = float(np.abs(X[:, :2] - Xz[:, :2]).max())
            # next linearisation point: the rollout (dynamically consistent) unless told otherwise
            Xq = X if cfg.relinearize_on_rollout else Xz
            it += 1
            if it >= n_it:
                depth = footprint_violation(X, cor.polygon, cfg.length_m, cfg.width_m)
                # iterate further only when the rollout leaves the corridor by more than the
                # solution itself planned to (linearisation error), not when the corridor is
                # simply too tight
                planned = float(np.max(sc)) + cfg.lat_margin_m if sc is not None else 0.0
                if depth.max() <= max(cfg.violation_tol_m, planned + cfg.violation_tol_m):
                    break
        if depth is None:
            depth = footprint_violation(X, cor.polygon, cfg.length_m, cfg.width_m)
        self._prev = (X.copy(), Uq.copy(), None)
        max_sc = float(np.max(sc)) if sc is not None else 0.0
        max_sv = float(np.max(sv)) if sv is not None else 0.0
        soft = max_sc > 1e-3 or max_sv > 1e-2 or relaxed
        st = "overrun" if stop.overrun else ("ok_soft" if soft else "ok")
        return MPCResult(X, Uq.copy(), self.times(), True, st, self.backend,
                         iterations=total_iter, sqp_iterations=it, solve_ms=(time.perf_counter() - t0) * 1e3,
                         objective=obj, max_slack_m=max_sc, max_speed_slack=max_sv, footprint_depth=depth,
                         solver_status=status, qp_states=Xz.copy(),
                         info={"hard_stages": 0 if relaxed else hard, "hard_relaxed": relaxed,
                               "qp_rollout_gap_m": self._qp_gap, "stop_line_m": stop.s_front,
                               "overrun": stop.overrun, "corridor_stop_m": stop.s_nominal,
                               "corridor_slack": None if sc is None else np.asarray(sc).copy(),
                               "speed_slack": None if sv is None else np.asarray(sv).copy()})

    def qp_pack(self, X, U, sc, sv):
        return self.impl.qp.pack(X, U, sc, sv)
