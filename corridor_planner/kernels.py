"""Compiled inner loops of the MPC's real-time path (numba, compiled once and cached on disk).

Each function here is a scalar loop that replaces a vectorised numpy version whose cost was
numpy's per-call overhead on arrays of 20-100 elements, not arithmetic: run every SQP iteration,
they were about a third of a warm-started solve's wall time (rollout, RK4 linearisation, the
local projection of the body points onto the centre line). The maths is unchanged; the callers
(`corridor_planner.mpc.rollout`, `linearize_fast`, `Corridor.project_local`) keep the documented
interfaces, frames and units, and the tests compare them with finite differences, the generic
`linearize` and shapely.

Frames and units: the ego frame of DESIGN.md (x forward, y left, m; yaw rad CCW; v m/s;
a m/s^2; delta rad, left +), the kinematic bicycle with the reference point at the vehicle
centre (beta = atan(tan(delta) / 2), yaw rate = v sin(beta) / (L / 2)).
"""
from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit("UniTuple(float64, 4)(float64, float64, float64, float64, float64, float64, float64, float64)",
            cache=True)
def rk4_step(px: float, py: float, psi: float, v: float, a: float, d: float, dt: float, L: float):
    """One RK4 step of dt from (px, py, psi, v) under (a, delta) -> the next (px, py, psi, v)."""
    beta = math.atan(0.5 * math.tan(d))
    sb = math.sin(beta) * 2.0 / L
    h2 = 0.5 * dt
    h6 = dt / 6.0
    # k1..k4 (x, y, psi, v); the position terms depend on psi and v only
    v1, p1 = v, psi
    v2, p2 = v + h2 * a, psi + h2 * v1 * sb
    v3, p3 = v + h2 * a, psi + h2 * v2 * sb
    v4, p4 = v + dt * a, psi + dt * v3 * sb
    px += h6 * (v1 * math.cos(p1 + beta) + 2 * v2 * math.cos(p2 + beta) + 2 * v3 * math.cos(p3 + beta)
                + v4 * math.cos(p4 + beta))
    py += h6 * (v1 * math.sin(p1 + beta) + 2 * v2 * math.sin(p2 + beta) + 2 * v3 * math.sin(p3 + beta)
                + v4 * math.sin(p4 + beta))
    psi += h6 * sb * (v1 + 2 * v2 + 2 * v3 + v4)
    return px, py, psi, v + dt * a


@numba.njit("float64[:, :](float64[:], float64[:, :], float64, float64)", cache=True)
def rk4_rollout(x0: np.ndarray, U: np.ndarray, dt: float, L: float) -> np.ndarray:
    """x0 (4,) x, y, yaw, v; U (T, 2) a, delta -> states (T+1, 4), one RK4 step of dt per control."""
    T = U.shape[0]
    X = np.empty((T + 1, 4))
    px, py, psi, v = x0[0], x0[1], x0[2], x0[3]
    X[0, 0], X[0, 1], X[0, 2], X[0, 3] = px, py, psi, v
    for k in range(T):
        px, py, psi, v = rk4_step(px, py, psi, v, U[k, 0], U[k, 1], dt, L)
        X[k + 1, 0], X[k + 1, 1], X[k + 1, 2], X[k + 1, 3] = px, py, psi, v
    return X


