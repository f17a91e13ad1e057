"""corridor_planner.kernels: the compiled inner loops agree with the numpy formulas they replace."""
import math

import numpy as np
import pytest

from corridor_planner import kernels
from corridor_planner.mpc import EGO_LENGTH, bicycle_step, linearize, linearize_fast, rollout


def _rk4_step(px, py, psi, v, a, d, dt, L):
    """The reference: bicycle_step in scalar Python maths, in the kernels' order of operations."""
    beta = math.atan(0.5 * math.tan(d))
    sb = math.sin(beta) * 2.0 / L
    h2 = 0.5 * dt
    v1, p1 = v, psi
    v2, p2 = v + h2 * a, psi + h2 * v1 * sb
    v3, p3 = v + h2 * a, psi + h2 * v2 * sb
    v4, p4 = v + dt * a, psi + dt * v3 * sb
    cos, sin, h6 = math.cos, math.sin, dt / 6.0
    px += h6 * (v1 * cos(p1 + beta) + 2 * v2 * cos(p2 + beta) + 2 * v3 * cos(p3 + beta) + v4 * cos(p4 + beta))
    py += h6 * (v1 * sin(p1 + beta) + 2 * v2 * sin(p2 + beta) + 2 * v3 * sin(p3 + beta) + v4 * sin(p4 + beta))
    psi += h6 * sb * (v1 + 2 * v2 + 2 * v3 + v4)
    return px, py, psi, v + dt * a


@pytest.fixture(scope="module")
def random_plans():
    rng = np.random.default_rng(7)
    out = []
    for _ in range(50):
        x0 = np.array([rng.normal(0, 1), rng.normal(0, 1), rng.normal(0, 0.5), rng.uniform(0, 25)])
        U = np.stack([rng.uniform(-5, 5, 20), rng.uniform(-0.78, 0.78, 20)], 1)
        out.append((x0, U))
    return out


def test_rollout_matches_the_numpy_rk4_step(random_plans):
    for x0, U in random_plans:
        X = rollout(x0, U, 0.15)
        ref = [x0]
        for u in U:
            ref.append(bicycle_step(ref[-1], u, 0.15, EGO_LENGTH))
        assert np.abs(X - np.array(ref)).max() < 1e-10
        # bit-identical to the scalar Python step (same operations in the same order)
        x = tuple(x0)
        for k, (a, d) in enumerate(U):
            x = _rk4_step(*x, a, d, 0.15, EGO_LENGTH)
            assert tuple(X[k + 1]) == x


def test_linearisation_matches_the_generic_one(random_plans):
    for x0, U in random_plans:
        X = rollout(x0, U, 0.15)[:-1]
        A, B, F = linearize_fast(X, U, 0.15)
        A2, B2, c2 = linearize(X, U, 0.15)
        assert np.abs(A - A2).max() < 1e-12 and np.abs(B - B2).max() < 1e-12
        assert np.abs(F - np.einsum("kij,kj->ki", A2, X) - np.einsum("kij,kj->ki", B2, U) - c2).max() < 1e-12


def test_vertex_penetration_matches_broadcasting():
    rng = np.random.default_rng(3)
    X = np.stack([rng.uniform(-20, 20, 30), rng.uniform(-4, 4, 30), rng.normal(0, 0.6, 30)], 1)
    V = rng.uniform(-6, 6, (12, 2))
    c, s = np.cos(X[:, 2])[:, None], np.sin(X[:, 2])[:, None]
    dx, dy = V[None, :, 0] - X[:, 0, None], V[None, :, 1] - X[:, 1, None]
    ref = np.maximum(np.minimum(2.5 - np.abs(c * dx + s * dy), 1.0 - np.abs(-s * dx + c * dy)).max(1), 0.0)
    assert np.array_equal(kernels.vertex_penetration(X, V, 5.0, 2.0), ref)
    assert (ref > 0).any() and (ref == 0).any()


