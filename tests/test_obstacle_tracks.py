"""Moving obstacles from successive obstacle masks, and the crossing-traffic stop line."""
import math

import numpy as np
import pytest
from shapely.geometry import box

from corridor_planner import CorridorPlanner
from corridor_planner.corridor import build_corridor
from corridor_planner.obstacle_tracks import (ObstacleTrackConfig, ObstacleTracker, Track, crossing_stop_lengths,
                                              detect_obstacles)
from corridor_planner.planner import PlannerConfig
from corridor_planner.synthetic import future_poses, vehicle_mask
from perception.camera import default_rig
from perception.labels import make_label


@pytest.fixture(scope="module")
def rig():
    return default_rig()


@pytest.mark.parametrize("x,y,yaw", [(10.0, 0.0, 0.0), (12.0, 6.0, -math.pi / 2), (8.0, -5.0, math.pi / 2),
                                     (20.0, 4.0, math.pi)])
def test_a_detection_lies_on_the_vehicles_near_side(rig, x, y, yaw):
    det = detect_obstacles(vehicle_mask(rig, x, y, yaw), rig)
    assert det.shape == (1, 2)
    # the near side's middle: at most half the box's diagonal from its centre, nearer the ego than it
    assert np.hypot(*(det[0] - (x, y))) < 2.8
    assert np.hypot(*det[0]) < np.hypot(x, y)


def test_detections_of_two_vehicles_and_of_none(rig):
    mask = vehicle_mask(rig, 10.0, 0.0) | vehicle_mask(rig, 15.0, 8.0, -math.pi / 2)
    det = detect_obstacles(mask, rig)
    assert len(det) == 2
    assert detect_obstacles(np.zeros((rig.height, rig.width), bool), rig).shape == (0, 2)
    with pytest.raises(ValueError, match="bool"):
        detect_obstacles(mask.astype(np.uint8), rig)
    with pytest.raises(ValueError, match="rig"):
        detect_obstacles(mask[:, :10], rig)


def test_tracker_recovers_the_ground_velocity_under_ego_motion():
    """A point crossing at (0, -6) m/s while the ego drives at 5 m/s: in the ego frame it also moves
    back at 5 m/s; with the odometry the tracker reports the ground velocity."""
    tr = ObstacleTracker()
    dt, ego_v = 0.1, 5.0
    world = np.array([15.0, 8.0])
    for k in range(6):
        ego_x = ego_v * dt * k
        tr.update((world - (ego_x, 0.0))[None], None if k == 0 else (ego_v * dt, 0.0, 0.0), dt)
        world = world + np.array([0.0, -6.0]) * dt
    (t,) = tr.tracks
    np.testing.assert_allclose(t.velocity, [0.0, -6.0], atol=1e-9)
    assert tr.moving() == [t]
    # a quarter turn of the ego turns the velocity with the frame
    tr.update((np.array([[0.0, 0.0]])), (0.0, 0.0, math.pi / 2), dt)  # no detection near: missed
    assert tr.tracks[0].missed == 1 and tr.moving() == []
    np.testing.assert_allclose(tr.tracks[0].velocity, [-6.0, 0.0], atol=1e-9)


def test_tracker_matches_nearest_first_and_drops_lost_tracks():
    cfg = ObstacleTrackConfig(max_missed=1)
    tr = ObstacleTracker(cfg)
    tr.update(np.array([[10.0, 0.0], [10.0, 5.0]]), None, 0.1)
    ids = [t.id for t in tr.tracks]
    tr.update(np.array([[10.0, 4.6], [10.0, 0.3]]), (0.0, 0.0, 0.0), 0.1)
    assert [t.id for t in tr.tracks] == ids
    np.testing.assert_allclose([t.position for t in tr.tracks], [[10.0, 0.3], [10.0, 4.6]])
    for _ in range(2):
        tr.update(np.zeros((0, 2)), (0.0, 0.0, 0.0), 0.1)
    assert tr.tracks == []
    # a detection beyond the gate starts a new track
    tr.update(np.array([[10.0, 0.0]]), (0.0, 0.0, 0.0), 0.1)
    tr.update(np.array([[10.0, 3.5]]), (0.0, 0.0, 0.0), 0.1)
    assert len(tr.tracks) == 2
    # unknown odometry forgets every track
    tr.update(np.zeros((0, 2)), None, 0.1)
    assert tr.tracks == []


