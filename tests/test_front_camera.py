import math

import cv2
import gymnasium as gym
import highway_env  # noqa: F401  (registers the environments)
import numpy as np
import pytest

from closed_loop.front_camera import ROAD, AppearanceConfig, FrontCamera, FrontCameraConfig, lane_polygons
from closed_loop.frames import vehicle_world_pose, world_to_sim
from perception.contour import rasterize_ego_polygons
from perception.geometry import box_corners, ego_to_world, world_to_ego
from perception.metrics import iou


def _env(env_id="highway-fast-v0", seed=0, **cfg):
    config = {"action": {"type": "ContinuousAction"}, "observation": {"type": "Kinematics"}}
    config.update(cfg)
    env = gym.make(env_id, config=config)
    env.reset(seed=seed)
    return env.unwrapped


def _place(vehicle, ego, x, y, yaw=0.0):
    """Put `vehicle` at ego-frame pose (x, y, yaw)."""
    pose = vehicle_world_pose(ego)
    p = ego_to_world(np.array([x, y]), pose)
    vehicle.position = world_to_sim(p)
    vehicle.heading = -(pose[2] + yaw)


def _one_other_vehicle():
    """A highway scene reduced to the ego and one other vehicle, with a plain camera."""
    env = _env(vehicles_count=1)
    ego, other = env.vehicle, [v for v in env.road.vehicles if v is not env.vehicle][0]
    env.road.vehicles = [ego, other]
    cam = FrontCamera()
    cam.reset(env.road, 0)
    return env, ego, other, cam


def test_vehicle_lands_where_the_camera_model_predicts():
    env, ego, other, cam = _one_other_vehicle()
    for x, y in [(15.0, 0.0), (12.0, 4.0), (9.0, -5.0), (3.0, 9.0)]:
        _place(other, ego, x, y)
        f = cam.render(env.road, ego)
        assert f.obstacle_mask.sum() > 20
        # every visible corner of the 3-D box, and the box's centre, fall in the obstacle mask's box
        fp = box_corners(np.array([[x, y, 0.0]]), 5.0, 2.0)[0]
        pts = np.concatenate([np.c_[fp, np.zeros(4)], np.c_[fp, np.full(4, 1.5)], [[x, y, 0.75]]])
        px, ok = cam.rig.project(pts)
        u0, v0, u1, v1 = f.boxes[0]
        assert ok[-1]
        c = np.rint(px[-1]).astype(int)
        assert f.obstacle_mask[c[1], c[0]], (x, y)
        inside = px[ok]
        assert (inside[:, 0] >= u0 - 1.5).all() and (inside[:, 0] <= u1 + 1.5).all()
        assert (inside[:, 1] >= v0 - 1.5).all() and (inside[:, 1] <= v1 + 1.5).all()
        assert np.allclose(f.footprints[0], fp, atol=1e-9)


def test_vehicle_behind_or_beside_the_camera_is_clipped():
    env, ego, other, cam = _one_other_vehicle()
    _place(other, ego, -12.0, 0.0)
    assert not cam.render(env.road, ego).obstacle_mask.any()
    _place(other, ego, 0.0, 3.5)  # straddles the camera's plane on the left: only the left camera sees it
    f = cam.render(env.road, ego)
    cols = np.nonzero(f.obstacle_mask.any(0))[0]
    assert len(cols) > 0 and cols.max() < 128


@pytest.mark.parametrize("env_id", ["highway-fast-v0", "intersection-v0"])
def test_road_mask_matches_projected_lane_polygons(env_id):
    env = _env(env_id)
    cam = FrontCamera()
    cam.reset(env.road, 0)
    f = cam.render(env.road, env.vehicle)
    pose = vehicle_world_pose(env.vehicle)
    polys = [world_to_ego(p, pose) for p, c in lane_polygons(env.road.network) if c == ROAD]
    ref = rasterize_ego_polygons(cam.rig, polys)
    near = np.zeros(cam.H * cam.W, bool)
    near[cam.ground_idx[cam.ground_dist < 80.0]] = True
    near = near.reshape(cam.H, cam.W)
    assert f.road_mask.any()
    a, b = f.road_mask & near, ref & near
    assert iou(a, b) > 0.95
    # every pixel where they disagree lies on the reference's boundary (one-pixel rasterisation tolerance)
    k = np.ones((3, 3), np.uint8)
    ring = (cv2.dilate(b.astype(np.uint8), k) > 0) & ~(cv2.erode(b.astype(np.uint8), k) > 0)
    assert ((a != b) & ~ring).sum() <= 0.002 * b.sum()


def test_appearance_is_seeded_and_off_by_default():
    env = _env()
    cam = FrontCamera(FrontCameraConfig(appearance=AppearanceConfig(randomize=True)))
    cam.reset(env.road, 5)
    a = cam.render(env.road, env.vehicle).image
    cam.reset(env.road, 5)
    b = cam.render(env.road, env.vehicle).image
    cam.reset(env.road, 6)
    c = cam.render(env.road, env.vehicle).image
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    plain = FrontCamera()
    plain.reset(env.road, 1)
    d = plain.render(env.road, env.vehicle).image
    plain.reset(env.road, 2)
    assert np.array_equal(d, plain.render(env.road, env.vehicle).image)
