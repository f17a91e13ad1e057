"""Scenarios (closed_loop.scenarios) and the rule-based expert (closed_loop.expert)."""
from __future__ import annotations

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from closed_loop.expert import Expert, rollout
from closed_loop.frames import vehicle_world_pose
from closed_loop.scenarios import (IDM_DEFAULTS, INTERSECTION_DESTINATIONS, SCENARIOS, EpisodeMonitor,
                                   command_completed, make_env, scenario_for_command)
from perception.commands import COMMANDS
from perception.geometry import world_to_ego, wrap_angle


def _positions(env) -> np.ndarray:
    return np.array([v.position for v in env.unwrapped.road.vehicles])


def _ego_states(env, actions) -> np.ndarray:
    ego = env.unwrapped.vehicle
    out = [[*ego.position, ego.heading, ego.speed]]
    for a in actions:
        env.step(a)
        out.append([*ego.position, ego.heading, ego.speed])
    return np.array(out)


def test_every_command_has_a_scenario():
    for command in COMMANDS:
        sc = scenario_for_command(command)
        assert command in sc.commands and sc.supports(command)
        assert sc.policy_frequency == 10 and sc.simulation_frequency % sc.policy_frequency == 0
    for command in ("turn_left", "turn_right", "go_straight"):
        assert scenario_for_command(command).scenario_class == "intersection"
    for command in ("change_lane_left", "change_lane_right"):
        assert scenario_for_command(command, 5).scenario_class == "multi_lane"
    # follow_lane comes from both road types, chosen by seed
    assert {scenario_for_command("follow_lane", s).scenario_class for s in range(4)} == {"multi_lane", "curved_road"}
    assert set(INTERSECTION_DESTINATIONS.values()) == {"o1", "o2", "o3"}


def test_unknown_command_raises_naming_it():
    with pytest.raises(ValueError, match="fly_up"):
        scenario_for_command("fly_up")
    with pytest.raises(ValueError, match="17"):
        scenario_for_command(17)
    with pytest.raises(ValueError, match="turn_left"):
        make_env("highway", "turn_left", 0)  # the highway scenario has no intersection
    with pytest.raises(ValueError, match="nowhere"):
        make_env("nowhere", "follow_lane", 0)


@pytest.mark.parametrize("name,command", [("intersection", "turn_left"), ("highway", "change_lane_right"),
                                          ("curved_road", "follow_lane")])
def test_make_env_is_deterministic(name, command):
    a, b, c = make_env(name, command, 11), make_env(name, command, 11), make_env(name, command, 12)
    pa, pb = _positions(a), _positions(b)
    assert pa.shape == pb.shape and np.array_equal(pa, pb)
    assert not (pa.shape == _positions(c).shape and np.array_equal(pa, _positions(c)))
    ego = a.unwrapped.vehicle
    assert type(ego).__name__ == "Vehicle"  # the env's own plain continuous-action ego
    assert a.unwrapped.config["action"]["type"] == "ContinuousAction"
    assert a.unwrapped.config["action"]["dynamical"] is False
    sc = SCENARIOS[name]
    if sc.scenario_class == "multi_lane":
        lane = ego.lane_index[2]
        assert 0 <= lane + 1 < sc.config["lanes_count"]  # a change to the right is possible


def _stepped(name: str, seed: int, action: np.ndarray, n: int):
    env = make_env(name, "follow_lane", seed)
    for _ in range(n):
        env.step(action)
    return env


def test_idm_class_attribute_leak_is_guarded():
    """intersection-v0 rewrites the IDM class attributes of its traffic on every reset; a world
    made afterwards must not change (its traffic would drive differently: 5 m apart in 2 s)."""
    action = np.array([0.1, 0.0])
    before = _positions(_stepped("highway", 3, action, 20))
    make_env("intersection", "go_straight", 3)
    assert IDMVehicle.DISTANCE_WANTED == IDM_DEFAULTS["DISTANCE_WANTED"]
    assert IDMVehicle.COMFORT_ACC_MAX == IDM_DEFAULTS["COMFORT_ACC_MAX"]
    assert IDMVehicle.COMFORT_ACC_MIN == IDM_DEFAULTS["COMFORT_ACC_MIN"]
    after = _positions(_stepped("highway", 3, action, 20))
    assert np.array_equal(before, after)


