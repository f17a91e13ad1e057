"""Back-projection of contours to ground polygons and the corridor built from them."""
import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon, box

from corridor_planner.backproject import BackprojectConfig, backproject_contour, project_polygon_to_contour
from corridor_planner.corridor import build_corridor
from corridor_planner.synthetic import future_poses
from perception.camera import default_rig
from perception.contour import to_normalized
from perception.geometry import box_corners
from perception.labels import LabelConfig, future_footprints, make_label


@pytest.fixture(scope="module")
def rig():
    return default_rig()


def _iou(a, b):
    return a.intersection(b).area / a.union(b).area


@pytest.mark.parametrize("poly,min_iou,near_m,tol_m", [
    (box(4.0, -1.5, 30.0, 1.5), 0.9, 15.0, 0.15),
    # a turn into the left camera: its far corner sits a few pixels below the horizon, where one
    # pixel is more than a metre of range, so only the near part is compared tightly
    (Polygon([(4, -1), (12, -1), (16, 3), (12, 6), (8, 2), (4, 2)]), 0.75, 10.0, 0.3),
])
def test_round_trip_ground_polygon(rig, poly, min_iou, near_m, tol_m):
    """ground polygon -> rasterised by the rig -> canonical contour -> back-projected ~ polygon."""
    cr = project_polygon_to_contour(rig, poly)
    assert cr.valid
    g = backproject_contour(rig, cr.contour, BackprojectConfig(blind_zone=False))
    assert g.ok, g.reason
    assert _iou(g.visible, poly) > min_iou
    near = box(0, -20, near_m, 20)
    d = shapely.hausdorff_distance(g.visible.intersection(near), poly.intersection(near))
    assert d < tol_m, d


def test_contour_points_round_trip_exactly(rig):
    """Contour vertices that lie on the ground come back where they were projected from."""
    pts = np.array([[5.0, -1.0], [12.0, -1.2], [20.0, 0.5], [12.0, 1.8], [5.0, 1.0]])
    px, ok = rig.project(pts)
    assert ok.all()
    back, valid = rig.backproject(px, max_range=60.0)
    assert valid.all() and np.abs(back - pts).max() < 1e-9


@pytest.mark.parametrize("kind", ["straight", "left_turn", "lane_change_left"])
def test_label_corridor_contains_the_future_footprints(rig, kind):
    fut = future_poses(kind, speed=8.0, dt=0.1, n=40)
    lab = make_label(rig, fut, np.zeros((0, 4, 2)), np.zeros((rig.height, rig.width), bool), 0.1)
    assert lab.valid
    g = backproject_contour(rig, lab.contour)
    assert g.ok, g.reason
    # the ego's own footprint is in the (blind-zone completed) polygon
    assert g.polygon.buffer(1e-6).covers(box(-2.5, -1.0, 2.5, 1.0))
    fps = future_footprints(fut, LabelConfig(), 0.1)
    cen = fps.mean(1)
    near = fps[np.linalg.norm(cen, axis=1) < 15.0].reshape(-1, 2)
    d = shapely.distance(shapely.points(near), g.polygon)
    assert d.max() < 0.12, d.max()
    cor = build_corridor(g.polygon)
    assert cor.ok and cor.usable_length > 10.0


def test_points_above_the_horizon_are_clipped(rig):
    H, W = rig.height, rig.width
    # a trapezoid reaching the top row (above the horizon) of the front camera
    px = np.array([[170.0, 95.0], [214.0, 95.0], [200.0, 0.0], [184.0, 0.0]])
    g = backproject_contour(rig, to_normalized(px, H, W), BackprojectConfig(max_range_m=50.0, blind_zone=False))
    assert g.ok and g.clipped_fraction > 0
    far = np.hypot(*np.asarray(g.visible.exterior.coords).T).max()
    assert 45.0 < far <= 50.5


def test_unusable_contours_have_reasons(rig):
    H, W = rig.height, rig.width
    c = np.zeros((50, 2))
    assert backproject_contour(rig, np.full((50, 2), np.nan)).reason == "nan"
    assert backproject_contour(rig, c).reason == "degenerate"
    assert backproject_contour(rig, np.zeros((50, 3))).reason == "bad_shape"
    sky = to_normalized(np.array([[100.0, 2.0], [300.0, 2.0], [300.0, 20.0], [100.0, 20.0]]), H, W)
    assert backproject_contour(rig, sky).reason == "above_horizon"
    tiny = to_normalized(np.array([[190.0, 90.0], [192.0, 90.0], [192.0, 92.0]]), H, W)
    assert backproject_contour(rig, tiny).reason == "too_small_image"
    for r in (backproject_contour(rig, sky), backproject_contour(rig, tiny)):
        assert not r.ok and r.polygon is None


