"""CorridorPlanner / Plan API: inputs validated, outputs shaped and consistent."""
import math
import subprocess
import sys

import numpy as np
import pytest
import shapely

from corridor_planner import CorridorPlanner, MPCConfig, Plan, PlannerConfig, plan
from corridor_planner.mpc import footprint_corners, to_highway_env_action
from corridor_planner.synthetic import corridor_polygon, future_poses, path_poses
from perception.camera import default_rig
from perception.labels import make_label


@pytest.fixture(scope="module")
def rig():
    return default_rig()


@pytest.fixture(scope="module")
def contours(rig):
    out = []
    for kind in ("straight", "left_turn", "right_turn", "lane_change_left", "straight", "left_turn"):
        lab = make_label(rig, future_poses(kind, speed=8.0, n=40), np.zeros((0, 4, 2)),
                         np.zeros((rig.height, rig.width), bool), 0.1)
        assert lab.valid
        out.append(lab.contour)
    return np.stack(out)


def _image(rig):
    return np.zeros((rig.height, rig.width, 3), np.uint8)


def test_plan_shapes_and_independent_footprint_check(rig, contours):
    pl = CorridorPlanner(rig, corridor_source=lambda image, command: contours)
    p = pl.plan(_image(rig), "turn_left", speed=8.0)
    assert isinstance(p, Plan)
    T = MPCConfig().horizon
    assert p.states.shape == (T + 1, 4) and p.controls.shape == (T, 2) and p.times.shape == (T + 1,)
    assert p.times[-1] == pytest.approx(T * MPCConfig().dt)
    assert p.corridor_image.shape == (50, 2) and p.corridor_ground.ndim == 2 and p.corridor_ground.shape[1] == 2
    assert len(p.candidates) == 6 and p.candidates[p.selected].manoeuvre == "turn_left"
    assert p.status in ("ok", "ok_soft") and p.selection == "selected"
    for k in ("backproject", "corridor", "classify", "select", "mpc", "sample", "total"):
        assert k in p.timings and p.timings[k] >= 0.0
    assert np.all(np.isfinite(p.states)) and p.states[0, 3] == pytest.approx(8.0)
    assert p.states[-1, 2] > 0.1  # turning left (ISO yaw > 0)
    # the returned footprint inside the returned polygon, checked with shapely alone
    poly = shapely.Polygon(p.corridor_ground)
    corners = footprint_corners(p.states).reshape(-1, 2)
    d = shapely.distance(shapely.points(corners), poly)
    assert d.max() <= 0.02


def test_plan_from_contours_and_command_ids(rig, contours):
    pl = CorridorPlanner(rig)
    p = pl.plan_from_contours(contours, 1, speed=8.0)  # turn_right by id
    assert p.command == "turn_right" and p.candidates[p.selected].manoeuvre == "turn_right"
    assert p.states[-1, 2] < -0.1
    p2 = pl.plan_from_contours(contours[0], "follow_lane", speed=-1.0)  # one contour; reverse speed -> 0
    assert p2.states[0, 3] == 0.0 and len(p2.candidates) == 1


def test_nan_candidates_are_rejected_not_raised(rig, contours):
    c = contours.copy()
    c[1] = np.nan
    p = CorridorPlanner(rig).plan_from_contours(c, "turn_left", speed=8.0)
    assert not p.candidates[1].ok and p.candidates[1].reason == "nan"
    p = CorridorPlanner(rig).plan_from_contours(np.full((3, 50, 2), np.nan), "turn_left", speed=8.0)
    assert p.status == "fallback_brake" and p.selected == -1
    assert np.all(np.diff(p.states[:, 3]) <= 1e-9) and np.isnan(p.corridor_image).all()


def test_bad_inputs_raise_clear_errors(rig, contours):
    pl = CorridorPlanner(rig, corridor_source=lambda image, command: contours)
    img = _image(rig)
    with pytest.raises(ValueError, match="shape"):
        pl.plan(np.zeros((96, 128, 3), np.uint8), "turn_left", speed=5.0)
    with pytest.raises(ValueError, match="uint8"):
        pl.plan(img.astype(np.float32), "turn_left", speed=5.0)
    bad = img.astype(np.float64)
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        pl.plan(bad, "turn_left", speed=5.0)
    with pytest.raises(ValueError, match="numpy array"):
        pl.plan(img.tolist(), "turn_left", speed=5.0)
    for cmd in ("fly", 6, -1, True, None, 2.5):
        with pytest.raises(ValueError, match="command"):
            pl.plan(img, cmd, speed=5.0)
    for v in (float("nan"), float("inf"), "fast", 1e3):
        with pytest.raises(ValueError, match="speed"):
            pl.plan(img, "turn_left", speed=v)
    with pytest.raises(ValueError, match="contours"):
        pl.plan_from_contours(np.zeros((2, 50, 3)), "turn_left", speed=5.0)
    with pytest.raises(ValueError, match="ego_motion"):
        pl.plan_from_contours(contours, "turn_left", speed=5.0, ego_motion=(0.0, float("nan"), 0.0))