def test_frames_lane_change_left_ends_left_and_left_turn_yaws_left():
    r = rollout("highway", "change_lane_left", 4)
    assert r.success and not r.crashed
    start = _world_pose(r.states[0])
    y_end = world_to_ego(_world_pose(r.states[-1])[None, :2], start)[0, 1]
    assert y_end > 3.0  # one lane (4 m) to the LEFT: +y in the ISO ego frame

    r = rollout("highway", "change_lane_right", 4)
    assert r.success and not r.crashed
    y_end = world_to_ego(_world_pose(r.states[-1])[None, :2], _world_pose(r.states[0]))[0, 1]
    assert y_end < -3.0

    r = rollout("intersection", "turn_left", 2, traffic=0.0)
    assert r.success and not r.crashed
    yaw = float(wrap_angle(_world_pose(r.states[-1])[2] - _world_pose(r.states[0])[2]))
    assert yaw > np.radians(70)  # counter-clockwise in the ISO frame


def _world_pose(state: np.ndarray) -> np.ndarray:
    class _V:  # the minimal vehicle view vehicle_world_pose needs
        position, heading = np.asarray(state[:2]), float(state[2])
    return vehicle_world_pose(_V)


@pytest.mark.parametrize("name,command,seed", [("intersection", "turn_left", 6), ("highway", "change_lane_left", 1)])
def test_replay_reproduces_the_expert_trajectory(name, command, seed):
    r = rollout(name, command, seed, max_steps=60)
    assert np.all(np.abs(r.actions) <= 1.0)
    assert np.allclose(r.actions[:, 0] * 5.0, r.actions_physical[:, 0], atol=1e-12)
    assert np.allclose(r.actions[:, 1] * np.pi / 4, r.actions_physical[:, 1], atol=1e-12)
    replay = _ego_states(make_env(name, command, seed), r.actions)
    assert replay.shape == r.states.shape
    assert np.max(np.abs(replay[:, :2] - r.states[:, :2])) < 1e-9


@pytest.mark.parametrize("command", ["turn_left", "turn_right", "go_straight"])
def test_intersection_episode_completes_without_collision(command):
    sc = SCENARIOS["intersection"]
    env = make_env(sc, command, 1)
    expert = Expert(env, command, sc)
    mon = EpisodeMonitor.start(env, sc, command)
    for _ in range(sc.max_steps):
        env.step(expert.act())
        mon.update(env)
        if mon.status(env).done:
            break
    status = mon.status(env)
    assert not status.crashed and status.success, (status, mon.steps)
    assert command_completed(env, command, mon)
    assert env.unwrapped.vehicle.lane_index[1] == INTERSECTION_DESTINATIONS[command]


def test_lane_change_delay_keeps_the_lane_first_then_changes():
    """ExpertConfig.lane_change_delay_s: the ego keeps its lane (no lateral motion, no yaw) for the
    delay, then completes the same lane change; collect draws the delay per episode from its seed."""
    from closed_loop.collect import CollectConfig, lane_change_delay
    from closed_loop.expert import ExpertConfig

    base = rollout("highway", "change_lane_left", 4)
    late = rollout("highway", "change_lane_left", 4, config=ExpertConfig(lane_change_delay_s=1.0))
    start = _world_pose(late.states[0])
    ego = world_to_ego(np.array([_world_pose(s)[:2] for s in late.states]), start)
    n = 10  # 1.0 s at the 10 Hz policy rate
    assert np.abs(ego[:n + 1, 1]).max() < 0.05  # still in its lane (m)
    assert late.success and not late.crashed and ego[-1, 1] > 3.0
    assert late.steps >= base.steps + n - 1
    cfg = CollectConfig()
    d = [lane_change_delay(cfg, s, "change_lane_right") for s in range(200)]
    assert d == [lane_change_delay(cfg, s, "change_lane_right") for s in range(200)]  # deterministic
    assert min(d) >= cfg.lane_change_delay_s[0] and max(d) <= cfg.lane_change_delay_s[1]
    assert np.std(d) > 0.3 and lane_change_delay(cfg, 3, "turn_left") == 0.0


