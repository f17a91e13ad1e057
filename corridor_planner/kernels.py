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


@numba.njit(cache=True)
def _nearest_node(px, py, C, start, stop, stride):
    """The node of C (indices range(start, stop, stride) clipped to the line) nearest (px, py), by
    np.argmin's rule: the first minimum, or the first NaN distance."""
    nS = C.shape[0]
    best, i = np.inf, -1
    for o in range(start, stop, stride):
        c = min(max(o, 0), nS - 1)
        dd = (px - C[c, 0]) ** 2 + (py - C[c, 1]) ** 2
        if math.isnan(dd):
            return c
        if i < 0 or dd < best:
            best, i = dd, c
    return i


@numba.njit("Tuple((float64[:], float64[:]))(float64[:, :], Array(float64, 2, 'A', readonly=True), "
             "Array(float64, 1, 'A', readonly=True), float64[:], boolean, float64)", cache=True)
def project_global(p: np.ndarray, C: np.ndarray, S: np.ndarray, s_guess: np.ndarray, use_guess: bool,
                   window_m: float):
    """Nearest points of p (N, 2) on the polyline C (nS nodes, arc lengths S) -> (s (N,), signed
    lateral offset e (N,), left +): the whole-line search of `Corridor.project` (every 4th node,
    then the 4 nodes either side of the nearest, then the two segments beside the nearest node;
    the end segments extend along the end tangents). use_guess: only nodes within window_m of
    s_guess (N,) are searched in the coarse pass, unless none is."""
    N = p.shape[0]
    nS = C.shape[0]
    step = 4 if nS > 32 else 1
    s_out = np.empty(N)
    e_out = np.empty(N)
    for q in range(N):
        px, py = p[q, 0], p[q, 1]
        # coarse pass (np.argmin's rule: the first minimum, or the first NaN)
        ic = -1
        best = np.inf
        if use_guess:
            for c in range(0, nS, step):
                if abs(S[c] - s_guess[q]) > window_m:
                    continue
                dd = (px - C[c, 0]) ** 2 + (py - C[c, 1]) ** 2
                if dd < best:
                    best, ic = dd, c
        if ic < 0:
            ic = _nearest_node(px, py, C, 0, nS, step)
        # fine pass over the nodes around the coarse one
        i = _nearest_node(px, py, C, ic - step, ic + step + 1, 1) if step > 1 else ic
        bd, bs, be = np.inf, np.nan, np.nan
        for jj in range(2):
            j = max(i - 1, 0) if jj == 0 else min(i, nS - 2)
            ax, ay = C[j, 0], C[j, 1]
            dx, dy = C[j + 1, 0] - ax, C[j + 1, 1] - ay
            L2 = max(dx * dx + dy * dy, 1e-12)
            rx, ry = px - ax, py - ay
            t = (rx * dx + ry * dy) / L2
            lo = -np.inf if j == 0 else 0.0
            hi = np.inf if j == nS - 2 else 1.0
            t = min(max(t, lo), hi)
            qx, qy = ax + t * dx, ay + t * dy
            dd = (px - qx) ** 2 + (py - qy) ** 2
            seglen = math.sqrt(L2)
            if dd < bd:
                bd = dd
                bs = S[j] + t * seglen
                be = (dx * ry - dy * rx) / seglen
        s_out[q] = bs
        e_out[q] = be
    return s_out, e_out


@numba.njit(cache=True)
def _deepest_vertex(V, x, y, c, s, hl, hw, best):
    """max(best, the deepest penetration (m) of a point of V (M, 2) into the 2 hl x 2 hw rectangle
    centred at (x, y) with heading (cos, sin) = (c, s)): the vertex test of `vertex_penetration`
    and `footprint_depths`."""
    for m in range(V.shape[0]):
        dx, dy = V[m, 0] - x, V[m, 1] - y
        pen = min(hl - abs(c * dx + s * dy), hw - abs(-s * dx + c * dy))
        if pen > best:
            best = pen
    return best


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
        out[k] = _deepest_vertex(V, X[k, 0], X[k, 1], math.cos(X[k, 2]), math.sin(X[k, 2]), hl, hw, 0.0)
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