@numba.njit("Tuple((float64[:, :, :], float64[:, :, :], float64[:, :]))(float64[:, :], float64[:, :], float64, float64)", cache=True)
def rk4_linearize(xbar: np.ndarray, ubar: np.ndarray, dt: float, L: float):
    """Jacobians of the RK4 step at (xbar (T, 4), ubar (T, 2)) -> (A (T, 4, 4), B (T, 4, 2),
    F (T, 4)) with F the step itself. Only yaw and speed enter the dynamics, so the stage
    derivatives are 4-vectors over (psi, v, a, delta)."""
    n = xbar.shape[0]
    A = np.zeros((n, 4, 4))
    B = np.zeros((n, 4, 2))
    F = np.empty((n, 4))
    h = dt
    h6 = h / 6.0
    kk = 2.0 / L
    w = (1.0, 2.0, 2.0, 1.0)
    cs = (0.0, 0.5 * h, 0.5 * h, h)
    dvi = np.zeros(4)
    dth = np.zeros(4)
    dkx = np.zeros(4)
    dky = np.zeros(4)
    dkp = np.zeros(4)
    dFx = np.zeros(4)
    dFy = np.zeros(4)
    dFp = np.zeros(4)
    dpsi = np.zeros(4)
    for t in range(n):
        psi, v = xbar[t, 2], xbar[t, 3]
        a, d = ubar[t, 0], ubar[t, 1]
        td = math.tan(d)
        beta = math.atan(0.5 * td)
        dbeta = 0.5 * (1.0 + td * td) / (1.0 + 0.25 * td * td)
        sbk, cbk = math.sin(beta) * kk, math.cos(beta) * kk
        Fx = Fy = Fp = 0.0
        for j in range(4):
            dFx[j] = dFy[j] = dFp[j] = 0.0
            dpsi[j] = 0.0
        dpsi[0] = 1.0
        psi_i = psi
        for i in range(4):
            vi = v + cs[i] * a
            dvi[0], dvi[1], dvi[2], dvi[3] = 0.0, 1.0, cs[i], 0.0
            th = psi_i + beta
            c, s = math.cos(th), math.sin(th)
            for j in range(4):
                dth[j] = dpsi[j]
            dth[3] += dbeta
            kx, ky, kp = vi * c, vi * s, vi * sbk
            for j in range(4):
                dkx[j] = c * dvi[j] - (vi * s) * dth[j]
                dky[j] = s * dvi[j] + (vi * c) * dth[j]
                dkp[j] = sbk * dvi[j]
            dkp[3] += vi * cbk * dbeta
            wi = w[i]
            Fx += wi * kx
            Fy += wi * ky
            Fp += wi * kp
            for j in range(4):
                dFx[j] += wi * dkx[j]
                dFy[j] += wi * dky[j]
                dFp[j] += wi * dkp[j]
            if i < 3:
                psi_i = psi + cs[i + 1] * kp
                for j in range(4):
                    dpsi[j] = cs[i + 1] * dkp[j]
                dpsi[0] += 1.0
        F[t, 0] = xbar[t, 0] + h6 * Fx
        F[t, 1] = xbar[t, 1] + h6 * Fy
        F[t, 2] = psi + h6 * Fp
        F[t, 3] = v + h * a
        A[t, 0, 0] = A[t, 1, 1] = A[t, 3, 3] = 1.0
        A[t, 0, 2], A[t, 0, 3] = h6 * dFx[0], h6 * dFx[1]
        A[t, 1, 2], A[t, 1, 3] = h6 * dFy[0], h6 * dFy[1]
        A[t, 2, 2], A[t, 2, 3] = h6 * dFp[0] + 1.0, h6 * dFp[1]
        B[t, 0, 0], B[t, 0, 1] = h6 * dFx[2], h6 * dFx[3]
        B[t, 1, 0], B[t, 1, 1] = h6 * dFy[2], h6 * dFy[3]
        B[t, 2, 0], B[t, 2, 1] = h6 * dFp[2], h6 * dFp[3]
        B[t, 3, 0] = h
    return A, B, F


@numba.njit("Tuple((float64[:], float64[:]))(float64[:, :], float64[:], float64[:, :], float64[:], float64[:, :], "
             "float64[:], float64[:], float64[:], int64, int64)", cache=True)