def test_brake_along_path_matches_the_python_loop(random_plans):
    """The compiled braking fallback equals the scalar-Python loop it replaces: jerk-limited ramp to
    a_min (cut to stop exactly), steering as the plan does at the same distance, rate-limited."""
    import bisect

    from corridor_planner.mpc import MPCConfig, brake_along_path
    cfg = MPCConfig()
    rng = np.random.default_rng(11)
    for x0, U in random_plans:
        X = rollout(x0, U, cfg.dt)
        u_prev = rng.normal(0.0, [3.0, 0.4])
        Xb, Ub = brake_along_path(x0, u_prev, X, U, cfg)
        d_plan = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(X[:, 0]), np.diff(X[:, 1])))]).tolist()
        a = float(np.clip(u_prev[0], cfg.a_min, cfg.a_max))
        d_prev = float(np.clip(u_prev[1], -cfg.delta_max, cfg.delta_max))
        x, dist, rate = (x0[0], x0[1], x0[2], max(0.0, x0[3])), 0.0, cfg.delta_rate_max * cfg.dt
        for k in range(cfg.horizon):
            a = max(cfg.a_min, a - cfg.jerk_max * cfg.dt)
            v = x[3]
            ak = a if v + a * cfg.dt >= 0.0 else -v / cfg.dt
            d_mid = dist + 0.5 * max(0.0, v * cfg.dt + 0.5 * ak * cfg.dt ** 2)
            j = min(max(bisect.bisect_right(d_plan, d_mid) - 1, 0), cfg.horizon - 1)
            dk = min(max(U[j, 1], d_prev - rate), d_prev + rate)
            assert (Ub[k, 0], Ub[k, 1]) == (ak, dk)
            x1 = _rk4_step(*x, ak, dk, cfg.dt, cfg.wheelbase_m)
            dist += math.hypot(x1[0] - x[0], x1[1] - x[1])
            x, d_prev = (x1[0], x1[1], x1[2], max(0.0, x1[3])), dk
            assert tuple(Xb[k + 1]) == x


# ---- the corridor geometry of the stages (kernels.stage_geometry behind mpc.stage_data) ----------
# the numpy implementation it replaced, kept as the reference
from corridor_planner.corridor import Corridor  # noqa: E402
from corridor_planner.mpc import (MPCConfig, StageData, StopLine, _body_points, slip_for_curvature,  # noqa: E402
                                  stop_line)

_SIX = np.arange(6.0)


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