def test_plan_without_a_checkpoint_says_so(rig, tmp_path, monkeypatch):
    import corridor_planner.planner as planner_mod
    import perception.policy as pp

    with pytest.raises(FileNotFoundError, match="no ContourDiff checkpoint"):
        CorridorPlanner(rig, checkpoint=tmp_path / "missing").plan(_image(rig), "follow_lane", speed=5.0)
    # the one-shot plan() uses the shipped checkpoint by default
    monkeypatch.setattr(pp, "DEFAULT_CHECKPOINT", tmp_path / "not_shipped")
    monkeypatch.setattr(planner_mod, "_DEFAULT", None)
    with pytest.raises(FileNotFoundError, match="not_shipped"):
        plan(_image(rig), "follow_lane", speed=5.0)


def test_highway_env_action_flips_the_steering():
    a = to_highway_env_action(2.5, 0.2)
    assert a[0] == pytest.approx(0.5) and a[1] == pytest.approx(-0.2 / (math.pi / 4))
    assert np.all(np.abs(to_highway_env_action(9.0, -2.0)) <= 1.0)


def test_state_carries_across_frames(rig, contours):
    pl = CorridorPlanner(rig)
    p1 = pl.plan_from_contours(contours, "turn_left", speed=8.0)
    p2 = pl.plan_from_contours(contours, "turn_left", speed=8.0)
    assert p2.info["sqp_iterations"] <= p1.info["sqp_iterations"]
    pl.reset()
    assert pl._last_plan is None


def test_polygons_entry_point():
    pl = CorridorPlanner()
    poly = corridor_polygon(path_poses("straight", 30.0), 1.5)
    p = pl.plan_from_polygons([poly, np.full((4, 2), np.nan)], "follow_lane", speed=10.0)
    assert p.selected == 0 and not p.candidates[1].ok and p.candidates[1].reason == "bad_polygon"


