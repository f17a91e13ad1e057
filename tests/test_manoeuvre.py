"""perception.manoeuvre: the one manoeuvre classifier (planner mode selection + evaluation)."""
import math
import subprocess
import sys

import numpy as np
import pytest

from perception.camera import default_rig
from perception.labels import make_label
from perception.manoeuvre import (ManoeuvreConfig, centre_line, classify_centre_line, classify_contour,
                                  family_of, ground_polygon)


def path(kind: str, length: float = 50.0, step: float = 0.25) -> np.ndarray:
    """(K, 3) ego-frame poses (x, y, yaw) along a synthetic path from the origin heading +x."""
    s = np.arange(0.0, length + 1e-9, step)
    if kind == "straight":
        return np.stack([s, 0 * s, 0 * s], 1)
    if kind in ("turn_left", "turn_right"):  # 5 m straight, a quarter circle of 15 m, straight
        sg, R, lead = (1.0 if kind == "turn_left" else -1.0), 15.0, 5.0
        th = np.clip((s - lead) / R, 0.0, math.pi / 2)
        rest = np.maximum(s - lead - R * math.pi / 2, 0.0)
        x = np.where(s <= lead, s, lead + R * np.sin(th))
        y = sg * np.where(s <= lead, 0.0, R * (1 - np.cos(th)) + rest)
        return np.stack([x, y, sg * th], 1)
    if kind in ("change_lane_left", "change_lane_right"):  # cosine profile, 4 m over 30 m
        sg = 1.0 if kind == "change_lane_left" else -1.0
        u = np.clip((s - 5.0) / 30.0, 0.0, 1.0)
        y = sg * 2.0 * (1 - np.cos(math.pi * u))
        dy = sg * 2.0 * math.pi / 30.0 * np.sin(math.pi * u) * ((u > 0) & (u < 1))
        return np.stack([s, y, np.arctan(dy)], 1)
    if kind == "gentle_curve":  # a road bending left with a 150 m radius (19 deg over 50 m)
        th = s / 150.0
        return np.stack([150.0 * np.sin(th), 150.0 * (1 - np.cos(th)), th], 1)
    if kind == "lane_change_left_under_way":  # the ego points 8 deg left, the road bends back
        th0 = math.radians(8.0)
        u = np.clip(s / 20.0, 0.0, 1.0)
        yaw = th0 * np.cos(0.5 * math.pi * u)  # heading returns to the road's (-8 deg) smoothly
        x = np.concatenate([[0.0], np.cumsum(np.cos(yaw[:-1]) * step)])
        y = np.concatenate([[0.0], np.cumsum(np.sin(yaw[:-1]) * step)])
        c, sn = math.cos(th0), math.sin(th0)  # road frame -> ego frame (the ego points th0 left)
        return np.stack([c * x + sn * y, -sn * x + c * y, yaw - th0], 1)
    raise ValueError(kind)


CASES = [("straight", "follow_lane", "go_straight"), ("turn_left", "turn_left", "turn_left"),
         ("turn_right", "turn_right", "turn_right"), ("change_lane_left", "change_lane_left", "go_straight"),
         ("change_lane_right", "change_lane_right", "go_straight"), ("gentle_curve", "follow_lane", "go_straight")]


@pytest.mark.parametrize("kind,road,intersection", CASES)
def test_centre_lines(kind, road, intersection):
    line = path(kind)[:, :2]
    m = classify_centre_line(line)  # no family: all six labels
    assert m.command == road and road in m.compatible and m.reason == "ok"
    if not kind.startswith("turn"):
        assert classify_centre_line(line, "road").command == road
        assert classify_centre_line(line, "multi_lane").command == road  # the planner's name of the family
    else:
        assert classify_centre_line(line, "road").command == "follow_lane"  # the family has no turns
    if kind in ("turn_left", "turn_right"):
        assert abs(abs(m.heading_change_deg) - 90.0) < 5.0 and np.sign(m.heading_change_deg) == (1 if kind == "turn_left" else -1)
        assert classify_centre_line(line, "intersection").command == intersection
    elif kind.startswith("change_lane"):
        assert abs(abs(m.lateral_offset_m) - 4.0) < 0.5 and abs(m.heading_change_deg) < 5.0
        assert not any(c.startswith("turn") for c in m.compatible)
    else:
        assert not any(c.startswith("change_lane") for c in m.compatible)
        if kind == "straight":
            assert not any(c.startswith("turn") for c in m.compatible)
        assert classify_centre_line(line, "intersection").command == "go_straight"


