"""OSQP (SQP on the linearised problem) and CasADi/ipopt (the nonlinear problem) agree."""
import numpy as np
import pytest

from corridor_planner.corridor import build_corridor
from corridor_planner.mpc import MPC, MPCConfig
from corridor_planner.synthetic import corridor_polygon, path_poses


@pytest.mark.parametrize("kind,v0", [("straight", 12.0), ("left_turn", 8.0)])
def test_osqp_and_casadi_agree(kind, v0):
    cor = build_corridor(corridor_polygon(path_poses(kind, 50.0), 1.5))
    # converged: SQP iterated to its fixed point, ipopt with geometry refreshes
    cfg = MPCConfig(eps_abs=1e-7, eps_rel=1e-7, max_iter=50000, sqp_iters_cold=12, casadi_outer_cold=6,
                    trust_a=0.0, polish=True)
    r_q = MPC(cfg, "osqp").solve(cor, v0, v0)
    r_c = MPC(cfg, "casadi").solve(cor, v0, v0)
    assert r_q.ok and r_c.ok, (r_q.status, r_c.status)
    assert np.abs(r_q.controls[0] - r_c.controls[0]).max() <= 1e-3
    assert np.abs(r_q.controls - r_c.controls).max() <= 1e-2
    assert np.abs(r_q.states[:, :2] - r_c.states[:, :2]).max() <= 0.02
    assert abs(r_q.objective - r_c.objective) <= 1e-3 * max(1.0, abs(r_c.objective))
    # default (real-time) settings stay close to the reference
    d_q = MPC(MPCConfig(), "osqp").solve(cor, v0, v0)
    d_c = MPC(MPCConfig(), "casadi").solve(cor, v0, v0)
    assert abs(d_q.controls[0, 1] - d_c.controls[0, 1]) <= 0.01
    assert abs(d_q.controls[0, 0] - d_c.controls[0, 0]) <= 0.3  # the acceleration is weakly determined
    assert d_q.max_violation_m <= 0.01 and d_c.max_violation_m <= 0.01


def test_casadi_backend_never_raises():
    cor = build_corridor(corridor_polygon(path_poses("straight", 5.0), 1.5))
    r = MPC(MPCConfig(), "casadi").solve(cor, 25.0, 25.0)  # far too short to stop: overrun
    assert r.states.shape == (MPCConfig().horizon + 1, 4)
    assert r.status in ("overrun", "ok_soft") or r.status.startswith("braking")
    with pytest.raises(ValueError, match="backend"):
        MPC(MPCConfig(), "gurobi")
