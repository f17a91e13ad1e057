"""A perspective front camera rendered from highway-env's world (highway-env has none).

The ground is ray-cast: every pixel of the rig whose ray hits the ground plane within range has a
fixed ground point in the ego frame (the rig is rigid), moved each frame to the world and looked up
in a raster of the road network (road, lane markings by line type, off-road ground). Pixels above
the horizon or past the range are sky/haze. Other vehicles are solid 3-D boxes drawn far to near
with back-face culling and near-plane clipping, which also writes an id buffer (the obstacle mask
and each obstacle's image box come from it).

Frames: the road raster is in the ISO world frame (closed_loop.frames); geometry handed back is in
the ego frame (x forward, y left, m) and in stitched-image pixels (u right, v down).
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np

from closed_loop.frames import sim_to_world, vehicle_world_pose
from perception.camera import NEAR_PLANE_M, CameraRig, RigConfig, make_rig
from perception.contour import clip_polygon_near
from perception.geometry import box_corners, ego_to_world, world_to_ego

# road raster cells are bit sets: ROAD (road surface), MARKING (paint; the road mask ignores it)
GROUND, ROAD, MARKING = 0, 1, 2
STRIPE_SPACING, STRIPE_LENGTH, STRIPE_WIDTH = 4.33, 3.0, 0.3  # highway-env's road/graphics.py
VEHICLE_HEIGHT = 1.5

# faces of a box from its 8 corners: 0-3 bottom (rear-right, front-right, front-left, rear-left), 4-7 top
_FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])
_FACE_SHADE = np.array([0.62, 0.80, 0.62, 0.74, 1.0])


@dataclass
class AppearanceConfig:
    """Appearance randomisation for training (off unless `randomize`). Seeded by `FrontCamera.reset`."""

    randomize: bool = False
    brightness: tuple[float, float] = (0.6, 1.3)
    tint: float = 0.12  # per-channel multiplicative tint, +-
    fog_per_m: tuple[float, float] = (0.0, 0.02)
    noise_sigma: tuple[float, float] = (0.0, 6.0)  # sensor noise, intensity units
    road_grey: tuple[float, float] = (65.0, 135.0)


@dataclass
class FrontCameraConfig:
    rig: RigConfig = field(default_factory=RigConfig)
    raster_res_m: float = 0.1
    window_half_m: float = 200.0  # half size of the road raster window around the ego
    recentre_m: float = 50.0  # rebuild the window once the ego is this far from its centre
    max_ground_range_m: float = 150.0
    render_range_m: float = 150.0  # vehicles farther than this are not drawn
    vehicle_height_m: float = VEHICLE_HEIGHT
    appearance: AppearanceConfig = field(default_factory=AppearanceConfig)

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class CameraFrame:
    """One rendered frame. Pixels are stitched-image pixels; footprints are ego frame, m."""

    image: np.ndarray  # (H, W, 3) uint8 RGB
    road_mask: np.ndarray  # (H, W) bool: the ground seen through the pixel is road (vehicles ignored)
    obstacle_mask: np.ndarray  # (H, W) bool: a vehicle is visible in the pixel
    vehicle_ids: np.ndarray  # (M,) int: index of each nearby vehicle in road.vehicles
    footprints: np.ndarray  # (M, 4, 2) ego-frame corners of each nearby vehicle, m
    boxes: np.ndarray  # (M, 4) float: u0, v0, u1, v1 of its visible pixels (inclusive), NaN if hidden
    visible_px: np.ndarray  # (M,) int: visible pixel count


def lane_polygons(road_network, step_m: float = 2.0) -> list[tuple[np.ndarray, int]]:
    """Polygons of the road surface and of the lane markings, ISO world frame, m: [(poly (K, 2), class)].

    Lanes are sampled along their length (straight lanes with few points); markings follow each
    lane's line types (striped: 3 m dashes every 4.33 m; continuous: one strip), 0.3 m wide.
    """
    from highway_env.road.lane import LineType, StraightLane, SineLane

    out: list[tuple[np.ndarray, int]] = []
    for _from, tos in road_network.graph.items():
        for _to, lanes in tos.items():
            for lane in lanes:
                L = float(lane.length)
                straight = isinstance(lane, StraightLane) and not isinstance(lane, SineLane)
                n = max(2, int(math.ceil(L / (50.0 if straight else step_m))) + 1)
                s = np.linspace(0.0, L, n)
                w = np.array([lane.width_at(si) for si in s])
                left = np.array([lane.position(si, -wi / 2) for si, wi in zip(s, w)])
                right = np.array([lane.position(si, wi / 2) for si, wi in zip(s, w)])
                out.append((sim_to_world(np.concatenate([left, right[::-1]])), ROAD))
                for side in (0, 1):
                    lt = lane.line_types[side]
                    if lt == LineType.NONE:
                        continue
                    if lt == LineType.STRIPED:
                        starts = np.arange(0.0, L, STRIPE_SPACING)
                        ends = np.minimum(starts + STRIPE_LENGTH, L)
                    else:
                        starts, ends = np.array([0.0]), np.array([L])
                    for a, b in zip(starts, ends):
                        if b - a < 0.2:
                            continue
                        m = 2 if straight else max(2, int(math.ceil((b - a) / step_m)) + 1)
                        ss = np.linspace(a, b, m)
                        lat = np.array([(side - 0.5) * lane.width_at(si) for si in ss])
                        p0 = np.array([lane.position(si, li - STRIPE_WIDTH / 2) for si, li in zip(ss, lat)])
                        p1 = np.array([lane.position(si, li + STRIPE_WIDTH / 2) for si, li in zip(ss, lat)])
                        out.append((sim_to_world(np.concatenate([p0, p1[::-1]])), MARKING))
    return out


class RoadRaster:
    """A raster of the road network in a window around a point, world frame: each cell is a bit set of
    ROAD (the lanes' surface) and MARKING (lane lines, centred on lane edges, so they may overhang)."""

    def __init__(self, polygons: list[tuple[np.ndarray, int]], res_m: float, half_m: float):
        self.polygons = polygons
        self.bboxes = np.array([[p[:, 0].min(), p[:, 1].min(), p[:, 0].max(), p[:, 1].max()] for p, _ in polygons]) \
            if polygons else np.zeros((0, 4))
        self.res, self.half = res_m, half_m
        n = int(round(2 * half_m / res_m))
        self.grid = np.zeros((n, n), np.uint8)
        self.origin = np.array([np.inf, np.inf])
        self.centre = np.array([np.inf, np.inf])

    def ensure(self, centre_world: np.ndarray, recentre_m: float) -> None:
        if np.linalg.norm(centre_world - self.centre) <= recentre_m:
            return
        self.centre = np.asarray(centre_world, dtype=np.float64).copy()
        self.origin = self.centre - self.half
        self.grid[:] = GROUND
        x0, y0 = self.origin
        x1, y1 = self.origin + 2 * self.half
        b = self.bboxes
        sel = np.nonzero((b[:, 2] >= x0) & (b[:, 0] <= x1) & (b[:, 3] >= y0) & (b[:, 1] <= y1))[0]
        layer = np.zeros_like(self.grid)
        for cls in (ROAD, MARKING):
            layer[:] = 0
            for i in sel:
                if self.polygons[i][1] == cls:
                    p = np.rint((self.polygons[i][0] - self.origin) / self.res * 16).astype(np.int32)
                    cv2.fillPoly(layer, [p], 1, lineType=cv2.LINE_8, shift=4)
            self.grid |= layer * np.uint8(cls)

    def lookup(self, points_world: np.ndarray) -> np.ndarray:
        """(N, 2) world m -> (N,) cell bit sets; GROUND outside the window."""
        ij = np.rint((points_world - self.origin) / self.res).astype(np.int64)  # cell i is centred at i
        n = self.grid.shape[0]
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < n) & (ij[:, 1] >= 0) & (ij[:, 1] < n)
        out = np.zeros(len(points_world), np.uint8)
        out[ok] = self.grid[ij[ok, 1], ij[ok, 0]]
        return out


