import math

import numpy as np
import pytest

from perception.camera import CameraRig, Intrinsics, Mount, PinholeCamera, carla_camera, default_rig
from perception.contour import fill_polygons, rasterize_ego_polygons


def _ground_points_in_view(rig, n=4000, seed=0):
    rng = np.random.default_rng(seed)
    pts = np.stack([rng.uniform(-60, 60, n), rng.uniform(-60, 60, n)], 1)
    px, ok = rig.project(pts)
    return pts[ok], px[ok]


def test_round_trip_default_rig_below_1e6_m():
    rig = default_rig()
    pts, px = _ground_points_in_view(rig)
    assert len(pts) > 500
    back, ok = rig.backproject(px, max_range=200.0)
    assert ok.all()
    assert np.abs(back - pts).max() < 1e-6


def test_round_trip_rolled_explicit_intrinsics():
    cam = PinholeCamera(Intrinsics(640, 360, 500.0, 480.0, 320.3, 170.1),
                        Mount(1.2, -0.3, 1.6, math.radians(5), math.radians(4), math.radians(2)))
    rig = CameraRig((cam,))
    pts, px = _ground_points_in_view(rig, seed=1)
    back, ok = rig.backproject(px, max_range=500.0)
    assert ok.all() and np.abs(back - pts).max() < 1e-6


def test_axes_and_validity():
    cam = PinholeCamera(Intrinsics.from_fov(128, 96, 60.0), Mount(0, 0, 1.5, 0, 0, 0))
    # a point straight ahead at camera height lands on the principal point
    px, ok = cam.project(np.array([[10.0, 0.0, 1.5]]))
    assert ok[0] and np.allclose(px[0], [63.5, 47.5])
    # left of the axis -> smaller u; below -> larger v
    px, _ = cam.project(np.array([[10.0, 1.0, 1.5], [10.0, 0.0, 0.5]]))
    assert px[0, 0] < 63.5 and px[1, 1] > 47.5
    # behind the camera: invalid, NaN
    px, ok = cam.project(np.array([[-5.0, 0.0, 0.0]]))
    assert not ok[0] and np.isnan(px).all()
    # above the horizon: no ground hit; beyond range: invalid, clipped keeps the azimuth
    back, ok = cam.backproject(np.array([[63.5, 10.0], [63.5, 48.0]]), max_range=20.0)
    assert not ok.any()
    back, ok = cam.backproject(np.array([[30.0, 10.0]]), max_range=20.0, clip=True)
    assert not ok[0] and abs(np.linalg.norm(back[0]) - 20.0) < 1e-9 and back[0, 1] > 0


def test_default_rig_sees_about_180_degrees():
    rig = default_rig()
    assert (rig.height, rig.width) == (96, 384)
    angles = np.radians(np.arange(-88, 89, 2.0))
    pts = 20.0 * np.stack([np.cos(angles), np.sin(angles)], 1)
    px, ok = rig.project(pts)
    assert ok.all()
    # stitched left to right: a point to the left (positive angle) has the smaller u
    assert np.all(np.diff(px[:, 0]) < 0)


def test_rig_serialises():
    rig = default_rig()
    assert CameraRig.from_dict(rig.to_dict()) == rig


def _carla_frames(shared_dir):
    files = sorted((shared_dir / "reference" / "carla_frames").glob("*.npz"), key=lambda p: int(p.stem))
    assert len(files) == 36
    return files


def test_carla_reference_masks_reproduced(shared_dir):
    """Projecting all_bboxes_bev with the paper's camera reproduces mask2 (IoU >= 0.99 on every frame)."""
    cam = carla_camera()
    ious = []
    for f in _carla_frames(shared_dir):
        d = np.load(f)
        polys = []
        for rect in d["all_bboxes_bev"]:
            ego = np.stack([rect[:, 1], rect[:, 0]], 1)  # file: col 0 left, col 1 forward
            if (cam.ego_to_camera(ego)[:, 2] <= 0).any():
                continue  # the source skips rectangles at zero depth
            px = cam.camera_to_pixels(cam.ego_to_camera(ego))
            if (np.rint(px[:, 1]) <= 0).any():
                continue  # ... and those touching the top row
            polys.append(px)
        pred = fill_polygons(polys, 288, 256)
        gt = d["mask2"] > 0.5
        if int(d["cmd"]) in (4, 5):
            gt = gt[:, ::-1]  # the source's mirrored masks (README)
        ious.append((pred & gt).sum() / (pred | gt).sum())
    assert min(ious) >= 0.99, ious


