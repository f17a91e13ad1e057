"""Contour in the stitched rig image -> corridor polygon on the ground, in the ego frame.

Frames and units (DESIGN.md): contours are (N, 2) in normalized image coordinates of the stitched
rig image (grid_sample, align_corners=False); ground polygons are (M, 2) in the ego frame
(ISO 8855: x forward, y left, metres, origin at the vehicle centre on the ground).

Steps of `backproject_contour`:
1. validate the contour (shape, NaN, enough distinct points);
2. in pixels: repair the polygon (shapely `make_valid`), keep the part nearest the bottom centre of
   the image, grow it by half a pixel (`pixel_dilate_px`: the canonical contour runs through the
   centres of the boundary pixels, the region it stands for reaches half a pixel further), and
   densify its edges so that the back-projection follows seams between cameras and the horizon;
3. back-project every vertex through the rig onto the ground plane; vertices at or above the
   horizon or beyond `max_range_m` are clipped along their ray to `max_range_m`
   (`CameraRig.backproject(..., clip=True)`);
4. on the ground: `make_valid`, keep the part nearest the ego (the origin), simplify;
5. optionally add the blind zone: the cameras see the ground only from about 3 m ahead, so the
   ground between the ego's own footprint and the near edge of the corridor is filled by the convex
   hull of the footprint and the corridor's nearest `blind_zone_depth_m` (the ego stands there, so
   it is free). The MPC needs this to keep its first stages inside the polygon.
An unusable contour gives `ok=False` and a `reason`, never an exception.
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from perception.camera import CameraRig
from perception.contour import to_pixels
from perception.manoeuvre import densify_ring
from perception.labels import EGO_LENGTH, EGO_WIDTH


@dataclass(frozen=True)
class BackprojectConfig:
    """Back-projection settings (metres in the ego frame, pixels in the stitched image)."""

    max_range_m: float = 60.0  # clip distance along each ray (horizontal, from the camera)
    pixel_dilate_px: float = 0.5  # grow the pixel polygon: contour through pixel centres -> region edge
    densify_px: float = 2.0  # longest edge in pixels before back-projection
    simplify_m: float = 0.03  # ground-polygon simplification tolerance (topology preserving)
    min_area_m2: float = 4.0  # smaller ground polygons are unusable
    min_area_px: float = 8.0  # smaller image polygons are unusable
    max_start_gap_m: float = 6.0  # nearest corridor point farther than this from the ego's footprint: detached
    blind_zone: bool = True  # add the unseen ground between the ego's footprint and the corridor
    blind_zone_depth_m: float = 1.0  # corridor depth (beyond its nearest x) used for the blind-zone hull
    blind_zone_pad_m: float = 0.1  # the ego's footprint is padded sideways by this in the blind zone
    # fill only the part of that hull that no camera sees (within visible_range_m of the ego): ground
    # a camera sees outside the corridor is not free, however near (the inside of a tight turn)
    blind_zone_unseen_only: bool = False
    visible_range_m: float = 12.0
    visible_shrink_m: float = 0.3  # the seen ground is shrunk by this, so fill and corridor overlap
    ego_length_m: float = EGO_LENGTH
    ego_width_m: float = EGO_WIDTH

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class GroundPolygon:
    """Result of back-projecting one contour.

    ok: usable; reason: "ok" or why not (bad_shape, nan, degenerate, too_small_image, above_horizon,
    too_small_ground, detached_from_ego, empty_after_repair).
    polygon: shapely Polygon in the ego frame (m) or None; visible: the same without the blind zone.
    clipped_fraction: share of the densified vertices clipped at the horizon / max range.
    blind_zone: how the blind zone was filled: "hull", "memory" (the hull less the remembered
    blocked ground, corridor_planner.ground_memory), "hull_disconnected" (the memory would have cut
    the corridor off from the ego, so the plain hull was used) or "none".
    """

    ok: bool
    reason: str
    polygon: Polygon | None = None
    visible: Polygon | None = None
    clipped_fraction: float = 0.0
    blind_zone: str = "none"

    @property
    def exterior(self) -> np.ndarray | None:
        """(M, 2) exterior vertices (no repeated closing point), counter-clockwise, ego frame, m."""
        if self.polygon is None:
            return None
        return polygon_exterior(self.polygon)


def polygon_exterior(poly: Polygon) -> np.ndarray:
    """Exterior ring (M, 2) of a polygon, counter-clockwise (y left), no repeated closing point."""
    p = shapely.geometry.polygon.orient(poly, 1.0)
    return np.asarray(p.exterior.coords, dtype=np.float64)[:-1]


def _largest_or_nearest(geom, point: np.ndarray) -> Polygon | None:
    """The polygon part of a (multi)geometry nearest to `point` (ties: the larger one)."""
    parts = [g for g in shapely.get_parts(geom) if isinstance(g, Polygon) and not g.is_empty]
    polys: list[Polygon] = []
    for g in parts:
        polys.append(g)
    if not polys:
        # collections may hold polygons nested one level down
        for g in shapely.get_parts(geom):
            for h in shapely.get_parts(g):
                if isinstance(h, Polygon) and not h.is_empty:
                    polys.append(h)
    if not polys:
        return None
    if len(polys) == 1:
        return polys[0]
    pt = shapely.points(point)
    d = shapely.distance(np.array(polys, dtype=object), pt)
    a = shapely.area(np.array(polys, dtype=object))
    order = np.lexsort((-a, np.round(d, 6)))
    return polys[int(order[0])]


def _drop_small_holes(poly: Polygon, min_area: float = 1.0) -> Polygon:
    if not poly.interiors:
        return poly
    keep = [r for r in poly.interiors if Polygon(r).area >= min_area]
    return Polygon(poly.exterior, keep)


def _repair(poly: Polygon, point: np.ndarray, min_hole_area: float = 1.0) -> Polygon | None:
    """make_valid, keep the polygon part nearest `point`, drop holes smaller than min_hole_area
    (slivers left by unions and self-touching outlines).

    make_valid uses GEOS's "structure" method: about 20x faster than "linework" on the back-projected
    rings (0.04 against 0.7-1.1 ms for the ~170-vertex rings folded at a camera seam), and the
    area it keeps is the same to 0.6 % (session 28, 2,160 contours of three junction episodes:
    the same reasons, median relative symmetric difference 0, p99 0.09 %). "linework" also keeps the
    inverted lobes of a folded ring as pieces, which the nearest-part choice then drops."""
    if not poly.is_valid:
        poly = shapely.make_valid(poly, method="structure")
    if not isinstance(poly, Polygon):
        poly = _largest_or_nearest(poly, point)
    if poly is None or poly.is_empty:
        return None
    return _drop_small_holes(poly, min_hole_area)


def _distinct_rows_below_3(r: np.ndarray) -> bool:
    """Whether the (K, 2) array has fewer than 3 distinct rows (len(np.unique(r, axis=0)) < 3
    without the sort)."""
    d0 = (r != r[0]).any(1)
    if not d0.any():
        return True
    return not (d0 & (r != r[int(np.argmax(d0))]).any(1)).any()


def ego_footprint(length: float = EGO_LENGTH, width: float = EGO_WIDTH) -> Polygon:
    """The ego's own rectangle at the origin of the ego frame."""
    return box(-length / 2, -width / 2, length / 2, width / 2)