@numba.njit("void(float64[:, :], Array(float64, 2, 'A', readonly=True), int64, int64, boolean, float64[:, :], "
            "float64[:, :], float64[:], float64[:, :], float64[:], float64[:], float64[:], "
            "float64[:, :], float64[:, :], float64[:], float64[:], float64[:], "
            "float64, float64, float64, float64, float64, float64, float64, float64, float64, float64[:, :, :], "
            "float64[:, :], float64[:, :], float64[:], float64[:], float64[:], float64[:], "
            "float64[:, :, :], float64[:, :], float64[:, :], float64[:, :], float64[:, :], float64[:, :], "
            "float64[:, :, :], float64[:, :], float64[:, :], float64[:, :])", cache=True)
def stage_geometry(X, B, nP, nF, f_is_c, est,
                   C, S, D, L2s, LOT, HIT,
                   M, DM, lo_w, hi_w, curv,
                   s_pass, s_stop, a_cap, half_length, L, delta_max, target_speed, a_lat_max, margin, tight,
                   out_r, out_n, out_s, out_yaw, out_vref, out_vcap,
                   out_ptn, out_nr, out_lo, out_hi, out_lo_hard, out_hi_hard,
                   out_ft, out_foff, out_g0, out_sall):
    """The corridor geometry of the stages of a guess (`corridor_planner.mpc.stage_data`, whose
    docstring has the meaning of every output), in one pass: X (T+1, 4) the guess (ego frame, m,
    rad, m/s); B (nB, 2) body points (body frame m: the nP lateral points, then the nF front
    points unless f_is_c, they are at the centre); est (T, 1 + nB) starting estimates of the
    centre's and body points' arc lengths; C, S, D, L2s, LOT, HIT the centre line as
    `project_local` takes it; M (S, 6), DM (S-1, 6) the fields of `Corridor.interp_fields`; lo_w,
    hi_w the windowed lateral bounds; curv the curvature samples; tight (T, nP, 2) extra margins
    or shape (0, 0, 0) for none. Writes the out_* arrays (T rows each; out_sall (T, 1 + nP + nF))."""
    T = X.shape[0] - 1
    nB = B.shape[0]
    nS = S.shape[0]
    npt = 1 + nB
    # projections of the centre and the body points (the local search of project_local)
    q = np.empty((T * npt, 2))
    bx = np.empty((T, nP + nF))
    by = np.empty((T, nP + nF))
    for k in range(T):
        xk, yk, c, s = X[k + 1, 0], X[k + 1, 1], math.cos(X[k + 1, 2]), math.sin(X[k + 1, 2])
        q[k * npt, 0], q[k * npt, 1] = xk, yk
        for b in range(nB):
            px = xk + c * B[b, 0] - s * B[b, 1]
            py = yk + s * B[b, 0] + c * B[b, 1]
            bx[k, b], by[k, b] = px, py
            q[k * npt + 1 + b, 0], q[k * npt + 1 + b, 1] = px, py
        if f_is_c:
            for f in range(nF):
                bx[k, nP + f], by[k, nP + f] = xk, yk
    s_q, _ = project_local(q, est.ravel().copy(), C, S, D, L2s, LOT, HIT, 24, 4)
    for k in range(T):
        out_sall[k, 0] = s_q[k * npt]
        for b in range(nB):
            out_sall[k, 1 + b] = s_q[k * npt + 1 + b]
        if f_is_c:
            for f in range(nF):
                out_sall[k, 1 + nP + f] = s_q[k * npt]
    sb_max = math.sin(math.atan(0.5 * math.tan(delta_max)))
    ahead = max(1.0, X[0, 3]) * 1.0
    s0, s1 = S[0], S[nS - 1]
    fv = np.empty(6)
    for k in range(T):
        for j in range(1 + nP + nF):
            # interp_fields: the six fields at the clamped arc length
            sc = min(max(out_sall[k, j], s0), s1)
            i = np.searchsorted(S, sc, side="right") - 1
            i = min(max(i, 0), nS - 2)
            ds = sc - S[i]
            for f in range(6):
                fv[f] = M[i, f] + ds * DM[i, f]
            if j == 0:
                out_r[k, 0], out_r[k, 1] = fv[0], fv[1]
                out_n[k, 0], out_n[k, 1] = -math.sin(fv[2]), math.cos(fv[2])
                out_s[k] = out_sall[k, 0]
                out_yaw[k] = fv[2] - math.asin(min(max(fv[3] * L / 2, -sb_max), sb_max))
            elif j <= nP:
                p = j - 1
                pnx, pny = -math.sin(fv[2]), math.cos(fv[2])
                out_ptn[k, p, 0], out_ptn[k, p, 1] = pnx, pny
                nr = pnx * fv[0] + pny * fv[1]
                out_nr[k, p] = nr
                out_g0[k, p] = pnx * bx[k, p] + pny * by[k, p] - nr
                # the tightest of the two windowed sections around the (passable) arc length
                sb = min(max(min(out_sall[k, j], s_pass), s0), s1)
                i2 = np.searchsorted(S, sb, side="right") - 1
                i2 = min(max(i2, 0), nS - 1)
                j2 = min(i2 + 1, nS - 1)
                lo = max(lo_w[i2], lo_w[j2])
                hi = min(hi_w[i2], hi_w[j2])
                if tight.shape[0] > 0:
                    lo, hi = lo + tight[k, p, 0], hi - tight[k, p, 1]
                    if lo > hi:
                        mid = 0.5 * (lo + hi)
                        lo, hi = mid, mid
                out_lo_hard[k, p], out_hi_hard[k, p] = lo, hi
                out_lo[k, p], out_hi[k, p] = lo + margin, hi - margin
            else:
                f = j - 1 - nP
                ftx, fty = math.cos(fv[2]), math.sin(fv[2])
                out_ft[k, f, 0], out_ft[k, f, 1] = ftx, fty
                out_foff[k, f] = out_sall[k, j] - (ftx * bx[k, nP + f] + fty * by[k, nP + f])
        s_c = out_sall[k, 0]
        room = max(0.0, s_stop - half_length - s_c)
        vcap = math.sqrt(2.0 * a_cap * room)
        out_vcap[k] = vcap
        # curvature speed limit, looking ahead one second along the path (np.interp semantics)
        kmax = 0.0
        for m in range(6):
            x = s_c + (ahead / 5.0) * m
            kk = abs(np.interp(x, S, curv))
            if kk > kmax:
                kmax = kk
        v_curv = math.sqrt(a_lat_max / max(kmax, 1e-6))
        out_vref[k] = min(min(target_speed, v_curv), vcap)