def _track(p, v):
    return Track(0, [0.0], [np.asarray(p, float)], 0, np.asarray(v, float))


def test_crossing_stop_before_the_path_of_crossing_traffic_only():
    cor = build_corridor(box(-2.5, -2.0, 40.0, 2.0))
    assert cor.ok and cor.usable_length > 30.0
    cfg = ObstacleTrackConfig()
    # from the left at 6 m/s, 10 m ahead: its next 3 s cross the path at x = 10
    (stop,) = crossing_stop_lengths([cor], [_track((10.0, 8.0), (0.0, -6.0))], cfg)
    first = 10.0 - cfg.clearance_m  # the first centre-line point within the clearance
    assert first - cfg.margin_m - 0.3 <= stop <= first - cfg.margin_m + 0.3
    # driving away from the path, or too far out to reach it within the horizon
    assert crossing_stop_lengths([cor], [_track((10.0, 8.0), (0.0, 6.0))], cfg) == [None]
    assert crossing_stop_lengths([cor], [_track((10.0, 30.0), (0.0, -6.0))], cfg) == [None]
    # oncoming in the next lane (4 m over) passes beside the path
    assert crossing_stop_lengths([cor], [_track((25.0, 4.0), (-10.0, 0.0))], cfg) == [None]
    # beyond the usable length (the stop line of an obstacle already) it does not count
    from corridor_planner.modes import capped

    assert crossing_stop_lengths([capped(cor, 5.0)], [_track((10.0, 8.0), (0.0, -6.0))], cfg) == [None]
    assert crossing_stop_lengths([None, cor], [], cfg) == [None, None]


def _straight_contours(rig, k=6):
    lab = make_label(rig, future_poses("straight", speed=10.0, n=45), np.zeros((0, 4, 2)),
                     np.zeros((rig.height, rig.width), bool), 0.1)
    return np.stack([lab.contour] * k)


def test_planner_yields_to_a_car_crossing_at_a_junction(rig):
    """A car crosses from the left 15 m ahead at 7 m/s, seen by the mask frame after frame: with
    the tracks the planner stops before its path at a junction; without them, and on a road that
    is not a junction, it drives on (the car is not in the corridor yet)."""
    on = PlannerConfig().with_overrides({"obstacle_tracks.enabled": True})
    results = {}
    for name, cfg, context in (("tracks", on, "intersection"), ("off", PlannerConfig(), "intersection"),
                               ("highway", on, "multi_lane")):
        cp = CorridorPlanner(rig, cfg)
        for k in range(5):
            car_y = 9.0 - 0.7 * k
            p = cp.plan_from_contours(_straight_contours(rig), "go_straight", speed=6.0, ego_motion=(0.0, 0.0, 0.0),
                                      context=context, obstacle_mask=vehicle_mask(rig, 15.0, car_y, -math.pi / 2))
        results[name] = p
    t = results["tracks"]
    assert t.info["moving_obstacles"] == 1
    # its near side at x = 14: the first centre-line point within the clearance, less the margin
    assert t.info["crossing_stop_m"] == pytest.approx(14.0 - 2.3 - 2.0, abs=1.0)
    assert t.states[:, 0].max() + 2.5 <= t.info["crossing_stop_m"] + 0.5 and t.states[-1, 3] < 0.5
    for name in ("off", "highway"):
        assert results[name].info["crossing_stop_m"] is None
        assert results[name].states[-1, 3] > 5.0
    assert results["off"].info["moving_obstacles"] is None and results["highway"].info["moving_obstacles"] == 1
    assert "tracks" in t.timings and t.timings["tracks"] < 20.0
