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


def _crossing(t_cross: float, x_cross: float = 20.0, speed: float = 8.0, dt: float = 0.1, n: int = 56):
    """A vehicle driving left to right (-y) across the ego's straight path, its centre on the path
    (y = 0) at t_cross s: (S, 1, 3) poses every dt from t = 0, ego frame; its size (1, 2)."""
    t = np.arange(n) * dt
    P = np.stack([np.full(n, x_cross), -speed * (t - t_cross), np.full(n, -math.pi / 2)], 1)
    return P[:, None, :], np.array([[5.0, 2.0]])


def test_conflict_cut_where_a_crossing_vehicle_arrives_after_the_ego():
    """The ego drives straight at 10 m/s (x = 20 at t = 2 s) and a vehicle crosses its path at x = 20.
    With a 1.5 s conflict window the label is cut before x = 20 when the vehicle gets there 0 or 1 s
    after the ego, not when it has passed before (t = 0.5 s) or comes 3 s later."""
    rig = default_rig()
    fut = _straight_future()  # 10 m/s along +x from t = 0.1 s
    om = np.zeros((96, 384), bool)
    cfg = LabelConfig(conflict_window_s=1.5)
    none = np.zeros((0, 4, 2))
    for t_cross, cut in [(2.0, True), (3.0, True), (0.5, False), (5.0, False)]:
        lab = make_label(rig, fut, none, om, 0.1, cfg, _crossing(t_cross))
        if cut:
            # the first ego footprint reaching the vehicle's (x 17.5 .. 22.5 along the path, 1 m wide
            # lanes of its width) at a time within the window is dropped with everything after it
            assert lab.cut_at >= 0, t_cross
            front = fut[lab.cut_at - 1, 0] + 2.5
            assert front <= 19.0 + 1e-9, (t_cross, front)
        else:
            assert lab.cut_at == -1, t_cross
    # the paper's label (no window) ignores the vehicle: it is far from the path at t
    assert make_label(rig, fut, none, om, 0.1, LabelConfig(), _crossing(2.0)).cut_at == -1
    with pytest.raises(ValueError, match="others_future"):
        make_label(rig, fut, none, om, 0.1, cfg)


def test_conflict_cut_ignores_followers():
    """A vehicle 8 m behind the ego in its lane, as fast as it, reaches every spot of the ego's path
    0.8 s after the ego: a follower, not a conflict. The same vehicle ahead, driving towards the ego
    (oncoming in its lane), is one."""
    from perception.labels import conflict_footprints, first_conflict
    cfg = LabelConfig(conflict_window_s=1.5)
    t = np.arange(56) * 0.1
    behind = np.stack([-8.0 + 10.0 * t, np.zeros_like(t), np.zeros_like(t)], 1)[:, None]
    oncoming = np.stack([60.0 - 10.0 * t, np.zeros_like(t), np.full_like(t, math.pi)], 1)[:, None]
    fut = _straight_future()
    fps = box_corners(fut, 5.0, 2.0)
    times = 0.1 * np.arange(1, len(fps) + 1)
    o, ot, oh = conflict_footprints(behind, np.array([[5.0, 2.0]]), 0.1, cfg)
    assert len(o) == 56
    assert first_conflict(fps, times, fut[:, 2], o, ot, oh, 1.5) == -1
    o, ot, oh = conflict_footprints(oncoming, np.array([[5.0, 2.0]]), 0.1, cfg)
    assert len(o) == 56 and np.allclose(ot, t)
    k = first_conflict(fps, times, fut[:, 2], o, ot, oh, 1.5)
    # they meet at x = 30 at t = 3 s; the vehicle is within 1.5 s of a spot the ego reaches first
    # from the ego's footprint at t_k where 60 - 10 (t_k + 1.5) <= 10 t_k + 5, i.e. t_k >= 2.0 s
    assert abs(times[k] - 2.0) <= 0.1 + 1e-9