def test_lane_change_under_way_is_compatible_not_primary():
    """Mid lane change the ego points towards the target lane: the corridor bends back to the road's
    direction. Geometrically a gentle bend the other way; it must not be refused for the lane change."""
    m = classify_centre_line(path("lane_change_left_under_way")[:, :2], "road")
    assert m.heading_change_deg < -5.0
    assert m.command == "follow_lane" and "change_lane_left" in m.compatible
    assert "change_lane_right" not in m.compatible


def test_unknown_and_bad_inputs():
    m = classify_centre_line(np.array([[0.0, 0.0], [2.0, 0.0]]), "road")
    assert m.command is None and m.reason == "too_short" and set(m.compatible) == {
        "follow_lane", "change_lane_left", "change_lane_right"}
    assert classify_centre_line(np.zeros((0, 2))).length_m == 0.0
    assert len(classify_centre_line(np.zeros((0, 2))).compatible) == 6
    with pytest.raises(ValueError, match="family"):
        classify_centre_line(path("straight")[:, :2], "roundabout")
    rig = default_rig()
    m = classify_contour(np.full((50, 2), np.nan), rig, "road")
    assert m.command is None and m.reason == "bad_contour"
    sky = np.stack([np.linspace(-0.9, 0.9, 50), np.full(50, -0.95)], 1)  # a line above the horizon
    assert classify_contour(sky, rig, "intersection").command is None


def test_family_of():
    assert family_of("turn_left") == "intersection" and family_of(2) == "intersection"
    assert family_of("change_lane_left") == "road" and family_of("follow_lane") == "road"
    assert family_of("intersection") == "intersection" and family_of("curved_road") == "road"


@pytest.fixture(scope="module")
def label_contours():
    """Label contours (the paper's labels) of a vehicle at 12 m/s driving each synthetic path."""
    rig = default_rig()
    out = {}
    for kind, _, _ in CASES:
        P = path(kind, 60.0, 0.05)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1))])
        q = 12.0 * 0.1 * np.arange(1, 41)
        fut = np.stack([np.interp(q, s, P[:, i]) for i in range(3)], 1)
        lab = make_label(rig, fut, np.zeros((0, 4, 2)), np.zeros((rig.height, rig.width), bool), 0.1)
        assert lab.valid
        out[kind] = lab.contour
    return rig, out


@pytest.mark.parametrize("kind,road,intersection", CASES)
def test_label_contours(label_contours, kind, road, intersection):
    """Contour -> ground polygon -> centre line -> label, on the labels' own rasterised contours."""
    rig, cs = label_contours
    fam = "intersection" if kind.startswith("turn") else "road"
    want = intersection if fam == "intersection" else road
    m = classify_contour(cs[kind], rig, fam)
    assert m.command == want, (kind, m)
    assert m.centre_line is not None and len(m.centre_line) > 10 and np.allclose(m.centre_line[0], 0.0)
    g = ground_polygon(cs[kind], rig)
    assert g is not None and g.area > 20.0
    assert len(centre_line(g, ManoeuvreConfig())) == len(m.centre_line)


