"""Closed loop: a kinematic-bicycle simulation driven by the planner never leaves a known corridor."""
import math

import numpy as np
import pytest
import shapely

from corridor_planner import CorridorPlanner, MPCConfig, PlannerConfig
from corridor_planner.mpc import bicycle_f, footprint_corners
from corridor_planner.synthetic import corridor_polygon, path_poses
from perception.geometry import ego_to_world, world_to_ego


def _to_ego(poly_world, pose):
    return shapely.Polygon(world_to_ego(np.asarray(poly_world.exterior.coords), pose))


def _simulate(poly_world, command, v0, target, steps, view_m=60.0, substeps=10, dt=0.1, stop_x=None):
    """Plant: the same bicycle, Euler-integrated in substeps (highway-env style); the planner sees
    the corridor within view_m of the vehicle and re-plans every dt. stop_x: a caller's stop line
    at world x = stop_x (the front bumper's limit, on a straight road along +x)."""
    pl = CorridorPlanner(config=PlannerConfig(mpc=MPCConfig()))
    x = np.array([0.0, 0.0, 0.0, v0])  # world: starts at the origin heading +x
    worst, statuses, traj = 0.0, [], [x.copy()]
    prev_pose = None
    shapely.prepare(poly_world)
    for _ in range(steps):
        pose = x[:3].copy()
        view = _to_ego(poly_world, pose).intersection(shapely.box(-5.0, -view_m, view_m, view_m))
        motion = None
        if prev_pose is not None:
            d = world_to_ego(pose[None, :2], prev_pose)[0]
            motion = (float(d[0]), float(d[1]), float(pose[2] - prev_pose[2]))
        p = pl.plan_from_polygons([view], command, speed=x[3], target_speed=target, ego_motion=motion,
                                  elapsed_s=dt if prev_pose is not None else None,
                                  stop_line_m=None if stop_x is None else stop_x - x[0])
        statuses.append(p.status)
        u = p.first_control()
        prev_pose = pose
        for _ in range(substeps):
            x = x + dt / substeps * bicycle_f(x, u)
            x[3] = max(x[3], 0.0)
            c = footprint_corners(x[None])[0]
            out = ~shapely.contains_xy(poly_world, c[:, 0], c[:, 1])
            if out.any():
                worst = max(worst, float(shapely.distance(shapely.points(c[out]), poly_world).max()))
        traj.append(x.copy())
    return np.array(traj), worst, statuses


@pytest.mark.parametrize("kind,command,v0", [
    ("left_turn", "turn_left", 8.0),
    ("lane_change_left", "change_lane_left", 14.0),
    ("right_turn", "turn_right", 6.0),
])
def test_closed_loop_stays_in_the_corridor(kind, command, v0):
    poly = corridor_polygon(path_poses(kind, 120.0), 1.5)
    traj, worst, statuses = _simulate(poly, command, v0, v0, 50)
    assert worst <= 0.01, (worst, statuses)  # between plan stages the plant may graze it by mm
    assert all(not s.startswith("braking") and s != "fallback_brake" for s in statuses), statuses
    # it made progress along the manoeuvre
    yaw_end = traj[-1, 2]
    if kind == "left_turn":
        assert yaw_end > 1.3
    elif kind == "right_turn":
        assert yaw_end < -1.3
    else:
        assert traj[-1, 1] > 3.5 and abs(yaw_end) < 0.1


def test_short_corridor_stops_before_its_end():
    """The corridor's far end acts as a stop line: an obstacle 25 m ahead makes the car stop."""
    end = 25.0
    poly = corridor_polygon(path_poses("straight", end), 1.5)
    traj, worst, statuses = _simulate(poly, "follow_lane", 10.0, 10.0, 60)
    assert worst <= 0.01
    assert traj[-1, 3] < 0.3
    assert traj[:, 0].max() + 2.5 <= end + 1e-6
    assert traj[10, 3] < 9.0  # it slowed down early, not at the last moment


@pytest.mark.parametrize("v0,bumper_gap", [(0.7, 0.0), (0.7, -0.3), (3.0, 0.2), (8.0, 1.0)])
def test_a_stop_line_it_cannot_keep_stops_the_car_instead_of_creeping_on(v0, bumper_gap):
    """A stop line (here the caller's, `stop_line_m`) closer than the car can stop in: status
    "overrun", and the car stops as soon as it may. Before, the MPC moved the line out to the shortest
    stop + overrun_margin_m and tracked the cruise speed towards it, so every replan moved the line
    on: from 0.7 m/s at the line the car crept on for ever, accelerating (seen in closed loop, a car
    waiting at a junction creeping into the crossing traffic)."""
    poly = corridor_polygon(path_poses("straight", 120.0), 1.5)
    stop_x = 2.5 + bumper_gap  # front bumper limit (the car's centre starts at x = 0, length 5 m)
    traj, worst, statuses = _simulate(poly, "follow_lane", v0, 10.0, 60, stop_x=stop_x)
    assert statuses[0] == "overrun"
    assert traj[-1, 3] < 0.05  # it stands
    assert np.all(np.diff(traj[:, 3]) <= 1e-9)  # and never sped up
    # no further than a firm stop (>= 2 m/s^2 from v0 on, with the jerk limit's ramp) would go
    assert traj[-1, 0] <= v0 ** 2 / (2 * 2.0) + 0.1 * v0 + 0.05, traj[-1, 0]
