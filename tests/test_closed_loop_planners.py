"""Planner robustness: a failing planner never ends an episode; the car brakes and the fallback counts."""
import numpy as np
import pytest

from closed_loop.planners import OraclePlanner, Planner
from closed_loop.run import EpisodeConfig, run_episode
from closed_loop.scenarios import SCENARIOS, make_env


class Raising(Planner):
    name = "raising"

    def __init__(self, every=1, **kw):
        super().__init__(**kw)
        self.every = every
        self.calls = 0

    def _act(self, env, frame):
        self.calls += 1
        if self.calls % self.every == 0:
            raise RuntimeError("boom")
        return np.array([0.2, 0.0]), {"status": "fine"}


def test_raising_planner_brakes_and_counts_fallbacks():
    p = Raising()
    rec = run_episode(EpisodeConfig("follow_lane", seed=0, planner="raising", traffic=0.0, max_steps=12,
                                    scenario="highway"), planner=p, trace=True)
    assert rec["steps"] == 12 and rec["outcome"] == "step_limit"
    assert rec["fallbacks"] == 12 and rec["fallback_reasons"] == {"exception:RuntimeError": 12}
    speeds = [s["speed"] for s in rec["trace"]]
    assert all(b < a for a, b in zip([25.0] + speeds, speeds))  # braking every step
    assert all(s["action"][0] < 0 for s in rec["trace"])
    assert all(s["fallback"].startswith("exception:RuntimeError: boom") for s in rec["trace"])


def test_intermittent_failures_are_counted_and_the_rest_is_applied():
    p = Raising(every=3)
    rec = run_episode(EpisodeConfig("follow_lane", seed=1, planner="raising", traffic=0.0, max_steps=9,
                                    scenario="highway"), planner=p, trace=True)
    assert rec["fallbacks"] == 3 and rec["statuses"]["fine"] == 6
    acts = np.array([s["action"] for s in rec["trace"]])
    assert np.allclose(acts[[0, 1, 3, 4, 6, 7], 0], 0.2)
    assert (acts[[2, 5, 8], 0] < 0).all()


def test_fallback_steers_along_the_last_valid_plan():
    """Braking in a curve keeps following the last plan's path (not straight on)."""
    env = make_env(SCENARIOS["curved_road"], "follow_lane", 5, traffic=0.0)
    p = OraclePlanner()
    p.reset(env, "follow_lane", 5, SCENARIOS["curved_road"])
    steer = []
    for k in range(60):
        a, info = p.act(env, None)
        assert not info["fallback"], info["fallback_reason"]
        steer.append(a[1])
        env.step(a)
    fb = p.fallback_action(env)
    assert fb[0] == pytest.approx(-0.8)  # 4 m/s^2 of the 5 m/s^2 range
    assert steer[-1] > 0.03  # in the curve (a right-hand bend for this seed)
    assert abs(fb[1] - steer[-1]) < 0.02
    env.close()


def test_deadline_and_forced_solver_failures_fall_back():
    rec = run_episode(EpisodeConfig("follow_lane", seed=0, planner="oracle", traffic=0.0, max_steps=4,
                                    scenario="highway", faults="deadline:0.001"))
    assert rec["fallbacks"] == 4 and rec["fallback_reasons"] == {"deadline": 4}
    rec = run_episode(EpisodeConfig("follow_lane", seed=0, planner="expert", traffic=0.0, max_steps=10,
                                    scenario="highway", faults="solver:1"))
    assert rec["fallbacks"] == 10 and rec["fallback_reasons"] == {"solver_failure": 10}
    rec = run_episode(EpisodeConfig("follow_lane", seed=0, planner="oracle", traffic=0.0, max_steps=5,
                                    scenario="highway"))
    assert rec["fallbacks"] == 0 and rec["statuses"].get("ok", 0) >= 4


def test_torch_kernels_option_reaches_the_policy():
    """--torch-kernels: contourdiff_options says fast_inference False and the planner's policy
    samples with torch's default kernels; without it the options do not name it."""
    from closed_loop.planners import ContourDiffPlanner
    from closed_loop.run import contourdiff_options
    from perception.policy import ContourDiffPolicy

    assert "fast_inference" not in contourdiff_options("contourdiff", None, None, False)
    opts = contourdiff_options("contourdiff", None, None, False, None, True)
    assert opts["fast_inference"] is False
    pol = ContourDiffPolicy.from_checkpoint()
    assert pol.sampling.fast_inference
    pl = ContourDiffPlanner(policy=pol, **opts)
    assert pl.policy.sampling.fast_inference is False and not pl.policy._net.fast_inference