def test_the_planner_uses_this_classifier():
    import corridor_planner.modes as modes
    import corridor_planner.planner as planner
    import perception.manoeuvre as pm

    assert modes.classify_manoeuvre is pm.classify_manoeuvre and planner.classify_manoeuvre is pm.classify_manoeuvre
    assert modes.Manoeuvre is pm.Manoeuvre and modes.ManoeuvreConfig is pm.ManoeuvreConfig
    # perception never imports corridor_planner
    code = ("import sys, perception.manoeuvre, perception.evaluate; "
            "bad = [m for m in sys.modules if m.split('.')[0] == 'corridor_planner']; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True)


def _step_polygon():
    """The ego's box (5 m x 2.2 m, front corners at x = 2.5) joined to a 2.07 m label that widens
    on a left bend: the shape of a label corridor with its blind zone filled (label vertices every
    0.5 m from x = 3, on the grid the centre line is resampled on)."""
    from shapely.geometry import Polygon
    x = np.arange(3.0, 20.01, 0.5)
    lo = -1.035 - 0.02 * np.maximum(x - 8.0, 0.0)
    hi = 1.035 + 0.06 * np.maximum(x - 8.0, 0.0)
    ring = [(-2.5, -1.1), (2.5, -1.1)] + list(zip(x, lo)) + list(zip(x[::-1], hi[::-1])) + [(2.5, 1.1), (-2.5, 1.1)]
    return Polygon(ring)


def test_cross_sections_through_polygon_vertices_match_shapely():
    """Sections cast exactly through vertices (x = 2.5, 3.0, ... on the polygon's own vertex grid)
    find the chord shapely finds and the right inside/outside parity (a rounded edge parameter
    once reported the section at the ego's box corner outside: zero width, which cut the width
    repair short)."""
    import shapely
    from perception.manoeuvre import Caster, cast_cross_sections

    poly = _step_polygon()
    ring = np.asarray(poly.exterior.coords)
    a, b = ring[:-1], ring[1:]
    xs = np.arange(-2.0, 19.51, 0.25)
    o = np.stack([xs, np.zeros_like(xs)], 1)
    n = np.tile([0.0, 1.0], (len(xs), 1))
    lo, hi, ins = cast_cross_sections(a, b, o, n, 25.0)
    assert ins.all()
    cast = Caster(a, b)
    for i, x in enumerate(xs):
        chord = shapely.intersection(poly, shapely.LineString([(x, -25.0), (x, 25.0)]))
        ys = shapely.get_coordinates(chord)[:, 1]
        assert lo[i] == pytest.approx(ys.min(), abs=1e-9) and hi[i] == pytest.approx(ys.max(), abs=1e-9), x
        tm, tp, inside = cast(o[i], n[i], 25.0)
        assert inside and (tm, tp) == pytest.approx((lo[i], hi[i]), abs=1e-12)
    # the section at the box corner as recorded corridors cast it (headings a rounding error off
    # zero): inside, full width (one of these read outside, zero width, before)
    for oy, nx in ((-1.85037171e-17, -3.70074342e-17), (0.0, 0.0), (1e-17, 1e-17)):
        lo1, hi1, ins1 = cast_cross_sections(a, b, np.array([[2.5, oy]]), np.array([[nx, 1.0]]), 25.0)
        assert ins1[0] and (lo1[0], hi1[0]) == pytest.approx((-1.1, 1.1), abs=1e-9)
        assert cast(np.array([2.5, oy]), np.array([nx, 1.0]), 25.0) == pytest.approx((-1.1, 1.1, True), abs=1e-9)
    # a point outside (beyond the far end, and beside the box) is outside
    _, _, ins_out = cast_cross_sections(a, b, np.array([[21.0, 0.0], [0.0, 1.5]]), np.array([[0.0, 1.0], [1.0, 0.0]]), 25.0)
    assert not ins_out.any()


def test_width_repair_runs_past_the_ego_box_corner():
    """The corridor's width repair widens the whole bend of the step polygon: no section at the
    box corner (s = 2.5) reads as zero width any more, so the repaired tube does not stop there."""
    from corridor_planner.corridor import build_corridor

    cor = build_corridor(_step_polygon())
    w = (cor.hi - cor.lo)[cor.s <= cor.length - 1.0]  # (the march's last sections close the far end)
    assert w.min() >= 2.3 - 1e-3 and cor.usable_length >= cor.length - 1.0
    assert np.any(np.abs(cor.s - 2.5) < 1e-9)
    # the bend (x > 8) was widened beyond its raw width by the curve allowance
    assert cor.polygon.area > _step_polygon().area + 1.0


def test_the_compiled_single_line_cast_equals_the_vectorised_one():
    """`Caster` (compiled, one line at a time: the centre-line march) and `cast_cross_sections`
    (numpy, many lines: the corridor's sections) apply the same rule with the same arithmetic, so
    they agree to the bit, on random rings and on lines through vertices of a 0.5 m grid."""
    from perception.manoeuvre import Caster, cast_cross_sections

    rng = np.random.default_rng(4)
    for trial in range(60):
        ring = rng.uniform(-10, 10, (int(rng.integers(4, 40)), 2))
        if trial % 2:
            ring = np.round(ring * 2) / 2
        a, b = ring, np.roll(ring, -1, axis=0)
        o = rng.uniform(-10, 10, (30, 2))
        if trial % 3 == 0:
            o = np.round(o * 2) / 2
        h = rng.uniform(-np.pi, np.pi, 30)
        n = np.stack([-np.sin(h), np.cos(h)], 1)
        lo, hi, ins = cast_cross_sections(a, b, o, n, 25.0)
        cast = Caster(a, b)
        for i in range(30):
            tm, tp, inside = cast(o[i], n[i], 25.0)
            assert (tm, tp, inside) == (lo[i], hi[i], bool(ins[i]))


# the centre-line march as it was in Python (session 7), the reference of the compiled loop
from perception.manoeuvre import KAPPA_MAX, Caster  # noqa: E402


def _march_centre_line_python(a: np.ndarray, b: np.ndarray, start=(0.0, 0.0, 0.0), *, step_m: float = 1.0,
                      step_far_m: float = 2.0, far_from_m: float = 15.0, max_length_m: float = 120.0,
                      max_half_width_m: float = 25.0, end_width_m: float = 0.6,
                      kappa_max: float = KAPPA_MAX) -> tuple[np.ndarray | None, float]:
    """The Python march that perception.manoeuvre.march_centre_line compiled (the reference).
    Scalar sin / cos / atan2 are the C library's (math), as in the compiled loop: NumPy's own
    AVX-512 versions of them differ from it by an ulp on CPUs that have AVX-512."""
    p = np.array(start[:2], dtype=np.float64)
    h = float(start[2])
    W = max_half_width_m
    cast = Caster(a, b)
    if not cast(p, np.array([-math.sin(h), math.cos(h)]), W)[2]:
        return None, h
    pts = [p.copy()]
    s = 0.0
    end_extra = 0.0
    while s < max_length_m:
        step = step_m if s < far_from_m else step_far_m
        max_dh = kappa_max * step * 1.5
        dirv = np.array([math.cos(h), math.sin(h)])
        n = np.array([-dirv[1], dirv[0]])
        q = p + step * dirv
        tm, tp, inside = cast(q, n, W)
        if not inside or tp - tm < end_width_m or tm <= -W + 1e-9 or tp >= W - 1e-9:
            _, tf, _ = cast(p, dirv, 2 * step)  # far end: straight ahead to the boundary
            end_extra = float(min(tf, step))
            break
        mid = q + 0.5 * (tm + tp) * n
        hn = math.atan2(mid[1] - p[1], mid[0] - p[0])
        dh = (hn - h + np.pi) % (2 * np.pi) - np.pi
        if abs(dh) <= max_dh:
            h, p = hn, mid
        else:
            h = h + float(np.clip(dh, -max_dh, max_dh))
            p = p + step * np.array([math.cos(h), math.sin(h)])
        s += float(np.linalg.norm(pts[-1] - p))
        pts.append(p.copy())
    pts_a = np.asarray(pts)
    if len(pts_a) >= 2 and end_extra > 1e-6:
        last_dir = pts_a[-1] - pts_a[-2]
        last_dir /= max(np.linalg.norm(last_dir), 1e-9)
        pts_a = np.vstack([pts_a, pts_a[-1] + end_extra * last_dir])
    elif len(pts_a) == 1 and end_extra > 1e-6:
        pts_a = np.vstack([pts_a, pts_a[-1] + end_extra * np.array([np.cos(h), np.sin(h)])])
    return pts_a, h


def test_the_compiled_march_equals_the_python_loop():
    """The centre-line march (`march_centre_line`, its loop compiled) against the Python loop it
    replaced, to the bit: recorded label corridors back-projected (tests/data), marched from the
    ego and from offset starts, and random star-shaped polygons with holes."""
    from pathlib import Path

    import shapely

    from corridor_planner.backproject import backproject_contour
    from perception.manoeuvre import _edges, march_centre_line

    polys = []
    root = Path(__file__).resolve().parent / "data"
    import json
    from perception.camera import CameraRig
    for f in sorted(root.glob("*_corridors/ep_*.npz")):
        with np.load(f, allow_pickle=False) as z:
            rig = CameraRig.from_dict(json.loads(str(z["meta"]))["rig"])
            for t in range(0, len(z["valid"]), 3):
                g = backproject_contour(rig, z["contour"][t])
                if g.ok:
                    polys.append(g.polygon)
    rng = np.random.default_rng(8)
    for _ in range(20):
        ang = np.sort(rng.uniform(0, 2 * np.pi, 12))
        rad = rng.uniform(8, 30, 12)
        hole = [rng.uniform(3, 6, 2) + np.array([[0, 0], [1.5, 0], [1.5, 1.5], [0, 1.5]])]
        p = shapely.Polygon(np.stack([rad * np.cos(ang), rad * np.sin(ang)], 1), hole)
        if p.is_valid:
            polys.append(p)
    assert len(polys) > 40
    n = 0
    for poly in polys:
        a, b = _edges(poly)
        for start in ((0.0, 0.0, 0.0), (0.5, -0.3, 0.2), (1.0, 0.4, -0.35)):
            for kw in ({}, {"step_m": 0.5, "far_from_m": 5.0, "max_length_m": 40.0}):
                got, h1 = march_centre_line(a, b, start, **kw)
                ref, h2 = _march_centre_line_python(a, b, start, **kw)
                assert (got is None) == (ref is None)
                if got is not None:
                    assert got.shape == ref.shape and np.array_equal(got, ref) and h1 == h2
                    n += 1
    assert n > 150


def _densify_numpy(ring, step):
    """The numpy densification the compiled densify_ring replaced (in both the planner's
    back-projection and the classifier's ground polygon), kept as the reference."""
    nxt = np.roll(ring, -1, axis=0)
    seg = np.linalg.norm(nxt - ring, axis=1)
    n = np.maximum(1, np.ceil(seg / step).astype(int))
    idx = np.repeat(np.arange(len(ring)), n)
    start = np.cumsum(n) - n
    frac = (np.arange(int(n.sum())) - start[idx]) / n[idx]
    return ring[idx] + frac[:, None] * (nxt[idx] - ring[idx])


def test_densify_ring_is_bit_identical_to_the_numpy_version():
    from perception.manoeuvre import densify_ring

    rng = np.random.default_rng(9)
    for _ in range(300):
        k = int(rng.integers(2, 60))
        ring = rng.uniform(-5, 400, (k, 2))
        if rng.random() < 0.3:
            ring[1] = ring[0]  # a zero-length edge: one piece
        for step in (0.7, 2.0, 13.0):
            got = densify_ring(ring, step)
            ref = _densify_numpy(ring, step)
            assert got.shape == ref.shape and np.array_equal(got, ref)
    ro = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 4.0]])
    ro.setflags(write=False)  # shapely's coordinate arrays are read-only
    assert np.array_equal(densify_ring(ro, 2.0), _densify_numpy(ro, 2.0))
    assert len(densify_ring(ro, 2.0)) == 5 + 2 + 6  # ceil(10/2) + ceil(4/2) + ceil(10.77/2)