def _max_lane_offset_in_turn(command: str, seed: int, feedforward: bool) -> float:
    """Largest |lateral offset| (m) of the expert's centre from the lane its steering follows,
    over the steps on the junction's turn lane (from an inner ring node to another), no traffic."""
    from closed_loop.expert import ExpertConfig

    sc = SCENARIOS["intersection"]
    env = make_env(sc, command, seed, traffic=0.0)
    expert = Expert(env, command, sc, config=ExpertConfig(curvature_feedforward=feedforward))
    mon = EpisodeMonitor.start(env, sc, command)
    worst = 0.0
    for _ in range(sc.max_steps):
        env.step(expert.act())
        mon.update(env)
        lane_index = expert._steer_lane
        if lane_index is not None and lane_index[0].startswith("ir") and lane_index[1].startswith("il"):
            lane = env.unwrapped.road.network.get_lane(lane_index)
            worst = max(worst, abs(float(lane.local_coordinates(env.unwrapped.vehicle.position)[1])))
        if mon.status(env).done:
            break
    assert mon.status(env).success
    return worst


@pytest.mark.parametrize("command", ["turn_right", "turn_left"])
def test_the_expert_keeps_the_lane_centre_through_the_turns(command):
    # highway-env's steering_control has no curvature feedforward: its bicycle's body must point
    # asin(L/2 kappa) outside the travel direction, so it settles inside the curve (~0.7 m on the
    # 9 m right turn at 6 m/s); labels made from it cut the corner, and so did the model
    old = _max_lane_offset_in_turn(command, 1, feedforward=False)
    new = _max_lane_offset_in_turn(command, 1, feedforward=True)
    assert old > 0.45, old
    assert new < 0.3, new


def test_stop_at_line_and_line_hold_stand_at_a_free_junction_then_go():
    """ExpertConfig.stop_at_line / line_hold_s (yield-head data): with no traffic the gap check says
    go throughout, yet the expert stops its front bumper at the line, stands there for line_hold_s,
    then completes the turn. Without them it never stands."""
    from closed_loop.collect import CollectConfig, FrameDecisions, line_wait
    from closed_loop.expert import ExpertConfig

    def drive(cfg):
        sc = scenario_for_command("go_straight")
        env = make_env(sc, "go_straight", 3, traffic=0.0)
        ex = Expert(env, "go_straight", sc, cfg)
        dec = FrameDecisions.start(env, "go_straight", sc)
        mon = EpisodeMonitor.start(env, sc, "go_straight")
        speeds = []
        for _ in range(250):
            a = ex.act()
            dec.record(env, ex)
            speeds.append(env.unwrapped.vehicle.speed)
            env.step(a)
            if mon.status(env).done:
                break
        return np.array(speeds), np.array([r[2] for r in dec.rows]), mon.status(env), ex

    v0, y0, st0, _ = drive(ExpertConfig())
    v1, y1, st1, ex = drive(ExpertConfig(stop_at_line=True, line_hold_s=2.0))
    assert st0.success and st1.success and ex.stood_at_line
    assert (v0 < 0.5).sum() == 0
    standing = v1 < 0.5
    # it stands 2 s (20 policy steps at 10 Hz), give or take the steps of braking to a halt
    assert 20 <= standing.sum() <= 30
    assert np.isnan(y1).all() and np.isnan(y0).all()  # the gap check never says wait
    # drawn per episode from the seed, only for junction commands
    cfg = CollectConfig(stop_at_line_fraction=0.5, line_hold_s=(0.0, 3.0))
    draws = [line_wait(cfg, s, "turn_left") for s in range(400)]
    assert 0.4 < np.mean([d[0] for d in draws]) < 0.6
    assert 0.0 <= min(d[1] for d in draws) and max(d[1] for d in draws) <= 3.0
    assert line_wait(cfg, 7, "follow_lane") == (False, 0.0) and line_wait(cfg, 7, "turn_left") == draws[7]
    with pytest.raises(ValueError, match="stop_at_line_fraction"):
        CollectConfig(stop_at_line_fraction=1.5)
    with pytest.raises(ValueError, match="line_hold_s"):
        CollectConfig(line_hold_s=(2.0, 1.0))