def _stage_data_numpy(cor: Corridor, X: np.ndarray, cfg: MPCConfig, target_speed: float,
               s_pts_guess: np.ndarray | None = None, stop: StopLine | None = None,
               tight: np.ndarray | None = None) -> StageData:
    """Assign the corridor geometry to the stages of the guess X (T+1, 4).

    s_pts_guess: the previous assignment's `s_all` (T, 1+P+F) as the starting estimate of the
    projections (None: the guess's own path length for the centre). tight (T, P, 2): extra margins
    on the body points' lower / upper lateral bounds (footprint verification)."""
    T = cfg.horizon
    Xs = X[1:]
    P, F, f_is_c, B = _body_points(cfg.lateral_points, cfg.front_points)
    nP, nF = len(P), len(F)
    c, s_ = np.cos(Xs[:, 2]), np.sin(Xs[:, 2])
    bx = Xs[:, 0, None] + c[:, None] * B[None, :, 0] - s_[:, None] * B[None, :, 1]  # (T, P+F)
    by = Xs[:, 1, None] + s_[:, None] * B[None, :, 0] + c[:, None] * B[None, :, 1]
    nB = len(B)
    # centre and body points in one local projection, from the previous assignment or else from
    # the guess's own path length from the ego (the centre line starts at the ego), plus each body
    # point's offset along the car
    if s_pts_guess is not None and np.shape(s_pts_guess) == (T, 1 + nP + nF):
        est = s_pts_guess[:, :1 + nB]
    else:
        s_est = np.cumsum(np.hypot(np.diff(X[:, 0]), np.diff(X[:, 1])))
        est = np.concatenate([s_est[:, None], s_est[:, None] + B[None, :, 0]], 1)
    q = np.empty((T, 1 + nB, 2))
    q[:, 0] = Xs[:, :2]
    q[:, 1:, 0], q[:, 1:, 1] = bx, by
    s_q, _ = cor.project_local(q.reshape(-1, 2), np.ravel(est))
    s_q = s_q.reshape(T, 1 + nB)
    s_c, s_b = s_q[:, 0], s_q[:, 1:]
    if f_is_c:
        s_b = np.concatenate([s_b, np.repeat(s_c[:, None], nF, 1)], 1)
        bx = np.concatenate([bx, np.repeat(Xs[:, 0, None], nF, 1)], 1)
        by = np.concatenate([by, np.repeat(Xs[:, 1, None], nF, 1)], 1)
    s_all = np.concatenate([s_c[:, None], s_b], 1)
    f_all = cor.interp_fields(s_all.ravel()).reshape(T, 1 + nP + nF, 6)
    fc = f_all[:, 0]
    kappa = fc[:, 3]
    yaw_ref = fc[:, 2] - slip_for_curvature(kappa, cfg.wheelbase_m, cfg.delta_max)
    nrm = np.stack([-np.sin(fc[:, 2]), np.cos(fc[:, 2])], 1)
    # lateral body points: normals and centre points at their projections
    fp = f_all[:, 1:1 + nP]
    hp = fp[..., 2]
    pnx, pny = -np.sin(hp), np.cos(hp)
    sp_ = s_all[:, 1:1 + nP]
    # beyond the last passable section (the usable length) the corridor is too narrow or unknown:
    # points there (an overrun) keep the bounds of the last passable section
    s_pass = max(cor.s[0], min(cor.usable_length, cor.length) - 1e-6)
    lo, hi = _conservative_bounds(cor, np.minimum(sp_.ravel(), s_pass), cfg.bound_window_m)
    nr = pnx * fp[..., 0] + pny * fp[..., 1]
    g0 = pnx * bx[:, :nP] + pny * by[:, :nP] - nr
    # front points: progress along the centre line; beyond the ends it continues along the end
    # tangent: progress = off + t . c
    hf = f_all[:, 1 + nP:, 2]
    ftx, fty = np.cos(hf), np.sin(hf)
    foff = s_all[:, 1 + nP:] - (ftx * bx[:, nP:] + fty * by[:, nP:])
    if stop is None:
        stop = stop_line(cor, float(X[0, 3]), 0.0, cfg)
    s_stop = stop.s_front
    room = np.maximum(0.0, s_stop - cfg.length_m / 2 - s_c)
    v_cap = np.sqrt(2.0 * stop.a_cap * room)
    # curvature speed limit, looking ahead one second along the path
    ahead = max(1.0, float(X[0, 3])) * 1.0
    look = (s_c[:, None] + (ahead / 5.0) * _SIX[None]).ravel()
    kmax = np.abs(np.interp(look, cor.s, cor.curvature)).reshape(T, 6).max(1)
    v_curv = np.sqrt(cfg.a_lat_max / np.maximum(kmax, 1e-6))
    v_ref = np.minimum(np.minimum(target_speed, v_curv), v_cap)
    m = cfg.lat_margin_m
    lo = lo.reshape(T, nP)
    hi = hi.reshape(T, nP)
    if tight is not None:
        lo, hi = lo + tight[..., 0], hi - tight[..., 1]
        mid = 0.5 * (lo + hi)
        cross = lo > hi
        lo, hi = np.where(cross, mid, lo), np.where(cross, mid, hi)
    return StageData(
        r=fc[:, :2].copy(), n=nrm, s=s_c, yaw_ref=yaw_ref, v_ref=v_ref, v_cap=v_cap,
        pt_n=np.stack([pnx, pny], -1), pt_nr=nr,
        pt_lo=lo + m, pt_hi=hi - m,
        pt_lo_hard=lo, pt_hi_hard=hi,
        fr_t=np.stack([ftx, fty], -1), fr_off=foff, s_stop=s_stop,
        s_pts=sp_, pt_g0=g0, s_all=s_all)