class FrontCamera:
    """Renders the rig's stitched image from the ego's pose in a highway-env road.

    Usage: `cam = FrontCamera(cfg); cam.reset(env.unwrapped.road, seed); frame = cam.render(road, ego)`.
    """

    def __init__(self, config: FrontCameraConfig | None = None):
        self.config = config or FrontCameraConfig()
        self.rig: CameraRig = make_rig(self.config.rig)
        H, W = self.rig.height, self.rig.width
        self.H, self.W = H, W
        # per-pixel ground points (ego frame) of the rig
        vv, uu = np.mgrid[0:H, 0:W]
        px = np.stack([uu.ravel(), vv.ravel()], 1).astype(np.float64)
        g, ok = self.rig.backproject(px, max_range=self.config.max_ground_range_m)
        self.ground_idx = np.nonzero(ok)[0]
        self.ground_xy = g[ok]
        cam_xy = np.array([self.config.rig.mount_x, 0.0])
        self.ground_dist = np.linalg.norm(self.ground_xy - cam_xy, axis=1)
        self.sky_idx = np.nonzero(~ok)[0]
        self._sky_rows = vv.ravel()[self.sky_idx]
        tex_rng = np.random.default_rng(12345)
        self._texture = tex_rng.normal(0.0, 1.0, (256, 256)).astype(np.float32)
        self.raster: RoadRaster | None = None
        self._road_network = None
        self.reset_appearance(None)

    # ------------------------------------------------------------------------------------------
    def reset(self, road, seed: int | None = None) -> None:
        """Prepare for a new episode on `road` (builds the road polygons) and draw its appearance."""
        self._road_network = road.network
        c = self.config
        self.raster = RoadRaster(lane_polygons(road.network), c.raster_res_m, c.window_half_m)
        self.reset_appearance(seed)

    def reset_appearance(self, seed: int | None) -> None:
        a = self.config.appearance
        self._rng = np.random.default_rng(seed)
        pal = {
            GROUND: np.array([86.0, 118.0, 64.0]),
            ROAD: np.array([100.0, 100.0, 104.0]),
            MARKING: np.array([225.0, 225.0, 220.0]),
        }
        sky_top, sky_bottom = np.array([110.0, 160.0, 225.0]), np.array([200.0, 215.0, 235.0])
        self._gain = np.ones(3)
        self._fog = 0.004
        self._noise = 0.0
        self._vehicle_palette_seed = 7
        if a.randomize:
            r = self._rng
            grounds = [np.array([86.0, 118.0, 64.0]), np.array([140.0, 125.0, 90.0]), np.array([105.0, 100.0, 80.0]),
                       np.array([170.0, 160.0, 130.0]), np.array([60.0, 90.0, 50.0])]
            pal[GROUND] = grounds[r.integers(len(grounds))] * r.uniform(0.8, 1.2, 3)
            grey = r.uniform(*a.road_grey)
            pal[ROAD] = grey * r.uniform(0.93, 1.07, 3)
            pal[MARKING] = np.array([230.0, 230.0, 225.0]) if r.random() < 0.8 else np.array([230.0, 200.0, 90.0])
            pal[MARKING] = pal[MARKING] * r.uniform(0.8, 1.05)
            sky_top = np.array([110.0, 160.0, 225.0]) * r.uniform(0.6, 1.15, 3)
            sky_bottom = np.clip(sky_top + r.uniform(20, 90), 0, 255)
            self._gain = r.uniform(*a.brightness) * (1.0 + r.uniform(-a.tint, a.tint, 3))
            self._fog = r.uniform(*a.fog_per_m)
            self._noise = r.uniform(*a.noise_sigma)
            self._vehicle_palette_seed = int(r.integers(1 << 30))
        self._palette = np.stack([pal[GROUND], pal[ROAD], pal[MARKING]]).astype(np.float32)
        rows = np.arange(self.H, dtype=np.float32)[:, None] / max(self.H - 1, 1)
        self._sky = (sky_top[None] * (1 - rows) + sky_bottom[None] * rows).astype(np.float32)  # (H, 3)
        self._haze = sky_bottom.astype(np.float32)
        fog = 1.0 - np.exp(-self._fog * self.ground_dist)
        fog = np.maximum(fog, np.clip((self.ground_dist - 0.75 * self.config.max_ground_range_m)
                                      / (0.25 * self.config.max_ground_range_m), 0, 1))
        self._ground_fog = fog.astype(np.float32)[:, None]

    def vehicle_colour(self, index: int) -> np.ndarray:
        rng = np.random.default_rng((self._vehicle_palette_seed, index))
        base = np.array([[200, 30, 30], [30, 60, 190], [230, 230, 230], [40, 40, 40], [200, 180, 40],
                         [30, 140, 60], [150, 150, 160], [120, 60, 30]], np.float32)
        return base[rng.integers(len(base))] * rng.uniform(0.8, 1.1)

    # ------------------------------------------------------------------------------------------
    def render(self, road, ego) -> CameraFrame:
        """Render the rig's view from `ego` (a highway-env vehicle) among `road.vehicles`."""
        if self.raster is None or road.network is not self._road_network:
            self.reset(road, None)
        c = self.config
        pose = vehicle_world_pose(ego)
        H, W = self.H, self.W
        # ground
        gw = ego_to_world(self.ground_xy, pose)
        self.raster.ensure(pose[:2], c.recentre_m)
        cls = self.raster.lookup(gw)
        cell = np.floor(gw / c.raster_res_m).astype(np.int64) & 255
        tex = self._texture[cell[:, 1], cell[:, 0]][:, None]
        col = self._palette[np.where(cls & MARKING, MARKING, cls & ROAD)] * (1.0 + 0.06 * tex)
        col = col * (1 - self._ground_fog) + self._haze * self._ground_fog
        img = np.empty((H * W, 3), np.float32)
        img[self.ground_idx] = col
        img[self.sky_idx] = self._sky[self._sky_rows]
        img = img.reshape(H, W, 3)
        road_mask = np.zeros(H * W, bool)
        road_mask[self.ground_idx] = (cls & ROAD) != 0
        road_mask = road_mask.reshape(H, W)

        # vehicles
        ids, poses = [], []
        for i, v in enumerate(road.vehicles):
            if v is ego:
                continue
            p = vehicle_world_pose(v)
            if np.hypot(*(p[:2] - pose[:2])) <= c.render_range_m:
                ids.append(i)
                poses.append(p)
        M = len(ids)
        footprints = np.zeros((M, 4, 2))
        idbuf = np.zeros((H, W), np.int32)
        if M:
            rel = np.array(poses)
            rel_xy = world_to_ego(rel[:, :2], pose)
            rel_yaw = rel[:, 2] - pose[2]
            lens = np.array([road.vehicles[i].LENGTH for i in ids])
            wids = np.array([road.vehicles[i].WIDTH for i in ids])
            footprints = box_corners(np.concatenate([rel_xy, rel_yaw[:, None]], 1), lens, wids)
            self._draw_vehicles(img, idbuf, footprints, ids)
        obstacle_mask = idbuf > 0
        boxes = np.full((M, 4), np.nan)
        visible = np.zeros(M, np.int64)
        if M and obstacle_mask.any():
            vv, uu = np.nonzero(obstacle_mask)
            lab = idbuf[vv, uu] - 1
            visible = np.bincount(lab, minlength=M)
            for arr, fn, j in ((uu, np.minimum, 0), (vv, np.minimum, 1), (uu, np.maximum, 2), (vv, np.maximum, 3)):
                init = np.full(M, np.inf if fn is np.minimum else -np.inf)
                fn.at(init, lab, arr.astype(np.float64))
                boxes[:, j] = init
            boxes[visible == 0] = np.nan

        img = img * self._gain
        if self._noise > 0:
            img = img + self._rng.normal(0.0, self._noise, img.shape).astype(np.float32)
        image = np.clip(img, 0, 255).astype(np.uint8)
        return CameraFrame(image, road_mask, obstacle_mask, np.array(ids, np.int64), footprints, boxes, visible)

    def _draw_vehicles(self, img: np.ndarray, idbuf: np.ndarray, footprints: np.ndarray, ids: list[int]) -> None:
        """Draw boxes far to near into img/idbuf (stitched), per camera with near-plane clipping."""
        h = self.config.vehicle_height_m
        M = len(footprints)
        corners = np.concatenate([np.concatenate([footprints, np.zeros((M, 4, 1))], 2),
                                  np.concatenate([footprints, np.full((M, 4, 1), h)], 2)], 1)  # (M, 8, 3)
        centres = corners.mean(1)
        face_c = corners[:, _FACES].mean(2)  # (M, 5, 3)
        fwd = footprints[:, 1] - footprints[:, 0]
        fwd /= np.linalg.norm(fwd, axis=1, keepdims=True)
        left = np.stack([-fwd[:, 1], fwd[:, 0]], 1)
        z0 = np.zeros(M)
        normals = np.stack([np.c_[-left, z0], np.c_[fwd, z0], np.c_[left, z0], np.c_[-fwd, z0],
                            np.tile([0.0, 0.0, 1.0], (M, 1))], 1)  # (M, 5, 3)
        colours = [self.vehicle_colour(i) for i in ids]
        for cam, off in zip(self.rig.cameras, self.rig.offsets):
            k = cam.intrinsics
            sub = np.ascontiguousarray(img[:, off:off + k.width])
            subid = np.ascontiguousarray(idbuf[:, off:off + k.width])
            cpos = cam.position
            pc = cam.ego_to_camera(corners.reshape(-1, 3)).reshape(M, 8, 3)
            dist = np.linalg.norm(centres - cpos, axis=1)
            for m in np.argsort(-dist):
                z = pc[m, :, 2]
                if (z <= NEAR_PLANE_M).all():
                    continue
                if (z > NEAR_PLANE_M).all():
                    px = cam.camera_to_pixels(pc[m])
                    if (px[:, 0] < -0.5).all() or (px[:, 0] > k.width - 0.5).all() or (px[:, 1] < -0.5).all() \
                            or (px[:, 1] > k.height - 0.5).all():
                        continue
                vis = np.einsum("fi,fi->f", normals[m], cpos - face_c[m]) > 0
                for f in np.nonzero(vis)[0]:
                    poly = clip_polygon_near(pc[m, _FACES[f]])
                    if len(poly) < 3:
                        continue
                    q = np.rint(cam.camera_to_pixels(poly) * 16).astype(np.int32).clip(-(1 << 26), 1 << 26)
                    cv2.fillConvexPoly(sub, q, (colours[m] * _FACE_SHADE[f]).tolist(), lineType=cv2.LINE_8, shift=4)
                    cv2.fillConvexPoly(subid, q, int(m) + 1, lineType=cv2.LINE_8, shift=4)
            img[:, off:off + k.width] = sub
            idbuf[:, off:off + k.width] = subid