def test_corridor_planner_does_not_import_the_simulator():
    code = ("import sys, corridor_planner; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('highway_env', 'gymnasium', 'closed_loop')]; "
            "assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_random_contours_never_raise(rig):
    """Whatever a sampler returns (self-intersecting, above the horizon, tiny), planning goes on."""
    rng = np.random.default_rng(7)
    pl = CorridorPlanner(rig)
    for _ in range(15):
        c = rng.uniform(-1.0, 1.0, (4, 50, 2))
        c[1] = c[1] * 0.05 + [0.0, 0.9]  # tiny, near the bottom
        c[2, :, 1] = -0.9  # a line in the sky
        p = pl.plan_from_contours(c, int(rng.integers(0, 6)), speed=float(rng.uniform(0, 20)))
        assert p.states.shape[1] == 4 and np.all(np.isfinite(p.states))
        assert len(p.candidates) == 4


def test_braking_fallbacks_are_held_only_in_the_hold_brake_contexts(rig, contours):
    """PlannerConfig.hold_brake_contexts: at intersections the MPC keeps linearising a braking
    fallback's shift (rewarm_after_brake=False for that solve); elsewhere, and without a context,
    it uses the MPC's own setting (None)."""
    pl = CorridorPlanner(rig)
    seen = []
    solve = pl.mpc.solve

    def spy(*a, **k):
        seen.append(k.get("rewarm_after_brake"))
        return solve(*a, **k)

    pl.mpc.solve = spy
    for ctx in ("intersection", "multi_lane", None):
        pl.plan_from_contours(contours, "go_straight", speed=8.0, context=ctx)
    assert seen == [False, None, None]


def test_a_turn_command_is_one_turn(rig, contours):
    """turn_* is carried out once the ego has yawed turn_done_deg towards its side (odometry);
    then the planner samples and plans for go_straight until the command changes, so that a
    finished left turn is not followed by a second one (seed 9952 drove off the road that way)."""
    asked = []
    pl = CorridorPlanner(rig, corridor_source=lambda image, command: (asked.append(command), contours)[1])
    assert pl.cfg.turn_done_deg == 80.0
    step = (1.0, 0.0, math.radians(15.0))  # 1 m ahead and 15 degrees left per call
    planned, yaw = [], []
    for _ in range(8):
        p = pl.plan(_image(rig), "turn_left", speed=5.0, ego_motion=step, context="intersection")
        planned.append(p.info["command_planned"])
        yaw.append(p.info["turn_yaw_deg"])
        assert p.command == "turn_left" and p.info["lane_change_lateral_m"] is None
    # counted until the turn is done (90 degrees at the seventh call), then held
    assert yaw == pytest.approx([0.0, 15.0, 30.0, 45.0, 60.0, 75.0, 90.0, 90.0])
    assert planned == ["turn_left"] * 6 + ["go_straight"] * 2
    assert asked == planned  # the model is asked for go_straight too
    # a right turn does not count yaw to the left; it counts its own side
    pl2 = CorridorPlanner(rig, corridor_source=lambda image, command: contours)
    for _ in range(8):
        p = pl2.plan(_image(rig), "turn_right", speed=5.0, ego_motion=step)
    assert p.info["command_planned"] == "turn_right" and p.info["turn_yaw_deg"] == pytest.approx(105.0)
    right = (1.0, 0.0, math.radians(-41.0))
    pl2.plan(_image(rig), "go_straight", speed=5.0, ego_motion=right)  # a new command starts afresh
    assert pl2.plan(_image(rig), "turn_right", speed=5.0, ego_motion=right).info["turn_yaw_deg"] == 0.0
    p = pl2.plan(_image(rig), "turn_right", speed=5.0, ego_motion=right)
    assert p.info["command_planned"] == "turn_right"  # -41 degrees
    p = pl2.plan(_image(rig), "turn_right", speed=5.0, ego_motion=right)
    assert p.info["command_planned"] == "go_straight" and p.info["turn_yaw_deg"] == pytest.approx(-82.0)
    # reset() starts afresh; off: the command holds
    pl2.reset()
    assert pl2.plan(_image(rig), "turn_right", speed=5.0).info["command_planned"] == "turn_right"
    from dataclasses import replace

    from corridor_planner import PlannerConfig

    pl3 = CorridorPlanner(rig, replace(PlannerConfig(), turn_done_deg=None),
                          corridor_source=lambda image, command: contours)
    for _ in range(8):
        p = pl3.plan(_image(rig), "turn_left", speed=5.0, ego_motion=step)
    assert p.info["command_planned"] == "turn_left" and p.info["turn_yaw_deg"] is None


def test_a_lane_change_command_is_one_lane_change(rig, contours):
    """change_lane_* is carried out once the ego has moved lane_change_done_m towards its side
    (odometry); then the planner samples and selects for follow_lane until the command changes."""
    asked = []
    pl = CorridorPlanner(rig, corridor_source=lambda image, command: (asked.append(command), contours)[1])
    lim = pl.cfg.lane_change_done_m
    assert lim == 3.5
    step = (2.0, 0.6, 0.0)  # 2 m ahead, 0.6 m left per call, heading unchanged
    planned, lateral = [], []
    for _ in range(10):
        p = pl.plan(_image(rig), "change_lane_left", speed=8.0, ego_motion=step)
        planned.append(p.info["command_planned"])
        lateral.append(p.info["lane_change_lateral_m"])
        assert p.command == "change_lane_left"  # the command asked stays on the plan
    # the first call starts the lane change at 0; six calls later the ego is 3.6 m across
    assert lateral[:7] == pytest.approx([0.0, 0.6, 1.2, 1.8, 2.4, 3.0, 3.6])
    assert planned == ["change_lane_left"] * 6 + ["follow_lane"] * 4
    assert asked == planned  # the model (here the corridor source) is asked for the planned command
    # moving back (or on) does not undo it; a new command starts afresh
    p = pl.plan(_image(rig), "change_lane_left", speed=8.0, ego_motion=(2.0, -3.0, 0.0))
    assert p.info["command_planned"] == "follow_lane"
    pl.plan(_image(rig), "follow_lane", speed=8.0, ego_motion=step)
    p = pl.plan(_image(rig), "change_lane_left", speed=8.0, ego_motion=step)
    assert p.info["command_planned"] == "change_lane_left" and p.info["lane_change_lateral_m"] == 0.0
    # the lateral offset is measured across the frame the lane change began in: a yawed ego that
    # drives straight ahead in its own frame moves sideways in that frame
    pl2 = CorridorPlanner(rig, corridor_source=lambda image, command: contours)
    pl2.plan(_image(rig), "change_lane_right", speed=8.0)
    pl2.plan(_image(rig), "change_lane_right", speed=8.0, ego_motion=(0.0, 0.0, -math.pi / 2))
    p = pl2.plan(_image(rig), "change_lane_right", speed=8.0, ego_motion=(4.0, 0.0, 0.0))
    assert p.info["lane_change_lateral_m"] == pytest.approx(-4.0) and p.info["command_planned"] == "follow_lane"
    # off: the command holds
    from dataclasses import replace

    from corridor_planner import PlannerConfig

    pl3 = CorridorPlanner(rig, replace(PlannerConfig(), lane_change_done_m=None),
                          corridor_source=lambda image, command: contours)
    for _ in range(8):
        p = pl3.plan(_image(rig), "change_lane_left", speed=8.0, ego_motion=step)
    assert p.info["command_planned"] == "change_lane_left" and p.info["lane_change_lateral_m"] is None


def test_a_standing_warm_start_is_relinearised_on_the_centre_line_only_when_it_may_go():
    """MPCConfig.rewarm_when_standing: a warm start that stands (the last plan stopped) on a corridor
    that lets the car go is replaced by the centre-line guess; while the stop line still holds the
    car (overrun: it brakes as hard as it may along the plan's path) it stands either way."""
    box = np.array([[-3.0, -1.75], [40.0, -1.75], [40.0, 1.75], [-3.0, 1.75]])
    kw = dict(speed=0.0, target_speed=8.0, ego_motion=(0.0, 0.0, 0.0), elapsed_s=0.1)
    seen = {}
    for on in (False, True):
        cp = CorridorPlanner(config=PlannerConfig().with_overrides([f"mpc.rewarm_when_standing={str(on).lower()}"]))
        p = cp.plan_from_polygons([box], "follow_lane", stop_line_m=0.3, **kw)
        assert p.info["guess"] == "cold" and float(p.states[:, 3].max()) < 0.05  # it stands
        held = cp.plan_from_polygons([box], "follow_lane", stop_line_m=0.3, **kw)
        assert held.status == "overrun" and float(held.states[:, 3].max()) < 0.05
        assert held.info["guess"] == ("centre_line_standing" if on else "warm")
        go = cp.plan_from_polygons([box], "follow_lane", **kw)
        seen[on] = go.info["guess"]
        assert go.info["solver_status"] == "solved" and go.status == "ok"
        assert float(go.states[:, 3].max()) > 7.0 and float(go.controls[0, 0]) > 2.0  # it drives off
    assert seen == {False: "warm", True: "centre_line_standing"}
    assert MPCConfig().rewarm_when_standing is False  # measured neutral on seeds 9000-9019 (docs/experiments/closed_loop.md)


def test_approach_speed_caps_cap_the_target_at_a_junction_only():
    box = np.array([[-3.0, -1.75], [40.0, -1.75], [40.0, 1.75], [-3.0, 1.75]])
    cfg = PlannerConfig().with_overrides(['approach_speed_caps=[["go_straight", 4]]'])
    assert cfg.approach_speed_caps == (("go_straight", 4.0),)
    assert PlannerConfig().approach_speed_caps == (("turn_right", 4.0),)  # measured (docs/experiments/closed_loop.md, session 21)
    kw = dict(speed=6.0, target_speed=9.0, ego_motion=(0.0, 0.0, 0.0), elapsed_s=0.1)
    p = CorridorPlanner(config=cfg).plan_from_polygons([box], "go_straight", context="intersection", **kw)
    assert p.info["target_speed"] == 4.0 and float(p.states[-1, 3]) < 4.3  # it slows towards the cap
    for command, context in (("go_straight", "multi_lane"), ("go_straight", None), ("turn_left", "intersection")):
        p = CorridorPlanner(config=cfg).plan_from_polygons([box], command, context=context, **kw)
        assert p.info["target_speed"] == 9.0
    for bad, match in (('[["reverse", 4]]', "unknown command"), ('[["go_straight", 0]]', "speed > 0"),
                       ('[["go_straight", 4], ["go_straight", 5]]', "named twice"), ('[4]', "pairs")):
        with pytest.raises(ValueError, match=match):
            PlannerConfig().with_overrides([f"approach_speed_caps={bad}"])