def project_local(p: np.ndarray, s0: np.ndarray, C: np.ndarray, S: np.ndarray, D: np.ndarray,
                  L2s: np.ndarray, LOT: np.ndarray, HIT: np.ndarray, iters: int, k: int):
    """Foot points of p (N, 2) on the polyline C (S nodes, arc lengths S, segments D = diff(C),
    squared lengths L2s, parameter limits LOT/HIT: -inf/+inf at the ends extrapolate along the
    end tangents), each searched on the 2k+1 segments around its estimate s0 and again around the
    new foot while that lies on the first or last of them (at most `iters` passes)
    -> (s (N,), signed lateral offset e (N,), left +)."""
    N = p.shape[0]
    nS = S.shape[0]
    s_out = s0.copy()
    e_out = np.zeros(N)
    for q in range(N):
        px, py = p[q, 0], p[q, 1]
        for _ in range(max(1, iters)):
            i = np.searchsorted(S, s_out[q], side="right") - 1
            i = min(max(i, 0), nS - 2)
            best, bj, bt = np.inf, -1, 0.0
            for o in range(-k, k + 1):
                c = min(max(i + o, 0), nS - 2)
                rx, ry = px - C[c, 0], py - C[c, 1]
                t = (rx * D[c, 0] + ry * D[c, 1]) / L2s[c]
                t = max(min(t, HIT[c]), LOT[c])
                qx, qy = rx - t * D[c, 0], ry - t * D[c, 1]
                dd = qx * qx + qy * qy
                if dd < best:
                    best, bj, bt = dd, c, t
            seg = math.sqrt(L2s[bj])
            s_out[q] = S[bj] + bt * seg
            rx, ry = px - C[bj, 0], py - C[bj, 1]
            e_out[q] = (D[bj, 0] * ry - D[bj, 1] * rx) / seg
            if not (((bj == i - k) and (bj > 0)) or ((bj == i + k) and (bj < nS - 2))):
                break
    return s_out, e_out


@numba.njit("float64[:](float64[:, :], float64[:, :], float64, float64)", cache=True)
def vertex_penetration(X: np.ndarray, V: np.ndarray, length: float, width: float) -> np.ndarray:
    """For each state (x, y, yaw) of X (K, >=3): how deep (m) the deepest point of V (M, 2) lies
    inside the length x width rectangle centred there (distance to its boundary; 0 when none is
    inside) -> (K,). The polygon-vertex half of the footprint check (a boundary cutting into the
    rectangle between its corners)."""
    K = X.shape[0]
    out = np.zeros(K)
    hl, hw = 0.5 * length, 0.5 * width
    for k in range(K):
        c, s = math.cos(X[k, 2]), math.sin(X[k, 2])
        best = 0.0
        for m in range(V.shape[0]):
            dx, dy = V[m, 0] - X[k, 0], V[m, 1] - X[k, 1]
            pen = min(hl - abs(c * dx + s * dy), hw - abs(-s * dx + c * dy))
            if pen > best:
                best = pen
        out[k] = best
    return out


@numba.njit("Tuple((float64[:, :], float64[:, :]))(float64[:], float64, float64, float64[:], float64[:], int64, float64, "
             "float64, float64, float64, float64)", cache=True)
def brake_along_path(x0: np.ndarray, a0: float, d0: float, d_plan: np.ndarray, U_delta: np.ndarray, T: int,
                     dt: float, a_min: float, jerk: float, rate: float, L: float):
    """Braking as hard as allowed (a jerk-limited ramp from a0 to a_min, cut to stop exactly) while
    steering as a planned path does at the same distance travelled (d_plan (T+1,): the plan's
    cumulative distance per stage, U_delta (T,): its steering; rate-limited from d0)
    -> (states (T+1, 4), controls (T, 2)); see `corridor_planner.mpc.brake_along_path`."""
    Xb = np.empty((T + 1, 4))
    Ub = np.zeros((T, 2))
    Xb[0, 0], Xb[0, 1], Xb[0, 2], Xb[0, 3] = x0[0], x0[1], x0[2], max(0.0, x0[3])
    a = a0
    d_prev = d0
    dist = 0.0
    for k in range(T):
        a = max(a_min, a - jerk * dt)
        v = Xb[k, 3]
        ak = a if v + a * dt >= 0.0 else -v / dt
        # the planned steering at this stage's mid distance (stage j covers d_plan[j]..d_plan[j+1])
        d_mid = dist + 0.5 * max(0.0, v * dt + 0.5 * ak * dt * dt)
        j = np.searchsorted(d_plan, d_mid, side="right") - 1
        j = min(max(j, 0), T - 1)
        dk = min(max(U_delta[j], d_prev - rate), d_prev + rate)
        Ub[k, 0], Ub[k, 1] = ak, dk
        px, py = Xb[k, 0], Xb[k, 1]
        nx, ny, npsi, nv = rk4_step(px, py, Xb[k, 2], v, ak, dk, dt, L)
        Xb[k + 1, 0], Xb[k + 1, 1], Xb[k + 1, 2], Xb[k + 1, 3] = nx, ny, npsi, max(0.0, nv)
        dist += math.hypot(nx - px, ny - py)
        d_prev = dk
    return Xb, Ub
