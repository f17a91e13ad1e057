import math

import numpy as np
import pytest

from perception.camera import default_rig
from perception.contour import (canonical_contour, contour_to_mask, rasterize_ego_polygons, to_normalized,
                                to_pixels)
from perception.geometry import box_corners
from perception.labels import LabelConfig, make_label, occlusion_shadow
from perception.metrics import iou


def test_normalized_round_trip_and_convention():
    px = np.array([[0.0, 0.0], [383.0, 95.0], [191.5, 47.5]])
    n = to_normalized(px, 96, 384)
    assert np.allclose(n[2], 0.0)
    assert np.allclose(n[0], [-1 + 1 / 384, -1 + 1 / 96])
    assert np.allclose(to_pixels(n, 96, 384), px)


def _blob(h=96, w=384):
    m = np.zeros((h, w), np.uint8)
    import cv2
    cv2.fillPoly(m, [np.array([[150, 95], [240, 95], [205, 40], [185, 40]], np.int32)], 1)
    return m.astype(bool)


def test_canonical_contour_properties():
    m = _blob()
    r = canonical_contour(m)
    assert r.valid and r.contour.shape == (50, 2) and r.contour.dtype == np.float32
    px = to_pixels(r.contour, 96, 384)
    # starts at the point nearest the bottom centre, no repeated closing point, positive orientation
    assert np.linalg.norm(px[0] - [191.5, 95.0]) < 2.0
    assert np.linalg.norm(px[0] - px[-1]) > 1.0
    x, y = px[:, 0], px[:, 1]
    assert (x * np.roll(y, -1) - np.roll(x, -1) * y).sum() > 0
    # equally spaced by arc length
    seg = np.linalg.norm(np.diff(np.vstack([px, px[:1]]), axis=0), axis=1)
    assert seg.std() / seg.mean() < 0.1
    # mask -> contour -> mask
    assert iou(contour_to_mask(r.contour, 96, 384), m) > 0.95


def test_invalid_masks_have_reasons():
    assert canonical_contour(np.zeros((96, 384), bool)).reason == "empty_mask"
    tiny = np.zeros((96, 384), bool)
    tiny[50:52, 50:52] = True
    r = canonical_contour(tiny)
    assert not r.valid and r.reason == "too_small" and r.contour is None


def _straight_future(speed=10.0, dt=0.1, n=40, yaw_rate=0.0):
    poses, x, y, yaw = [], 0.0, 0.0, 0.0
    for _ in range(n):
        x += speed * dt * math.cos(yaw)
        y += speed * dt * math.sin(yaw)
        yaw += yaw_rate * dt
        poses.append([x, y, yaw])
    return np.array(poses)


def _box_faces(fp, h=1.5):
    bottom = np.concatenate([fp, np.zeros((4, 1))], 1)
    top = np.concatenate([fp, np.full((4, 1), h)], 1)
    faces = [np.stack([bottom[i], bottom[(i + 1) % 4], top[(i + 1) % 4], top[i]]) for i in range(4)] + [top]
    return faces


def test_label_free_road_covers_the_projected_path():
    rig = default_rig()
    fut = _straight_future()
    lab = make_label(rig, fut, np.zeros((0, 4, 2)), np.zeros((96, 384), bool), 0.1)
    assert lab.valid and lab.reason == "ok" and lab.cut_at == -1
    ref = rasterize_ego_polygons(rig, list(box_corners(fut, 5.0, 2.0)))
    assert iou(lab.mask, ref) > 0.9


def test_label_cut_at_vehicle_ahead_and_off_every_obstacle_pixel():
    rig = default_rig()
    fut = _straight_future()
    ahead = box_corners(np.array([[20.0, 0.0, 0.0]]), 5.0, 2.0)  # in the path
    beside = box_corners(np.array([[12.0, 2.6, 0.0]]), 5.0, 2.0)  # adjacent, hiding part of the path
    obs_fp = np.concatenate([ahead, beside])
    om = rasterize_ego_polygons(rig, _box_faces(ahead[0]) + _box_faces(beside[0]))
    lab = make_label(rig, fut, obs_fp, om, 0.1)
    assert lab.valid
    # the ground cut stops before the first footprint overlapping the vehicle ahead (x = 20 - 5)
    assert lab.cut_at >= 0 and fut[lab.cut_at - 1, 0] + 2.5 <= 17.5 + 1e-9
    assert (lab.mask & om).sum() == 0
    assert (lab.raw_mask & occlusion_shadow(om, 0)).sum() == 0


def test_label_errors_are_clear():
    rig = default_rig()
    with pytest.raises(ValueError, match="obstacle_mask has shape"):
        make_label(rig, _straight_future(), np.zeros((0, 4, 2)), np.zeros((10, 10), bool), 0.1)
    bad = _straight_future()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        make_label(rig, bad, np.zeros((0, 4, 2)), np.zeros((96, 384), bool), 0.1)
    lab = make_label(rig, np.zeros((0, 3)), np.zeros((0, 4, 2)), np.zeros((96, 384), bool), 0.1)
    assert not lab.valid and lab.reason == "no_future"
