"""Planar rigid transforms between a world frame and the ego frame (ISO 8855).

World frame: right-handed, x/y on the ground in metres, yaw counter-clockwise positive (radians).
Ego frame at a pose (x, y, yaw): origin at the vehicle centre on the ground, x forward, y left.
"""
from __future__ import annotations

import numpy as np


def rot2(yaw: float | np.ndarray) -> np.ndarray:
    """2-D rotation matrix R(yaw), (2, 2) (or (..., 2, 2) for an array of angles)."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def world_to_ego(points_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """points_world: (..., 2) m in the world frame; pose: (3,) x, y m, yaw rad -> (..., 2) m, ego frame."""
    pose = np.asarray(pose, dtype=np.float64)
    d = np.asarray(points_world, dtype=np.float64) - pose[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def ego_to_world(points_ego: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """points_ego: (..., 2) m, ego frame at pose (3,) -> (..., 2) m, world frame."""
    pose = np.asarray(pose, dtype=np.float64)
    p = np.asarray(points_ego, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    return np.stack([c * p[..., 0] - s * p[..., 1] + pose[0], s * p[..., 0] + c * p[..., 1] + pose[1]], -1)


def relative_poses(poses_world: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """poses_world: (K, 3) world poses -> (K, 3) the same poses in the ego frame at `pose` (x, y m, yaw rad).

    This is the paper's c_k = (x_{t+k} - x_t, y_{t+k} - y_t) rotated into the frame at t and
    alpha_k = theta_{t+k} - theta_t (wrapped).
    """
    poses_world = np.asarray(poses_world, dtype=np.float64).reshape(-1, 3)
    xy = world_to_ego(poses_world[:, :2], pose)
    yaw = wrap_angle(poses_world[:, 2] - pose[2])
    return np.concatenate([xy, yaw[:, None]], 1)


def box_corners(poses: np.ndarray, length: float | np.ndarray, width: float | np.ndarray) -> np.ndarray:
    """Corners of oriented rectangles centred at poses (K, 3) -> (K, 4, 2), same frame as the poses;
    length / width (m): one for all, or (K,) one per box.

    Corner order: rear-right, front-right, front-left, rear-left (counter-clockwise in a
    y-left frame). This is the paper's P_{t}^{t+k} = R(alpha_k) P_{t+k} + c_k.
    """
    poses = np.asarray(poses, dtype=np.float64).reshape(-1, 3)
    hl = 0.5 * np.asarray(length, dtype=np.float64).reshape(-1, 1)
    hw = 0.5 * np.asarray(width, dtype=np.float64).reshape(-1, 1)
    lx = hl * np.array([-1.0, 1.0, 1.0, -1.0])  # (1 or K, 4) corner offsets along the box
    ly = hw * np.array([-1.0, -1.0, 1.0, 1.0])
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    return np.stack([(c * lx - s * ly) + poses[:, 0:1], (s * lx + c * ly) + poses[:, 1:2]], -1)
