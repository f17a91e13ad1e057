"""Ground the cameras saw outside every corridor, carried across frames by odometry.

The cameras see the ground only from about 3 m out (backproject.visible_ground), so the ground
beside the ego is filled by the blind-zone hull (backproject.add_blind_zone): the hull of the ego's
footprint and the corridor's near edge. In a tight turn that hull spans the kerb on the inside of
the turn, ground that an earlier frame saw, a few metres ahead, outside every sampled corridor.

`GroundMemory` keeps that knowledge. It holds one polygon, `blocked` (ego frame, m): ground that
was inside the cameras' seen region (shrunk by `seen_shrink_m`, within `seen_range_m`) in some
frame and outside every usable corridor of the most recent frame that saw it. Each planning call

1. moves it into the current ego frame by the odometry (dx, dy, dyaw: the current pose in the
   previous call's ego frame);
2. hands it to the back-projection, whose blind-zone fill leaves it out (the ego's own footprint
   always stays free);
3. updates it with this frame's seen region and corridors:
   `blocked = (blocked - seen) | (seen - union(corridors))`, kept within `window_m` of the ego
   (computed as `(blocked | seen) - union(corridors)`: the corridors lie within the seen ground).

Ground no frame has seen stays unknown and is filled as before. Frames are ISO 8855 ego frames
(x forward, y left, m, origin at the vehicle centre on the ground); nothing here knows a simulator.
"""
from __future__ import annotations

import functools
from dataclasses import asdict, dataclass

import numpy as np
import shapely
from shapely.geometry import Polygon, box

from perception.camera import CameraRig
from perception.geometry import world_to_ego

from .backproject import visible_ground


@dataclass(frozen=True)
class GroundMemoryConfig:
    """Settings of the blind-zone memory (metres, ego frame)."""

    enabled: bool = False
    seen_range_m: float = 12.0  # ground within this range of a camera counts as seen
    seen_shrink_m: float = 0.3  # the seen region is shrunk by this (image edges, pixel footprint)
    corridor_grow_m: float = 0.2  # each corridor is grown by this before it frees ground
    window_m: float = 10.0  # the memory is kept within this half-width box around the ego
    # where a blind-zone fill can reach: the ego's footprint to the farthest detached corridor start
    # (BackprojectConfig.max_start_gap_m) plus its band; (x from, x to, |y| max), ego frame, m
    fill_box_m: tuple[float, float, float] = (-3.0, 10.0, 10.0)
    simplify_m: float = 0.05  # simplification of the kept polygon (bounds its vertex count)

    def to_dict(self) -> dict:
        return asdict(self)


def move_to_current_frame(geom, motion) -> shapely.Geometry:
    """Geometry in the previous call's ego frame -> the current ego frame. motion: (dx, dy, dyaw),
    the current pose (m, m, rad) in the previous frame, so this is perception.geometry.world_to_ego
    with the previous frame as the world."""
    pose = np.asarray(motion, dtype=np.float64)
    return shapely.transform(geom, lambda xy: world_to_ego(xy, pose))


@functools.lru_cache(maxsize=16)
def seen_ground(rig: CameraRig, range_m: float, shrink_m: float, window_m: float):
    """The rig's seen ground (backproject.visible_ground within range_m), shrunk by shrink_m and
    clipped to the +-window_m box (ego frame, m); cached per frozen rig and settings."""
    seen = visible_ground(rig, range_m).buffer(-shrink_m)
    return seen.intersection(box(-window_m, -window_m, window_m, window_m))


class GroundMemory:
    """The blocked-ground memory of one planner (see the module docstring)."""

    def __init__(self, cfg: GroundMemoryConfig = GroundMemoryConfig()):
        self.cfg = cfg
        self.blocked: shapely.Geometry = Polygon()
        self.frames = 0  # updates since the last reset

    def reset(self):
        self.blocked = Polygon()
        self.frames = 0

    def move(self, motion) -> None:
        """Carry the memory into the current ego frame; motion None (unknown odometry) forgets it."""
        if motion is None:
            self.reset()
            return
        if not self.blocked.is_empty:
            self.blocked = move_to_current_frame(self.blocked, motion)

    def near_ego(self) -> shapely.Geometry:
        """The blocked ground where a blind-zone fill can reach (the box `fill_box_m`: x from,
        x to, |y| max, ego frame, m): what the back-projection is given."""
        if self.blocked.is_empty:
            return self.blocked
        x0, x1, y = self.cfg.fill_box_m
        return self.blocked.intersection(box(x0, -y, x1, y))

    def update(self, rig: CameraRig, corridors) -> None:
        """Fold in this frame: corridors are the usable candidates' seen ground polygons (ego frame,
        m; shapely Polygons, without the blind-zone fill). No corridor at all leaves the memory as it
        is (a frame with nothing usable says nothing about where the road is)."""
        polys = [p for p in corridors if p is not None and not p.is_empty]
        if not polys:
            return
        cfg = self.cfg
        seen = seen_ground(rig, cfg.seen_range_m, cfg.seen_shrink_m, cfg.window_m)
        free = shapely.union_all([p.buffer(cfg.corridor_grow_m) if cfg.corridor_grow_m > 0 else p for p in polys])
        window = box(-cfg.window_m, -cfg.window_m, cfg.window_m, cfg.window_m)
        # (old - seen) | (seen - free) = (old | seen) - free, as the corridors lie within the seen ground
        old = self.blocked.intersection(window) if not self.blocked.is_empty else Polygon()
        blocked = shapely.union(old, seen).difference(free)
        if cfg.simplify_m > 0:
            blocked = blocked.simplify(cfg.simplify_m, preserve_topology=True)
        if not blocked.is_valid:
            blocked = shapely.make_valid(blocked)
        self.blocked = blocked
        self.frames += 1

    def blocked_at(self, points: np.ndarray) -> np.ndarray:
        """(P,) bool: whether each ego-frame point (P, 2) m lies in the blocked ground."""
        pts = np.asarray(points, dtype=np.float64)
        if self.blocked.is_empty:
            return np.zeros(len(pts), bool)
        return shapely.contains_xy(self.blocked, pts[:, 0], pts[:, 1])