def test_range_aware_width_repair_on_a_tapering_corridor():
    """A straight corridor 2.0 m wide at the ego narrowing by 1 cm per metre (1.6 m at 40 m), as a
    corridor predicted from an image gets at range: with the fixed 0.10 m tolerance it is usable
    up to where it is 0.10 m too narrow (10 m); with 0.005 m/m more per metre of range, up to
    where 0.01 d exceeds 0.10 + 0.005 d (d = 20 m); with 0.01 m/m everywhere."""
    from shapely.geometry import Polygon
    from dataclasses import replace
    from corridor_planner.corridor import CorridorConfig

    poly = Polygon([(-3.1, -1.0), (0.1, -1.0), (40.1, -0.8), (40.1, 0.8), (0.1, 1.0), (-3.1, 1.0)])  # no vertex on a section
    base = CorridorConfig()
    got = {}
    for k in (0.0, 0.005, 0.01):
        cor = build_corridor(poly, replace(base, repair_deficit_per_m=k))
        got[k] = cor.usable_length
        # wherever it is usable, the repaired corridor holds the car's full width
        m = (cor.s >= 0) & (cor.s <= cor.usable_length)
        assert (cor.hi[m] - cor.lo[m]).min() >= base.vehicle_width_m - base.width_tolerance_m
    assert got[0.0] == pytest.approx(10.0, abs=1.0)
    assert got[0.005] == pytest.approx(20.0, abs=1.0)
    assert got[0.01] >= 37.0


def test_distinct_row_check_equals_np_unique():
    from corridor_planner.backproject import _distinct_rows_below_3

    rng = np.random.default_rng(3)
    seen = set()
    for _ in range(3000):
        k = int(rng.integers(1, 8))
        vals = rng.integers(0, int(rng.integers(1, 4)), (k, 2)).astype(float)  # many repeated rows
        got = _distinct_rows_below_3(vals)
        assert got == (len(np.unique(vals, axis=0)) < 3)
        seen.add(got)
    assert seen == {True, False}
    # two distinct rows repeated, and a collinear line of three: the rule counts rows, not area
    assert _distinct_rows_below_3(np.array([[0.0, 0.0], [1.0, 1.0]] * 25))
    assert not _distinct_rows_below_3(np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))


@pytest.mark.parametrize("kind", ["straight", "left_turn", "right_turn"])
def test_unseen_only_blind_zone_fills_no_seen_ground(rig, kind):
    from corridor_planner.backproject import visible_ground

    fut = future_poses(kind, speed=6.0, dt=0.1, n=40, radius_m=10.0)
    lab = make_label(rig, fut, np.zeros((0, 4, 2)), np.zeros((rig.height, rig.width), bool), 0.1)
    cfg = BackprojectConfig(blind_zone_unseen_only=True)
    g, gu = backproject_contour(rig, lab.contour), backproject_contour(rig, lab.contour, cfg)
    assert g.ok and gu.ok
    assert gu.polygon.buffer(1e-6).covers(box(-2.5, -1.0, 2.5, 1.0))  # the ego stands there
    seen = visible_ground(rig, cfg.visible_range_m).buffer(-cfg.visible_shrink_m)
    added = gu.polygon.difference(gu.visible.buffer(1e-6))
    assert added.intersection(seen).area < 1e-3  # the fill lies on unseen ground only
    assert gu.polygon.difference(g.polygon.buffer(1e-6)).area < 1e-3  # never more than the full hull
    # the car's own near future is still inside: the MPC's first stages need it
    near = future_footprints(fut, LabelConfig(), 0.1)
    near = near[np.linalg.norm(near.mean(1), axis=1) < 10.0].reshape(-1, 2)
    assert shapely.distance(shapely.points(near), gu.polygon).max() < 0.12
    assert build_corridor(gu.polygon).ok


def test_repair_of_a_folded_ring_keeps_the_part_nearest_the_ego():
    """A ring folded over itself (as at a seam between cameras): the repair keeps the part with
    the ego exactly (up to the crossing at x = 10.75 m) and drops the small lobe beyond it."""
    from corridor_planner.backproject import _repair
    # a 10 x 6 m rectangle ahead of the ego whose far edge makes a bowtie loop (the lobe beyond x = 10)
    ring = [(0, -3), (10, -3), (11, 1), (11, -1), (10, 3), (0, 3)]
    poly = Polygon(ring)
    assert not poly.is_valid
    out = _repair(poly, np.zeros(2))
    assert isinstance(out, Polygon) and out.is_valid
    assert out.contains(shapely.points(1.0, 0.0))
    main = Polygon([(0, -3), (10, -3), (10.75, 0), (10, 3), (0, 3)])  # up to the crossing
    assert out.symmetric_difference(main).area < 1e-9, out.wkt
    assert out.area == pytest.approx(62.25, abs=1e-9)