@functools.lru_cache(maxsize=16)
def visible_ground(rig: CameraRig, range_m: float = 12.0) -> Polygon:
    """The ground (ego frame, m) that the rig's cameras see within range_m of each camera: per
    camera, from the ground under its bottom image row out to range_m along each column's azimuth
    (cached per rig and range; rigs are frozen, hence hashable)."""
    parts = []
    for cam in rig.cameras:
        W, H = cam.intrinsics.width, cam.intrinsics.height
        u = np.linspace(-0.5, W - 0.5, 33)
        px = np.stack([u, np.full_like(u, H - 0.5)], 1)
        near, _ = cam.backproject(px, max_range=range_m, clip=True)
        d = cam.rays_ego(px)[:, :2]
        far = cam.position[:2] + range_m * d / np.linalg.norm(d, axis=1, keepdims=True)
        ring = np.concatenate([near, far[::-1]])
        if np.isfinite(ring).all():
            parts.append(shapely.make_valid(Polygon(ring)))
    return shapely.union_all(parts) if parts else Polygon()


def add_blind_zone(poly: Polygon, cfg: BackprojectConfig = BackprojectConfig(), rig: CameraRig | None = None,
                   blocked=None, return_kind: bool = False):
    """Union of `poly` (ego frame, m) with the hull of the ego's footprint and the nearest part of
    `poly` (with `blind_zone_unseen_only` and a rig: only the part of the hull that no camera sees,
    plus the ego's own footprint). blocked: ground known not to be free (shapely geometry, ego frame,
    m; corridor_planner.ground_memory), left out of the hull unless that cuts `poly` off from the
    footprint. return_kind: also return "hull", "memory" or "hull_disconnected"."""
    foot = ego_footprint(cfg.ego_length_m, cfg.ego_width_m + 2 * cfg.blind_zone_pad_m)
    x0 = poly.bounds[0]
    band = poly.intersection(box(x0 - 1.0, -1e4, x0 + cfg.blind_zone_depth_m, 1e4))
    hull = shapely.union(foot, band).convex_hull
    if cfg.blind_zone_unseen_only and rig is not None:
        seen = visible_ground(rig, cfg.visible_range_m).buffer(-cfg.visible_shrink_m)
        hull = shapely.union(hull.difference(seen), foot)
    kind = "hull"
    if blocked is not None and not blocked.is_empty and hull.intersects(blocked):
        out = shapely.union_all([poly, hull.difference(blocked), foot])
        if not out.is_valid:
            out = shapely.make_valid(out, method="structure")
        if not isinstance(out, Polygon):  # islands of the hull that the memory cut off go
            parts = [g for g in shapely.get_parts(out) if isinstance(g, Polygon) and g.contains(foot.centroid)]
            # poly is connected, so it lies in one part: the ego's, or the memory cut it off
            out = parts[0] if parts and parts[0].contains(poly.representative_point()) else None
        if out is not None:
            kind = "memory"
            out = _drop_small_holes(out, 1.0)
        else:
            kind = "hull_disconnected"
    if kind != "memory":
        out = shapely.union(poly, hull)
        out = _repair(out, np.zeros(2)) if not isinstance(out, Polygon) or not out.is_valid else out
    return (out, kind) if return_kind else out