@numba.njit("float64(float64[:], float64[:], float64[:, :, :], float64[:, :, :], float64[:, :], float64[:, :], float64[:, :], "
            "float64[:, :], float64[:, :], float64[:], float64[:], float64[:], float64[:, :, :], float64[:, :], "
            "float64[:, :], float64[:, :], float64[:, :], float64[:, :], float64[:, :, :], float64[:, :], float64, "
            "int64, float64, float64, int64, float64, "
            "float64[:], float64[:], int64[:], int64[:], int64[:], float64[:], int64[:], int64[:], int64[:], "
            "float64[:], float64[:], float64[:], float64[:], float64[:], float64[:], "
            "Array(float64, 2, 'A', readonly=True), Array(float64, 2, 'A', readonly=True), float64[:], float64[:], "
            "float64, float64, float64, float64, float64, float64, float64, float64, float64, "
            "int64, int64, int64, int64, int64, int64, int64, int64, int64, int64, "
            "float64[:], float64[:], float64[:], float64[:], float64[:])", cache=True)
def qp_step_values(x0, u_prev, A, B, F, Xbar, Ubar,
                   r, n, yaw_ref, v_ref, v_cap, pt_n, pt_nr, pt_lo, pt_hi, pt_lo_hard, pt_hi_hard, fr_t, fr_off, s_stop,
                   hard_stages, trust_a, trust_d, relax_stages, relax,
                   w, Px0, pi_xx, pi_xy, pi_yy, Ax0, ai_dynA, ai_dynB, ai_corr,
                   l0, u0, umin, umax, lr, ur, Pb, Fb, stop_off, wdu,
                   w_lat, w_yaw, w_v, w_a, w_delta, rho_corridor, rho_speed, v_max, cs,
                   row_dyn, row_inp, row_rate, row_cap, row_corr, row_slack, off_u, off_sc, off_sv, nz,
                   Px, g, Ax, l, u):
    """The step-form QP data at z_bar = (Xbar, Ubar, 0, 0) (`LinearMPCQP.values_step`, whose
    docstring has the problem): fills Px, g (scaled cost gradient), Ax, l, u in the structure's
    CSC / row order and returns the unscaled cost at z_bar. trust_a < 0: no trust region;
    relax_stages > 0: the first relax_stages' rate limits times relax. Units: the ego frame (m,
    rad, m/s, m/s^2)."""
    T = Ubar.shape[0]
    nP = Pb.shape[0]
    nF = Fb.shape[0]
    per = 2 * nP + nF
    inf = np.inf
    Px[:] = Px0
    Ax[:] = Ax0
    l[:] = l0
    u[:] = u0
    g[:] = 0.0
    J1 = 0.0
    for k in range(T):
        xk, yk, hk, vk = Xbar[k + 1, 0], Xbar[k + 1, 1], Xbar[k + 1, 2], Xbar[k + 1, 3]
        nx, ny = n[k, 0], n[k, 1]
        wl = 2.0 * w_lat * w[k]
        Px[pi_xx[k]] = cs * wl * nx * nx
        Px[pi_xy[k]] = cs * wl * nx * ny
        Px[pi_yy[k]] = cs * wl * ny * ny
        e = nx * (xk - r[k, 0]) + ny * (yk - r[k, 1])
        ey = hk - yaw_ref[k]
        ev = vk - v_ref[k]
        xs = 4 * (k + 1)
        g[xs] = wl * nx * e
        g[xs + 1] = wl * ny * e
        g[xs + 2] = 2.0 * w_yaw * w[k] * ey
        g[xs + 3] = 2.0 * w_v * w[k] * ev
        J1 += w[k] * (w_lat * e * e + w_yaw * ey * ey + w_v * ev * ev)
    # controls: size and rate terms
    J2 = 0.0
    for k in range(T):
        for j in range(2):
            ub = Ubar[k, j]
            du = ub - (u_prev[j] if k == 0 else Ubar[k - 1, j])
            wu = w_a if j == 0 else w_delta
            gk = 2.0 * wu * ub + 2.0 * wdu[j] * du
            if k < T - 1:
                du1 = Ubar[k + 1, j] - ub
                gk -= 2.0 * wdu[j] * du1
            g[off_u + 2 * k + j] = gk
            J2 += ub * ub * wu + du * du * wdu[j]
    for k in range(T):
        g[off_sc + k] = rho_corridor
        g[off_sv + k] = rho_speed
    for i in range(nz):
        g[i] *= cs
    # the constraint matrix: dynamics, corridor rows
    for k in range(T):
        for i in range(4):
            for j in range(4):
                Ax[ai_dynA[16 * k + 4 * i + j]] = -A[k, i, j]
            for j in range(2):
                Ax[ai_dynB[8 * k + 2 * i + j]] = -B[k, i, j]
    for k in range(T):
        hk = Xbar[k + 1, 2]
        cth, sth = math.cos(hk), math.sin(hk)
        xk, yk = Xbar[k + 1, 0], Xbar[k + 1, 1]
        hard = k < hard_stages
        base = row_corr + per * k
        for p in range(nP):
            pnx, pny = pt_n[k, p, 0], pt_n[k, p, 1]
            dPx = -sth * Pb[p, 0] - cth * Pb[p, 1]
            dPy = cth * Pb[p, 0] - sth * Pb[p, 1]
            gy = pnx * dPx + pny * dPy
            for half in range(2):
                o = 3 * (per * k + half * nP + p)
                Ax[ai_corr[o]], Ax[ai_corr[o + 1]], Ax[ai_corr[o + 2]] = pnx, pny, gy
            cPx = xk + cth * Pb[p, 0] - sth * Pb[p, 1]
            cPy = yk + sth * Pb[p, 0] + cth * Pb[p, 1]
            g0 = pnx * cPx + pny * cPy - pt_nr[k, p]
            lo = pt_lo_hard[k, p] if hard else pt_lo[k, p]
            hi = pt_hi_hard[k, p] if hard else pt_hi[k, p]
            l[base + p] = lo - g0
            u[base + p] = inf
            l[base + nP + p] = -inf
            u[base + nP + p] = hi - g0
        for f in range(nF):
            ftx, fty = fr_t[k, f, 0], fr_t[k, f, 1]
            dFx = -sth * Fb[f, 0] - cth * Fb[f, 1]
            dFy = cth * Fb[f, 0] - sth * Fb[f, 1]
            o = 3 * (per * k + 2 * nP + f)
            Ax[ai_corr[o]], Ax[ai_corr[o + 1]], Ax[ai_corr[o + 2]] = ftx, fty, ftx * dFx + fty * dFy
            cFx = xk + cth * Fb[f, 0] - sth * Fb[f, 1]
            cFy = yk + sth * Fb[f, 0] + cth * Fb[f, 1]
            h0 = fr_off[k, f] + ftx * cFx + fty * cFy
            l[base + 2 * nP + f] = -inf
            u[base + 2 * nP + f] = s_stop - stop_off[f] - h0
    # bounds minus the rows' values at z_bar
    for i in range(4):
        l[i] = u[i] = x0[i] - Xbar[0, i]
    for k in range(T):
        for i in range(4):
            l[row_dyn + 4 * k + i] = u[row_dyn + 4 * k + i] = F[k, i] - Xbar[k + 1, i]
    for k in range(T):
        for j in range(2):
            q = 2 * k + j
            ub = Ubar[k, j]
            lu, uu = umin[q], umax[q]
            if trust_a >= 0.0:
                tr = trust_a if j == 0 else trust_d
                lu = min(max(lu, ub - tr), uu)
                uu = max(min(uu, ub + tr), lu)
            l[row_inp + q] = lu - ub
            u[row_inp + q] = uu - ub
            rv = ub - (u_prev[j] if k == 0 else Ubar[k - 1, j])
            lrq, urq = lr[q], ur[q]
            if k < relax_stages:
                lrq, urq = lrq * relax, urq * relax
            l[row_rate + q] = lrq - rv
            u[row_rate + q] = urq - rv
        vb = Xbar[k + 1, 3]
        l[row_cap + k] = -vb
        u[row_cap + k] = min(v_cap[k], v_max) - vb
    for k in range(min(hard_stages, T)):
        u[row_slack + k] = 0.0
    return J1 + J2