def _recorded_stage_data_calls(max_calls: int = 400):
    """The arguments of every stage_data call of warm-started receding-horizon solves over the
    recorded corridors in tests/data (bench_mpc's replay; rescues and tightened re-solves
    included)."""
    import sys
    from pathlib import Path

    import corridor_planner.mpc as M

    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "benchmarks"))
    import bench_mpc as B

    calls = []
    real = M.stage_data

    def spy(cor, X, cfg, target_speed, s_pts_guess=None, stop=None, tight=None):
        calls.append((cor, np.array(X), cfg, target_speed, None if s_pts_guess is None else np.array(s_pts_guess),
                      stop, None if tight is None else np.array(tight)))
        return real(cor, X, cfg, target_speed, s_pts_guess, stop, tight)

    M.stage_data = spy
    try:
        for d in ("rescue_corridors", "brake_spiral_corridors", "lane_change_corridors", "rewarm_corridors"):
            B.run_mpc(B.load_episodes(root / "tests" / "data" / d), "osqp", "closed", 400, MPCConfig())
    finally:
        M.stage_data = real
    return calls[:max_calls], real


def test_stage_geometry_equals_the_numpy_stage_data():
    calls, stage_data = _recorded_stage_data_calls()
    assert len(calls) > 150
    n_tight = n_guess = n_none = 0
    worst = 0.0
    for cor, X, cfg, vt, sg, stop, tight in calls:
        got = stage_data(cor, X, cfg, vt, sg, stop, tight)
        ref = _stage_data_numpy(cor, X, cfg, vt, sg, stop, tight)
        for f in ("r", "n", "s", "yaw_ref", "v_ref", "v_cap", "pt_n", "pt_nr", "pt_lo", "pt_hi", "pt_lo_hard",
                  "pt_hi_hard", "fr_t", "fr_off", "s_pts", "pt_g0", "s_all"):
            a, b = getattr(got, f), getattr(ref, f)
            assert a.shape == b.shape, f
            worst = max(worst, float(np.abs(a - b).max()))
        assert got.s_stop == ref.s_stop
        n_tight += tight is not None
        n_guess += sg is not None
        n_none += stop is None
    # the same operations in the same order, bar the library's transcendental functions
    assert worst < 1e-12
    assert n_tight > 0 and n_guess > 0


def test_stage_geometry_from_no_estimate_and_no_stop_line():
    cfg = MPCConfig()
    from corridor_planner.corridor import build_corridor
    from corridor_planner.mpc import initial_guess, stage_data
    from corridor_planner.synthetic import corridor_polygon, path_poses

    rng = np.random.default_rng(3)
    for kind in ("left_turn", "right_turn", "straight"):
        cor = build_corridor(corridor_polygon(path_poses(kind, 40.0), 1.5))
        x0 = np.array([0.0, 0.0, 0.0, 9.0])
        X, _ = initial_guess(x0, cor, cfg, 9.0, stop_line(cor, 9.0, 0.0, cfg))
        for _ in range(5):
            Xp = X.copy()
            Xp[1:, :2] += rng.normal(0, 0.4, (len(X) - 1, 2))
            Xp[1:, 2] += rng.normal(0, 0.1, len(X) - 1)
            tight = np.abs(rng.normal(0, 0.3, (cfg.horizon, len(cfg.lateral_points), 2)))
            for tg in (None, tight):
                got = stage_data(cor, Xp, cfg, 12.0, None, None, tg)
                ref = _stage_data_numpy(cor, Xp, cfg, 12.0, None, None, tg)
                for f in ("r", "n", "yaw_ref", "v_ref", "v_cap", "pt_n", "pt_lo", "pt_hi", "pt_lo_hard", "fr_off",
                          "pt_g0", "s_all"):
                    assert np.abs(getattr(got, f) - getattr(ref, f)).max() < 1e-12, (kind, f)


