import math

import numpy as np
import pytest

from perception import metrics
from perception.contour import canonical_contour, contour_to_mask


def rect(h, w, v0, v1, u0, u1):
    m = np.zeros((h, w), bool)
    m[v0:v1, u0:u1] = True
    return m


def test_iou_two_rectangles_known_value():
    a = rect(50, 100, 10, 30, 10, 50)  # 20 x 40 = 800
    b = rect(50, 100, 20, 40, 30, 70)  # 800, overlap 10 x 20 = 200
    assert metrics.iou(a, b) == pytest.approx(200 / 1400)
    assert metrics.iou(a, a) == 1.0
    assert metrics.iou(a, np.zeros_like(a)) == 0.0


def test_iou_over_samples_mean_and_best():
    gt = rect(50, 100, 10, 30, 10, 50)
    preds = np.stack([gt, rect(50, 100, 20, 40, 30, 70), np.zeros_like(gt)])
    mean, best = metrics.iou_over_samples(preds, gt)
    assert mean == pytest.approx((1 + 200 / 1400 + 0) / 3)
    assert best == 1.0


def test_overlaps():
    pred = rect(50, 100, 0, 10, 0, 10)  # 100 px
    obs = rect(50, 100, 0, 5, 0, 10)  # covers 50 of them
    road = rect(50, 100, 0, 10, 0, 8)  # 80 on road
    assert metrics.obstacle_overlap(pred, obs) == pytest.approx(0.5)
    assert metrics.offroad_overlap(pred, road) == pytest.approx(0.2)
    empty = np.zeros_like(pred)
    assert metrics.obstacle_overlap(empty, obs) == 0.0 and metrics.offroad_overlap(empty, road) == 0.0
    with pytest.raises(ValueError, match="shapes differ"):
        metrics.iou(pred, pred[:10])


def test_directional_deviation_vertical_band_is_90_degrees():
    band = rect(96, 384, 20, 96, 180, 200)
    assert metrics.direction_deg(band) == pytest.approx(90.0)
    # a band leaning left (top more to the left) is above 90; its angle matches the slope
    m = np.zeros((96, 384), bool)
    for v in range(96):
        u = 200 - (95 - v)  # one column left per row up -> 135 degrees
        m[v, u - 3:u + 3] = True
    assert metrics.direction_deg(m) == pytest.approx(135.0, abs=0.5)
    dd = metrics.directional_deviation(np.stack([band, m]))
    assert dd["dd_mean"] == pytest.approx(112.5, abs=0.3)
    assert dd["dd_extent"] == pytest.approx(45.0, abs=0.5)
    assert dd["dd_std"] == pytest.approx(22.5, abs=0.3)


def test_image_metrics_on_contours():
    gt = rect(96, 384, 40, 96, 150, 230)
    c = canonical_contour(gt).contour
    masks = metrics.contours_to_masks(np.stack([c, c]), 96, 384)
    out = metrics.image_metrics(masks, gt, np.zeros_like(gt), gt)
    assert out["iou"] > 0.97 and out["offroad_overlap"] < 0.03 and out["empty"] == 0
