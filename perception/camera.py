"""Pinhole cameras mounted on the ego vehicle, and rigs of cameras stitched side by side.

Frames (DESIGN.md):
- ego frame (ISO 8855): x forward, y left, z up, metres; origin at the vehicle centre on the ground.
- camera frame (OpenCV): x right, y down, z along the optical axis.
- image: pixel (u, v), u right, v down, pixel centres at integers. A rig stitches its cameras
  left to right into one image of width sum(W_i) and common height H.
A camera's mount gives its position in the ego frame (m) and its yaw (left positive), pitch
(down positive) and roll (rad): R_body = Rz(yaw) @ Ry(pitch) @ Rx(roll), applied to a body that
looks along ego +x.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from functools import cached_property

import numba
import numpy as np

# rows: camera x (right), y (down), z (forward) expressed in the body (ISO) frame
_BODY_TO_CAM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
NEAR_PLANE_M = 0.05


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels (OpenCV convention, pixel centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @classmethod
    def from_fov(cls, width: int, height: int, hfov_deg: float) -> "Intrinsics":
        """Square pixels, principal point at the image centre ((W-1)/2, (H-1)/2)."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        if not 0.0 < hfov_deg < 180.0:
            raise ValueError(f"horizontal field of view must be in (0, 180) degrees, got {hfov_deg}")
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(int(width), int(height), f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1]], dtype=np.float64)


@dataclass(frozen=True)
class Mount:
    """Camera pose on the vehicle: position (m, ego frame), yaw/pitch/roll (rad; yaw left +, pitch down +)."""

    x: float = 0.0
    y: float = 0.0
    z: float = 1.5
    yaw: float = 0.0
    pitch: float = 0.0
    roll: float = 0.0


