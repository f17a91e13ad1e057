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