def test_near_plane_clipping_keeps_the_visible_part():
    """A ground rectangle that starts behind the camera still fills the bottom of the image."""
    cam = PinholeCamera(Intrinsics.from_fov(128, 96, 60.0), Mount(0, 0, 1.5, 0, math.radians(10), 0))
    rig = CameraRig((cam,))
    rect = np.array([[-5.0, -1.0], [30.0, -1.0], [30.0, 1.0], [-5.0, 1.0]])
    m = rasterize_ego_polygons(rig, [rect])
    assert m[-1].any() and not m[0].any()
    # the mask agrees with a dense projection of ground points inside the rectangle
    xs, ys = np.meshgrid(np.linspace(0.0, 25, 600), np.linspace(-0.8, 0.8, 60))  # well inside
    px, ok = rig.project(np.stack([xs.ravel(), ys.ravel()], 1))
    uv = np.rint(px[ok]).astype(int)
    uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < 128) & (uv[:, 1] >= 0) & (uv[:, 1] < 96)]
    assert m[uv[:, 1], uv[:, 0]].mean() > 0.999


def _rig_backproject_reference(rig: CameraRig, pixels, max_range, clip):
    """The rig's back-projection as it was before it was compiled: each camera's own numpy
    backproject over the pixels it owns."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    idx = rig.camera_index(px[:, 0])
    out = np.full((len(px), 2), np.nan)
    valid = np.zeros(len(px), dtype=bool)
    for i, (cam, off) in enumerate(zip(rig.cameras, rig.offsets)):
        sel = idx == i
        if sel.any():
            out[sel], valid[sel] = cam.backproject(px[sel] - [off, 0.0], max_range, clip)
    return out, valid


@pytest.mark.parametrize("rig", [default_rig(), CameraRig((carla_camera(),))], ids=["default", "carla"])
def test_rig_backproject_is_bit_identical_to_the_cameras_numpy_maths(rig):
    rng = np.random.default_rng(5)
    H, W = rig.height, rig.width
    vv, uu = np.mgrid[0:H, 0:W]
    grid = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)  # every pixel (the front camera's table)
    rand = np.stack([rng.uniform(-3, W + 3, 4000), rng.uniform(-3, H + 3, 4000)], 1)  # off the image too
    seams = np.stack([np.repeat(np.cumsum([c.intrinsics.width for c in rig.cameras]) - 0.5, 50),
                      rng.uniform(0, H, 50 * len(rig.cameras))], 1)
    n_valid = n_invalid = 0
    for px in (grid, rand, seams, rand[:1], np.array([[np.nan, 5.0], [3.0, np.nan]])):
        for max_range, clip in ((60.0, True), (80.0, False), (15.0, True)):
            got, ok = rig.backproject(px, max_range, clip)
            ref, ok_ref = _rig_backproject_reference(rig, px, max_range, clip)
            assert np.array_equal(ok, ok_ref)
            assert np.array_equal(got, ref, equal_nan=True)
            n_valid, n_invalid = n_valid + int(ok_ref.sum()), n_invalid + int((~ok_ref).sum())
    assert n_valid > 1000 and n_invalid > 1000  # ground hits, and rays above the horizon or beyond range


def _unseen_wedge_deg(rig, r, centre_deg):
    b = np.radians(np.linspace(centre_deg - 1.0, centre_deg + 1.0, 20001))
    _, ok = rig.project(np.stack([r * np.cos(b), r * np.sin(b)], 1))
    return (~ok).sum() * 2.0 / 20000


def test_pitched_cameras_overlap_near_and_leave_a_sub_pixel_wedge_far():
    """The default rig's cameras are pitched 8 deg down, so neighbours' side edges are tilted planes:
    on the ground their images overlap at the +-30 deg seams up to ~25 m, and beyond that a thin
    wedge is in neither image (the README's figures)."""
    rig = default_rig()
    for seam in (30.0, -30.0):
        for r in (10.0, 20.0, 25.0):
            assert _unseen_wedge_deg(rig, r, seam) == 0.0
        w = [_unseen_wedge_deg(rig, r, seam) for r in (30.0, 40.0, 50.0)]
        assert np.allclose(w, [0.0045, 0.124, 0.196], atol=0.002), w
        assert np.radians(w[-1]) * 50.0 < 0.2  # under 0.2 m at 50 m