@numba.njit("float64[:](float64[:, :], Array(float64, 2, 'A', readonly=True), Array(int64, 1, 'A', readonly=True), "
            "float64, float64, boolean)", cache=True)
def footprint_depths(X, V, starts, length, width, with_vertices):
    """How far (m) each state's length x width rectangle (X (K, >=3): x, y, yaw; polygon frame)
    leaves a polygon given by its closed rings (V (M, 2): every ring's coordinates, ring r being
    V[starts[r]:starts[r + 1]] with its first point repeated last; exterior first, then holes)
    -> (K,): the largest distance of a corner outside the polygon (in/out by the even-odd rule
    over all rings; a corner within 1e-12 m of the boundary counts as inside) and, with
    with_vertices, the deepest penetration of a ring vertex into the rectangle
    (`vertex_penetration`), whichever is larger. The arithmetic of
    `corridor_planner.mpc.footprint_violation`, which checks it against shapely."""
    K = X.shape[0]
    R = starts.shape[0] - 1
    out = np.zeros(K)
    hl, hw = 0.5 * length, 0.5 * width
    for k in range(K):
        c, s = math.cos(X[k, 2]), math.sin(X[k, 2])
        best = 0.0
        for q in range(4):
            lx = -hl if (q == 0 or q == 3) else hl
            ly = -hw if q < 2 else hw
            px = (c * lx - s * ly) + X[k, 0]
            py = (s * lx + c * ly) + X[k, 1]
            inside = False
            for r in range(R):
                for m in range(starts[r], starts[r + 1] - 1):
                    ay, by = V[m, 1], V[m + 1, 1]
                    if (ay > py) != (by > py):
                        ax, bx = V[m, 0], V[m + 1, 0]
                        if px < ax + (py - ay) * (bx - ax) / (by - ay):
                            inside = not inside
            if inside:
                continue
            d2 = np.inf  # outside (or on the boundary): the distance to the nearest edge
            for r in range(R):
                for m in range(starts[r], starts[r + 1] - 1):
                    ax, ay = V[m, 0], V[m, 1]
                    ex, ey = V[m + 1, 0] - ax, V[m + 1, 1] - ay
                    L2 = ex * ex + ey * ey
                    t = 0.0 if L2 <= 0.0 else ((px - ax) * ex + (py - ay) * ey) / L2
                    t = min(max(t, 0.0), 1.0)
                    dx, dy = px - (ax + t * ex), py - (ay + t * ey)
                    dd = dx * dx + dy * dy
                    if dd < d2:
                        d2 = dd
            d = math.sqrt(d2)
            if d > 1e-12 and d > best:
                best = d
        if with_vertices:
            best = _deepest_vertex(V, X[k, 0], X[k, 1], c, s, hl, hw, best)
        out[k] = best
    return out