@dataclass(frozen=True)
class PinholeCamera:
    intrinsics: Intrinsics
    mount: Mount = field(default_factory=Mount)
    name: str = "front"

    # ---- extrinsics -------------------------------------------------------------------------
    @property
    def R_body(self) -> np.ndarray:
        """(3, 3) rotation of the camera body (ISO axes) in the ego frame."""
        m = self.mount
        return _rot_z(m.yaw) @ _rot_y(m.pitch) @ _rot_x(m.roll)

    @property
    def R_cam_from_ego(self) -> np.ndarray:
        return _BODY_TO_CAM @ self.R_body.T

    @property
    def position(self) -> np.ndarray:
        return np.array([self.mount.x, self.mount.y, self.mount.z], dtype=np.float64)

    def ego_to_camera(self, points_ego: np.ndarray) -> np.ndarray:
        """points_ego: (..., 3) m (or (..., 2) on the ground, z = 0) -> (..., 3) m, camera frame."""
        p = _as_points3(points_ego)
        return (p - self.position) @ self.R_cam_from_ego.T

    def camera_to_pixels(self, points_cam: np.ndarray) -> np.ndarray:
        """points_cam: (..., 3) m with z > 0 -> (..., 2) pixels (no validity check)."""
        k = self.intrinsics
        z = points_cam[..., 2]
        return np.stack([k.fx * points_cam[..., 0] / z + k.cx, k.fy * points_cam[..., 1] / z + k.cy], -1)

    def in_image(self, pixels: np.ndarray) -> np.ndarray:
        """(..., 2) pixels -> bool, inside [-0.5, W-0.5) x [-0.5, H-0.5)."""
        k = self.intrinsics
        u, v = pixels[..., 0], pixels[..., 1]
        return (u >= -0.5) & (u < k.width - 0.5) & (v >= -0.5) & (v < k.height - 0.5)

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points_ego: (N, 3) or (N, 2) m, ego frame -> (pixels (N, 2), valid (N,) bool).

        Invalid: behind the camera (z_cam <= near plane) or outside the image. Pixels of points
        behind the camera are NaN.
        """
        pc = self.ego_to_camera(points_ego)
        front = pc[..., 2] > NEAR_PLANE_M
        with np.errstate(divide="ignore", invalid="ignore"):
            px = self.camera_to_pixels(pc)
        px = np.where(front[..., None], px, np.nan)
        return px, front & self.in_image(np.nan_to_num(px, nan=-1e9))

    def rays_ego(self, pixels: np.ndarray) -> np.ndarray:
        """pixels: (..., 2) -> (..., 3) unit ray directions in the ego frame."""
        k = self.intrinsics
        px = np.asarray(pixels, dtype=np.float64)
        d_cam = np.stack([(px[..., 0] - k.cx) / k.fx, (px[..., 1] - k.cy) / k.fy, np.ones(px.shape[:-1])], -1)
        d = d_cam @ self.R_cam_from_ego  # (R^T d)^T
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def backproject(self, pixels: np.ndarray, max_range: float = 80.0,
                    clip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """pixels: (N, 2) -> (points_ego (N, 2) m on the ground plane z = 0, valid (N,) bool).

        Invalid: the ray does not hit the ground in front of the camera (at or above the horizon)
        or hits it farther than max_range (m, horizontal distance from the camera). With
        clip=False invalid points are NaN; with clip=True they are moved along the ray's
        horizontal direction to max_range (the pixel's azimuth is kept), valid stays False.
        """
        d = self.rays_ego(pixels)
        c = self.position
        dz = d[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            s = np.where(dz < -1e-9, -c[2] / dz, np.inf)
        horiz = np.linalg.norm(d[..., :2], axis=-1)
        with np.errstate(invalid="ignore"):
            hit = c[:2] + s[..., None] * d[..., :2]
            rng = s * horiz
        valid = np.isfinite(s) & (rng <= max_range)
        if clip:
            with np.errstate(divide="ignore", invalid="ignore"):
                far = c[:2] + max_range * d[..., :2] / horiz[..., None]
            out = np.where(valid[..., None], hit, far)
        else:
            out = np.where(valid[..., None], hit, np.nan)
        return out, valid

    def to_dict(self) -> dict:
        return {"name": self.name, "intrinsics": asdict(self.intrinsics), "mount": asdict(self.mount)}

    @classmethod
    def from_dict(cls, d: dict) -> "PinholeCamera":
        return cls(Intrinsics(**d["intrinsics"]), Mount(**d["mount"]), d.get("name", "camera"))


@numba.njit("float64[:, :](float64[:, :], int64[:], float64[:, :])", cache=True)
def _camera_rays(px, idx, intr):
    """Stitched pixels (N, 2) of camera idx (N,) -> un-normalised ray directions (N, 3) in that
    camera's frame ((u - offset - cx) / fx, (v - cy) / fy, 1); intr rows: fx, fy, cx, cy, offset."""
    n = px.shape[0]
    d = np.empty((n, 3))
    for q in range(n):
        k = intr[idx[q]]
        d[q, 0] = ((px[q, 0] - k[4]) - k[2]) / k[0]
        d[q, 1] = (px[q, 1] - k[3]) / k[1]
        d[q, 2] = 1.0
    return d


@numba.njit("Tuple((float64[:, :], boolean[:]))(float64[:, :], int64[:], float64[:, :], float64, boolean)",
            cache=True)
def _ground_hits(d, idx, pos, max_range, clip):
    """Ego-frame ray directions d (N, 3) (not yet unit) from the camera positions pos[idx] ->
    (ground points (N, 2), valid (N,)): PinholeCamera.backproject's steps in its order of operations."""
    n = d.shape[0]
    out = np.empty((n, 2))
    valid = np.zeros(n, dtype=np.bool_)
    for q in range(n):
        nrm = math.sqrt(d[q, 0] * d[q, 0] + d[q, 1] * d[q, 1] + d[q, 2] * d[q, 2])
        dx, dy, dz = d[q, 0] / nrm, d[q, 1] / nrm, d[q, 2] / nrm
        c = pos[idx[q]]
        s = -c[2] / dz if dz < -1e-9 else np.inf
        horiz = math.sqrt(dx * dx + dy * dy)
        ok = math.isfinite(s) and s * horiz <= max_range
        valid[q] = ok
        if ok:
            out[q, 0], out[q, 1] = c[0] + s * dx, c[1] + s * dy
        elif clip:
            out[q, 0], out[q, 1] = c[0] + max_range * dx / horiz, c[1] + max_range * dy / horiz
        else:
            out[q, 0], out[q, 1] = np.nan, np.nan
    return out, valid


def _as_points3(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] not in (2, 3):
        raise ValueError(f"points must have shape (..., 2) or (..., 3), got {p.shape}")
    if p.shape[-1] == 2:
        p = np.concatenate([p, np.zeros(p.shape[:-1] + (1,))], -1)
    return p


@dataclass(frozen=True)
class CameraRig:
    """Cameras stitched left to right into one image (same height)."""

    cameras: tuple[PinholeCamera, ...]

    def __post_init__(self):
        if not self.cameras:
            raise ValueError("a rig needs at least one camera")
        hs = {c.intrinsics.height for c in self.cameras}
        if len(hs) != 1:
            raise ValueError(f"all cameras of a rig must have the same height, got {sorted(hs)}")

    @property
    def height(self) -> int:
        return self.cameras[0].intrinsics.height

    @property
    def width(self) -> int:
        return sum(c.intrinsics.width for c in self.cameras)

    @property
    def offsets(self) -> np.ndarray:
        """u offset of each camera in the stitched image."""
        return np.cumsum([0] + [c.intrinsics.width for c in self.cameras])[:-1]

    def camera_index(self, u: np.ndarray) -> np.ndarray:
        """Stitched column u (pixels) -> index of the camera that owns it."""
        edges = np.cumsum([c.intrinsics.width for c in self.cameras])
        return np.clip(np.searchsorted(edges - 0.5, np.asarray(u), side="right"), 0, len(self.cameras) - 1)

    def project(self, points_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """points_ego: (N, 3) or (N, 2) m -> (pixels (N, 2) in the stitched image, valid (N,)).

        A point seen by several cameras takes the camera whose optical axis is closest to it.
        Points seen by none are NaN with valid False.
        """
        p = _as_points3(points_ego).reshape(-1, 3)
        best = np.full(len(p), -np.inf)
        out = np.full((len(p), 2), np.nan)
        valid = np.zeros(len(p), dtype=bool)
        for cam, off in zip(self.cameras, self.offsets):
            px, ok = cam.project(p)
            pc = cam.ego_to_camera(p)
            with np.errstate(divide="ignore", invalid="ignore"):
                score = pc[:, 2] / np.linalg.norm(pc, axis=1)
            take = ok & (score > best)
            out[take] = px[take] + [off, 0.0]
            best[take] = score[take]
            valid |= ok
        return out, valid

    @cached_property
    def _backproject_data(self):
        """Per camera: (fx, fy, cx, cy, u offset), R_cam_from_ego (3, 3) and the position (3,)."""
        intr = np.array([[c.intrinsics.fx, c.intrinsics.fy, c.intrinsics.cx, c.intrinsics.cy, float(off)]
                         for c, off in zip(self.cameras, self.offsets)])
        return intr, [c.R_cam_from_ego for c in self.cameras], np.array([c.position for c in self.cameras])

    def backproject(self, pixels: np.ndarray, max_range: float = 80.0,
                    clip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """pixels: (N, 2) in the stitched image -> (points_ego (N, 2) m on the ground, valid (N,)).

        See PinholeCamera.backproject for validity and clipping. The same maths as the cameras'
        own backproject, bit for bit (the rotation of each camera's rays stays one numpy product
        over that camera's pixels); the per-pixel steps before and after it run compiled.
        """
        px = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2)
        idx = self.camera_index(px[:, 0])
        intr, rots, pos = self._backproject_data
        d_cam = _camera_rays(px, idx, intr)
        d = np.empty_like(d_cam)
        for i, R in enumerate(rots):
            sel = idx == i
            if sel.any():
                d[sel] = d_cam[sel] @ R
        return _ground_hits(d, idx, pos, float(max_range), bool(clip))

    def to_dict(self) -> dict:
        return {"cameras": [c.to_dict() for c in self.cameras]}

    @classmethod
    def from_dict(cls, d: dict) -> "CameraRig":
        return cls(tuple(PinholeCamera.from_dict(c) for c in d["cameras"]))


@dataclass(frozen=True)
class RigConfig:
    """The default rig: three cameras at yaws +60, 0, -60 deg (left, front, right), ~180 deg in all."""

    width: int = 128
    height: int = 96
    hfov_deg: float = 60.0
    yaws_deg: tuple[float, ...] = (60.0, 0.0, -60.0)
    mount_x: float = 0.0
    mount_z: float = 1.8
    pitch_deg: float = 8.0


def make_rig(cfg: RigConfig = RigConfig()) -> CameraRig:
    names = {60.0: "left", 0.0: "front", -60.0: "right"}
    intr = Intrinsics.from_fov(cfg.width, cfg.height, cfg.hfov_deg)
    cams = tuple(
        PinholeCamera(intr, Mount(cfg.mount_x, 0.0, cfg.mount_z, math.radians(y), math.radians(cfg.pitch_deg), 0.0),
                      names.get(float(y), f"yaw{y:+.0f}"))
        for y in cfg.yaws_deg)
    return CameraRig(cams)


def default_rig() -> CameraRig:
    return make_rig(RigConfig())


def carla_camera(yaw_deg: float = 0.0) -> PinholeCamera:
    """The paper's CARLA camera (reference/carla_frames/README.md): 256x288 (WxH), 60 deg, 2.5 m, level."""
    return PinholeCamera(Intrinsics.from_fov(256, 288, 60.0), Mount(0.0, 0.0, 2.5, math.radians(yaw_deg), 0.0, 0.0),
                         f"carla{yaw_deg:+.0f}")