# ---- the step-form QP data (kernels.qp_step_values behind LinearMPCQP.values_step) ---------------
from corridor_planner.mpc import NU, NX, OsqpMPC  # noqa: E402


def _values_step_numpy(self, x0, u_prev, A, B, F, Xbar, Ubar, sd: StageData, hard_stages: int, trust=None,
                rate_relax: tuple[int, float] | None = None):
    """The step-form QP data at z_bar = (Xbar, Ubar, 0, 0), in this structure's CSC order:
    -> (Px, q, Ax, l, u, J_bar) for min 1/2 dz'P dz + q'dz s.t. l <= A dz <= u, where q is
    the cost gradient at z_bar and l, u the bounds minus the rows' values at z_bar (all
    scaled by cost_scale where the cost enters), J_bar the unscaled absolute cost at z_bar.
    F: the RK4 steps at (Xbar[:-1], Ubar) (linearize_fast)."""
    cfg, T, nP = self.cfg, self.T, self.nP
    cs = cfg.cost_scale
    w = self._w
    inf = np.inf
    nF_ = len(cfg.front_points)
    _corr_inf_l = np.full((T, nP + nF_), -inf)
    _corr_inf_u = np.full((T, nP), inf)
    _xs = NX * np.arange(1, T + 1)
    _wu = np.array([cfg.w_a, cfg.w_delta])
    Xs = Xbar[1:]
    # ---- cost: P (position block), gradient and value at z_bar
    nx_, ny_ = sd.n[:, 0], sd.n[:, 1]
    wl = 2.0 * cfg.w_lat * w
    Px = self._Px0.copy()
    Px[self._pi_xx] = cs * wl * nx_ * nx_
    Px[self._pi_xy] = cs * wl * nx_ * ny_
    Px[self._pi_yy] = cs * wl * ny_ * ny_
    e = nx_ * (Xs[:, 0] - sd.r[:, 0]) + ny_ * (Xs[:, 1] - sd.r[:, 1])
    ey = Xs[:, 2] - sd.yaw_ref
    ev = Xs[:, 3] - sd.v_ref
    dU = Ubar.copy()  # (T, 2) rates
    dU[0] -= u_prev
    dU[1:] -= Ubar[:-1]
    g = np.zeros(self.n)
    xs = _xs
    g[xs] = wl * nx_ * e
    g[xs + 1] = wl * ny_ * e
    g[xs + 2] = 2.0 * cfg.w_yaw * w * ey
    g[xs + 3] = 2.0 * cfg.w_v * w * ev
    gu = 2.0 * _wu * Ubar + 2.0 * self._wdu * dU
    gu[:-1] -= 2.0 * self._wdu * dU[1:]
    g[self.off_u:self.off_sc] = gu.ravel()
    g[self.off_sc:self.off_sv] = cfg.rho_corridor
    g[self.off_sv:] = cfg.rho_speed
    J = float(w @ (cfg.w_lat * e * e + cfg.w_yaw * ey * ey + cfg.w_v * ev * ev)
              + ((Ubar * Ubar) @ _wu).sum() + ((dU * dU) @ self._wdu).sum())
    # ---- constraint matrix
    Ax = self._Ax0.copy()
    Ax[self._ai_dynA] = -A.ravel()
    Ax[self._ai_dynB] = -B.ravel()
    cth, sth = np.cos(Xs[:, 2]), np.sin(Xs[:, 2])
    Pb, Fb = self._Pb, self._Fb
    # d c / d yaw of body point b: (-sin b_x - cos b_y, cos b_x - sin b_y)
    dPx = -sth[:, None] * Pb[None, :, 0] - cth[:, None] * Pb[None, :, 1]
    dPy = cth[:, None] * Pb[None, :, 0] - sth[:, None] * Pb[None, :, 1]
    dFx = -sth[:, None] * Fb[None, :, 0] - cth[:, None] * Fb[None, :, 1]
    dFy = cth[:, None] * Fb[None, :, 0] - sth[:, None] * Fb[None, :, 1]
    pnx, pny = sd.pt_n[..., 0], sd.pt_n[..., 1]
    ftx, fty = sd.fr_t[..., 0], sd.fr_t[..., 1]
    nF = Fb.shape[0]
    G = np.empty((T, 2 * nP + nF, 3))  # rows: lower, upper (both Gp), front (Gf)
    G[:, :nP, 0], G[:, :nP, 1], G[:, :nP, 2] = pnx, pny, pnx * dPx + pny * dPy
    G[:, nP:2 * nP] = G[:, :nP]
    G[:, 2 * nP:, 0], G[:, 2 * nP:, 1], G[:, 2 * nP:, 2] = ftx, fty, ftx * dFx + fty * dFy
    Ax[self._ai_corr] = G.ravel()
    # ---- bounds minus the rows' values at z_bar
    l = self._l0.copy()
    u = self._u0.copy()
    l[self.row_init] = u[self.row_init] = x0 - Xbar[0]
    l[self.row_dyn] = u[self.row_dyn] = (F - Xs).ravel()
    ub = Ubar.ravel()
    lu, uu = self._umin, self._umax
    if trust is not None:
        tr = np.tile(np.asarray(trust, dtype=np.float64), T)
        lu = np.minimum(np.maximum(lu, ub - tr), uu)
        uu = np.maximum(np.minimum(uu, ub + tr), lu)
    l[self.row_inp] = lu - ub
    u[self.row_inp] = uu - ub
    rv = dU.ravel()  # row values: u_0 - 0 for the first row pair (its bound holds u_prev)
    rv0 = rv.copy()
    rv0[:NU] = ub[:NU] - u_prev  # row 0 is u_0 itself, bounded by u_prev +- rate
    lr, ur = self._lr, self._ur
    if rate_relax is not None:  # (stages, factor): wider rate limits for the first stages
        lr, ur = lr.copy(), ur.copy()
        m = NU * min(int(rate_relax[0]), T)
        lr[:m] *= rate_relax[1]
        ur[:m] *= rate_relax[1]
    l[self.row_rate] = lr - rv0
    u[self.row_rate] = ur - rv0
    vb = Xs[:, 3]
    l[self.row_cap] = -vb
    u[self.row_cap] = np.minimum(sd.v_cap, cfg.v_max) - vb
    hard = (np.arange(T) < hard_stages)[:, None]
    lo = np.where(hard, sd.pt_lo_hard, sd.pt_lo)
    hi = np.where(hard, sd.pt_hi_hard, sd.pt_hi)
    # lateral offsets and progress at z_bar
    cPx = Xs[:, 0, None] + cth[:, None] * Pb[None, :, 0] - sth[:, None] * Pb[None, :, 1]
    cPy = Xs[:, 1, None] + sth[:, None] * Pb[None, :, 0] + cth[:, None] * Pb[None, :, 1]
    g0 = pnx * cPx + pny * cPy - sd.pt_nr
    cFx = Xs[:, 0, None] + cth[:, None] * Fb[None, :, 0] - sth[:, None] * Fb[None, :, 1]
    cFy = Xs[:, 1, None] + sth[:, None] * Fb[None, :, 0] + cth[:, None] * Fb[None, :, 1]
    h0 = sd.fr_off + ftx * cFx + fty * cFy
    l[self.row_corr] = np.concatenate([lo - g0, _corr_inf_l], 1).ravel()
    u[self.row_corr] = np.concatenate([_corr_inf_u, hi - g0, sd.s_stop - self._stop_off[None] - h0], 1).ravel()
    if hard_stages > 0:
        u[self.row_slack.start:self.row_slack.start + min(hard_stages, T)] = 0.0
    return Px, g * cs, Ax, l, u, J