def _smooth_numpy(pts, window):
    """The numpy smooth_polyline the compiled one replaced, kept as the reference."""
    if window <= 1 or len(pts) < 3:
        return pts
    half = window // 2
    c = np.concatenate([np.zeros((1, 2)), np.cumsum(pts, 0)], 0)
    idx = np.arange(len(pts))
    h = np.minimum(half, np.minimum(idx, len(pts) - 1 - idx))
    out = (c[idx + h + 1] - c[idx - h]) / (2 * h + 1)[:, None]
    out[0] = pts[0]
    return out


def _resample_numpy(pts, ds):
    """The numpy resample_polyline the compiled one replaced, kept as the reference."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])
    pts = pts[keep]
    cum = np.concatenate([[0.0], np.cumsum(seg[seg > 1e-9])])
    if cum[-1] <= 0:
        return np.zeros(1), pts[:1]
    s = np.arange(0.0, cum[-1], ds)
    if cum[-1] - s[-1] > 1e-6:
        s = np.append(s, cum[-1])
    return s, np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], 1)


def test_resample_and_smooth_are_bit_identical_to_the_numpy_versions():
    from perception.manoeuvre import resample_polyline, smooth_centre_line, smooth_polyline

    rng = np.random.default_rng(21)
    n_dup = 0
    for _ in range(1500):
        k = int(rng.integers(1, 90))
        pts = np.cumsum(rng.normal(0, 1, (k, 2)) + [1.0, 0.0], 0)
        if k > 3 and rng.random() < 0.3:
            pts[2] = pts[1]  # a repeated point is dropped
            n_dup += 1
        for ds in (1.0, 0.5, 0.37):
            s, p = resample_polyline(pts, ds)
            s_ref, p_ref = _resample_numpy(pts, ds)
            assert np.array_equal(s, s_ref) and np.array_equal(p, p_ref)
        for w in (1, 3, 4, 7):
            assert np.array_equal(smooth_polyline(pts, w), _smooth_numpy(pts, w))
        if k > 1:
            s, c = smooth_centre_line(pts, 3.0, 0.5)
            _, even = _resample_numpy(pts, 1.0)
            s_ref, c_ref = _resample_numpy(_smooth_numpy(even, 3), 0.5)
            assert np.array_equal(s, s_ref) and np.array_equal(c, c_ref)
    assert n_dup > 100
    same = np.zeros((4, 2))  # all points equal: one point back
    assert np.array_equal(resample_polyline(same, 1.0)[1], same[:1])
