"""Towing crashed traffic (closed_loop.scenarios.TowCrashedTraffic): when cars go, which stay."""
import numpy as np
import pytest

from closed_loop.expert import rollout
from closed_loop.scenarios import SCENARIOS, TowCrashedTraffic, make_env, with_overrides

IDLE = np.zeros(2, dtype=np.float32)


def test_a_crashed_car_is_towed_after_the_scenarios_delay_and_the_ego_never():
    sc = with_overrides(SCENARIOS["intersection"], tow_crashed_after_s=1.0)
    env = make_env(sc, "go_straight", 5)
    assert isinstance(env, TowCrashedTraffic) and env.after_s == 1.0
    u = env.unwrapped
    others = [v for v in u.road.vehicles if v is not u.vehicle]
    assert len(others) >= 2
    victim, bystander = others[0], others[1]
    victim.crashed = True
    u.vehicle.crashed = True  # the ego stays even when it has crashed
    env.step(IDLE)  # first seen crashed at t = 0.1 s
    for _ in range(9):  # t = 1.0 s: 0.9 s after the crash, still there
        env.step(IDLE)
    assert victim in u.road.vehicles and env.towed == 0
    env.step(IDLE)  # t = 1.1 s: 1.0 s after
    assert victim not in u.road.vehicles
    assert u.vehicle in u.road.vehicles
    assert bystander in u.road.vehicles or bystander.crashed
    assert env.towed >= 1
    env.close()


def test_none_keeps_highway_envs_world_and_a_bad_delay_is_refused():
    env = make_env(with_overrides(SCENARIOS["intersection"], tow_crashed_after_s=None), "go_straight", 5)
    assert not isinstance(env, TowCrashedTraffic)
    env.close()
    with pytest.raises(ValueError, match="tow_crashed_after_s"):
        with_overrides(SCENARIOS["intersection"], tow_crashed_after_s=-1.0)
    with pytest.raises(ValueError, match="tow_crashed_after_s"):
        with_overrides(SCENARIOS["intersection"], tow_crashed_after_s=float("nan"))


def test_towing_unblocks_a_junction_two_traffic_cars_crashed_in():
    # seed 9903: two traffic cars crash in the junction at t = 7.2 s; kept, they block it for good
    kept = rollout(with_overrides(SCENARIOS["intersection"], tow_crashed_after_s=None), "turn_left", 9903)
    towed = rollout(SCENARIOS["intersection"], "turn_left", 9903)
    assert kept.timeout and not kept.crashed
    assert towed.success and not towed.crashed and towed.steps == 202