def test_qp_step_values_equal_the_numpy_values_step():
    """Every QP of the recorded replays (hard and soft rows, trust region or none, widened rates)
    assembled by the kernel and by the numpy code it replaced: the same data."""
    calls, stage_data = _recorded_stage_data_calls(200)
    cfg = MPCConfig()
    qp = OsqpMPC(cfg).qp
    rng = np.random.default_rng(5)
    worst, worst_J = 0.0, 0.0
    for i, (cor, X, cfg_i, vt, sg, stop, tight) in enumerate(calls):
        sd = stage_data(cor, X, cfg, vt, sg, stop, tight)
        U = np.stack([rng.uniform(-4, 4, cfg.horizon), rng.uniform(-0.5, 0.5, cfg.horizon)], 1)
        A, B, F = linearize_fast(X[:-1], U, cfg.dt, cfg.wheelbase_m)
        x0 = X[0] + rng.normal(0, 0.01, 4)
        u_prev = rng.uniform(-1, 1, 2)
        hard = i % 4
        trust = None if i % 3 == 0 else (cfg.trust_a, cfg.trust_delta)
        relax = (3, 4.0) if i % 5 == 0 else None
        got = qp.values_step(x0, u_prev, A, B, F, X, U, sd, hard, trust, relax)
        ref = _values_step_numpy(qp, x0, u_prev, A, B, F, X, U, sd, hard, trust, relax)
        for a, b in zip(got[:5], ref[:5]):
            assert a.shape == b.shape
            assert np.array_equal(np.isinf(a), np.isinf(b))
            fin = np.isfinite(b)
            worst = max(worst, float(np.abs(a[fin] - b[fin]).max()))
        worst_J = max(worst_J, abs(got[5] - ref[5]) / max(1.0, abs(ref[5])))
    assert worst < 1e-12
    assert worst_J < 1e-12  # the cost's sum runs in another order