def backproject_contour(rig: CameraRig, contour: np.ndarray,
                        cfg: BackprojectConfig = BackprojectConfig(), blocked=None) -> GroundPolygon:
    """One contour (N, 2), normalized coordinates of the stitched rig image -> GroundPolygon (ego frame, m).
    blocked: ground known not to be free (ego frame, m), left out of the blind-zone fill (add_blind_zone).

    Never raises for a bad contour value (NaN, degenerate, above the horizon): returns ok=False with
    a reason. Raises ValueError only when `contour` is not an (N, 2) array.
    """
    c = np.asarray(contour, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2 or c.shape[0] < 3:
        return GroundPolygon(False, "bad_shape")
    if not np.isfinite(c).all():
        return GroundPolygon(False, "nan")
    H, W = rig.height, rig.width
    px = to_pixels(c, H, W)
    if _distinct_rows_below_3(np.round(px, 3)):
        return GroundPolygon(False, "degenerate")
    bottom = np.array([(W - 1) / 2.0, H - 1.0])
    raw = Polygon(px)
    if cfg.pixel_dilate_px > 0 and not raw.is_valid:
        # a positive buffer repairs self-touching outlines itself (cheaper than make_valid)
        ppoly = _repair(raw.buffer(cfg.pixel_dilate_px, join_style="mitre", mitre_limit=2.0), bottom)
        if ppoly is None or ppoly.area < cfg.min_area_px:
            return GroundPolygon(False, "too_small_image")
    else:
        ppoly = _repair(raw, bottom)
        if ppoly is None or ppoly.area < cfg.min_area_px:
            return GroundPolygon(False, "too_small_image")
        if cfg.pixel_dilate_px > 0:
            ppoly = _repair(ppoly.buffer(cfg.pixel_dilate_px, join_style="mitre", mitre_limit=2.0), bottom)
            if ppoly is None:
                return GroundPolygon(False, "empty_after_repair")
    ppoly = shapely.geometry.polygon.orient(ppoly, 1.0)
    ring = np.asarray(ppoly.exterior.coords)[:-1]
    ring = densify_ring(ring, float(cfg.densify_px))
    # keep inside the image horizontally (the stitched image has no wrap-around)
    ring[:, 0] = np.clip(ring[:, 0], -0.5, W - 0.5)
    ring[:, 1] = np.clip(ring[:, 1], -0.5, H - 0.5)
    ground, valid = rig.backproject(ring, max_range=cfg.max_range_m, clip=True)
    if not valid.any():
        return GroundPolygon(False, "above_horizon", clipped_fraction=1.0)
    ok = np.isfinite(ground).all(1)
    ground = ground[ok]
    clipped = float(1.0 - valid.mean())
    if len(ground) < 3:
        return GroundPolygon(False, "degenerate", clipped_fraction=clipped)
    gpoly = _repair(Polygon(ground), np.zeros(2))
    if gpoly is None:
        return GroundPolygon(False, "empty_after_repair", clipped_fraction=clipped)
    if cfg.simplify_m > 0:
        gpoly = _repair(gpoly.simplify(cfg.simplify_m, preserve_topology=True), np.zeros(2)) or gpoly
    if gpoly.area < cfg.min_area_m2:
        return GroundPolygon(False, "too_small_ground", visible=gpoly, clipped_fraction=clipped)
    foot = ego_footprint(cfg.ego_length_m, cfg.ego_width_m)
    if gpoly.distance(foot) > cfg.max_start_gap_m:
        return GroundPolygon(False, "detached_from_ego", visible=gpoly, clipped_fraction=clipped)
    full, kind = add_blind_zone(gpoly, cfg, rig, blocked, return_kind=True) if cfg.blind_zone else (gpoly, "none")
    if full is None or full.is_empty:
        return GroundPolygon(False, "empty_after_repair", visible=gpoly, clipped_fraction=clipped)
    return GroundPolygon(True, "ok", full, gpoly, clipped, kind)


def project_polygon_to_contour(rig: CameraRig, polygon_ego, n: int = 50):
    """A ground polygon (ego frame, m; shapely or (M, 2)) -> its outline as seen by the rig: the
    visible part of the boundary, projected and resampled into an (n, 2) normalized contour by
    rasterising it like the labels (perception.contour). Returns a ContourResult.

    A helper for tests and for drawing planned corridors back into the image.
    """
    from perception.contour import canonical_contour, rasterize_ego_polygons

    poly = polygon_ego if isinstance(polygon_ego, Polygon) else Polygon(np.asarray(polygon_ego))
    mask = rasterize_ego_polygons(rig, [polygon_exterior(poly)])
    return canonical_contour(mask, n)