# ---- the footprint check (kernels.footprint_depths behind mpc.footprint_violation) ----------------
def test_footprint_depths_equal_shapely_on_polygons_with_holes():
    """Rectangles all over star-shaped polygons with and without holes: the compiled check gives
    shapely's corner distances and vertex penetrations (1e-9 m), inside, across and outside."""
    import shapely

    from corridor_planner.mpc import corner_depth, footprint_violation

    rng = np.random.default_rng(11)
    n_out = n_in = 0
    for trial in range(40):
        ang = np.sort(rng.uniform(0, 2 * np.pi, 14))
        rad = rng.uniform(6, 14, 14)
        shell = np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1)
        holes = []
        if trial % 2:
            c = rng.uniform(-2, 2, 2)
            holes.append(c + rng.uniform(0.5, 1.5) * np.array([[1, 0], [0, 1], [-1, 0], [0, -1.0]]))
        poly = shapely.Polygon(shell, holes)
        if not poly.is_valid:
            continue
        X = np.stack([rng.uniform(-12, 12, 60), rng.uniform(-12, 12, 60), rng.uniform(-np.pi, np.pi, 60)], 1)
        got = footprint_violation(X, poly)
        ref = footprint_violation(X, poly, shapely_only=True)
        assert np.abs(got - ref).max() < 1e-9
        assert abs(corner_depth(X, poly) - float(kernels.footprint_depths(X, *_rings_of(poly), 5.0, 2.0, False).max())) < 1e-12
        n_out += int((ref > 0.01).sum())
        n_in += int((ref == 0).sum())
    assert n_out > 500 and n_in > 50


def _rings_of(poly):
    from corridor_planner.mpc import _rings

    return _rings(poly)


def test_footprint_depths_equal_shapely_on_recorded_plans():
    """The planner's own check on the recorded replays' corridors and plans (rescues, braking)."""
    from corridor_planner.mpc import footprint_violation

    calls, _ = _recorded_stage_data_calls(150)
    worst, n_pos = 0.0, 0
    for cor, X, *_ in calls:
        for dy in (0.0, 0.6, 1.2):  # the guess, and shifted out sideways
            Xs = X.copy()
            Xs[:, 1] += dy
            a = footprint_violation(Xs, cor.polygon)
            b = footprint_violation(Xs, cor.polygon, shapely_only=True)
            worst = max(worst, float(np.abs(a - b).max()))
            n_pos += int((b > 0.01).sum())
    assert worst < 1e-9 and n_pos > 100


# ---- the whole-line projection (kernels.project_global behind Corridor.project) -----------------
def _project_numpy(cor: Corridor, points: np.ndarray, s_guess: np.ndarray | None = None, window_m: float = 8.0):
    """The numpy Corridor.project the kernel replaced, kept as the reference."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    C = cor.centre
    nS = len(C)
    step = 4 if nS > 32 else 1
    coarse = np.arange(0, nS, step)
    Cc = C[coarse]
    d2 = (p[:, 0, None] - Cc[None, :, 0]) ** 2 + (p[:, 1, None] - Cc[None, :, 1]) ** 2
    if s_guess is not None:
        sg = np.asarray(s_guess, dtype=np.float64).reshape(-1)
        far = np.abs(cor.s[coarse][None, :] - sg[:, None]) > window_m
        d2w = np.where(far, np.inf, d2)
        ok = np.isfinite(d2w).any(1)
        d2 = np.where(ok[:, None], d2w, d2)
    ic = coarse[np.argmin(d2, axis=1)]
    if step > 1:
        cand = np.clip(ic[:, None] + np.arange(-step, step + 1)[None], 0, nS - 1)
        d2f = ((p[:, None, :] - C[cand]) ** 2).sum(-1)
        i = cand[np.arange(len(p)), np.argmin(d2f, axis=1)]
    else:
        i = ic
    best_s, best_e, best_d = np.empty(len(p)), np.empty(len(p)), np.full(len(p), np.inf)
    for j in (np.maximum(i - 1, 0), np.minimum(i, nS - 2)):
        a = C[j]
        d = C[j + 1] - a
        L2 = np.maximum((d * d).sum(1), 1e-12)
        r = p - a
        t = (r * d).sum(1) / L2
        t = np.clip(t, np.where(j == 0, -np.inf, 0.0), np.where(j == nS - 2, np.inf, 1.0))
        q = a + t[:, None] * d
        dd = ((p - q) ** 2).sum(1)
        seglen = np.sqrt(L2)
        e = (d[:, 0] * r[:, 1] - d[:, 1] * r[:, 0]) / seglen
        better = dd < best_d
        best_d = np.where(better, dd, best_d)
        best_s = np.where(better, cor.s[j] + t * seglen, best_s)
        best_e = np.where(better, e, best_e)
    return best_s, best_e


def test_project_global_equals_the_numpy_projection():
    calls, _ = _recorded_stage_data_calls(400)
    cors = list({id(c[0]): c[0] for c in calls}.values())
    from corridor_planner.corridor import build_corridor
    from shapely.geometry import box
    cors.append(build_corridor(box(-3.0, -2.0, 9.0, 2.0)))  # a short line: no coarse pass
    rng = np.random.default_rng(11)
    n_short = n_pts = 0
    for cor in cors:
        n_short += len(cor.centre) <= 32
        lo, hi = cor.centre.min(0) - 10.0, cor.centre.max(0) + 10.0
        pts = rng.uniform(lo, hi, (60, 2))
        near = cor.centre[rng.integers(0, len(cor.centre), 40)] + rng.normal(0, 1.5, (40, 2))
        pts = np.vstack([pts, near, cor.centre[:3], cor.centre[-3:]])
        n_pts += len(pts)
        for guess in (None, rng.uniform(cor.s[0] - 5, cor.s[-1] + 5, len(pts)), np.full(len(pts), 1e6)):
            s, e = cor.project(pts, guess, 6.0)
            s_ref, e_ref = _project_numpy(cor, pts, guess, 6.0)
            assert np.array_equal(s, s_ref) and np.array_equal(e, e_ref)
    assert len(cors) > 20 and n_short >= 1 and n_pts > 2000
