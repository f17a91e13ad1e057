"""Would a road mask keep ContourDiff's corridors on the road? The upper bound, with the true mask.

    python benchmarks/bench_road_cut.py [--command turn_right] [--seeds 9000:9010] [--no-cut] [--road-memory]

Runs closed-loop ContourDiff episodes (the shipped checkpoint, the default planner) where every
sampled contour is first intersected with the simulator's own road mask of the frame (the front
camera's `road_mask`, dilated by 1 px; the part nearest the ego, made canonical again) and only
then handed to the planner. A learned road head could at best match this. `--no-cut` runs the
same episodes without the intersection. `--road-memory` turns the planner's ground memory on
(corridor_planner.ground_memory) and feeds it the frame's true road, back-projected, as the free
ground instead of the union of the corridors: the blind-zone fill then leaves out the off-road
ground an earlier frame saw (the upper bound of a road head used that way). Prints one JSON object: the settings, the counts
(episodes, collisions, off-road, successes) and one row per episode (outcome, off-road steps).
"""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np
import shapely
from shapely.geometry import Polygon

from closed_loop.planners import ContourDiffPlanner
from closed_loop.run import EpisodeConfig, run_episode
from corridor_planner import PlannerConfig
from corridor_planner.ground_memory import GroundMemory
from perception.contour import canonical_contour, contour_to_mask
from perception.labels import nearest_component


def cut_to_road(contours: np.ndarray, road_mask: np.ndarray) -> np.ndarray:
    """contours (K, 50, 2) normalized -> the same, each intersected with road_mask (H, W) bool
    (dilated by 1 px); a contour whose intersection has no usable contour is kept as it was."""
    road = cv2.dilate(road_mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    out = []
    for c in contours:
        m = contour_to_mask(c, *road.shape) & road
        res = canonical_contour(nearest_component(m)) if m.any() else None
        out.append(res.contour if res is not None and res.valid else c)
    return np.stack(out).astype(np.float32)


def road_ground(rig, road_mask: np.ndarray, max_range_m: float = 20.0):
    """The road mask (H, W) bool of the stitched image -> its ground region (shapely, ego frame, m):
    each outer outline (OpenCV) back-projected through the rig, clipped at max_range_m."""
    m = road_mask.astype(np.uint8)
    outlines, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    parts = []
    for o in outlines:
        px = o[:, 0, :].astype(np.float64)
        if len(px) < 3:
            continue
        g, _ = rig.backproject(px, max_range=max_range_m, clip=True)
        g = g[np.isfinite(g).all(1)]
        if len(g) >= 3:
            parts += [q for q in shapely.get_parts(shapely.make_valid(Polygon(g))) if isinstance(q, Polygon)]
    return shapely.union_all(parts) if parts else Polygon()


class RoadCutPlanner(ContourDiffPlanner):
    """ContourDiff whose samples are cut to the frame's true road mask before planning (cut=True),
    and whose ground memory learns from the true road (road_memory=True)."""

    def __init__(self, cut: bool = True, road_memory: bool = False, **kw):
        if road_memory:
            kw["planner_config"] = PlannerConfig().with_overrides(["ground_memory.enabled=true"])
        super().__init__(**kw)
        self.cut, self.road_memory = cut, road_memory
        self._road = None  # this frame's true road mask (H, W) bool
        self._road_ground = Polygon()  # ... back-projected (ego frame, m), what the memory frees

    def _reset(self, env) -> None:
        super()._reset(env)
        if self.road_memory:
            mem = self.cp.ground_memory
            mem.update = lambda rig, corridors: GroundMemory.update(mem, rig, [self._road_ground])

    def _act(self, env, frame):
        self._road = None if frame is None else frame.road_mask
        if self.road_memory and self._road is not None:
            self._road_ground = road_ground(self.rig, self._road)
        return super()._act(env, frame)

    def _source(self, image, command):
        out = super()._source(image, command)
        parts = list(out) if isinstance(out, tuple) else [out]
        if self.cut and self._road is not None:
            parts[0] = cut_to_road(parts[0], self._road)
        return tuple(parts) if isinstance(out, tuple) else parts[0]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--command", default="turn_right")
    ap.add_argument("--seeds", default="9000:9010", help="A:B[,C:D ...]")
    ap.add_argument("--no-cut", action="store_true")
    ap.add_argument("--road-memory", action="store_true")
    a = ap.parse_args(argv)
    seeds = [s for part in a.seeds.split(",") for s in range(*(int(x) for x in part.split(":")))]
    rows = []
    for s in seeds:
        pl = RoadCutPlanner(cut=not a.no_cut, road_memory=a.road_memory)
        rec = run_episode(EpisodeConfig(command=a.command, seed=s, planner="contourdiff"), pl)
        rows.append({"seed": s, "outcome": rec["outcome"], "collision": bool(rec["collision"]),
                     "offroad": bool(rec["offroad"]), "offroad_steps": int(rec["offroad_steps"])})
    print(json.dumps({"command": a.command, "seeds": a.seeds, "cut_to_true_road": not a.no_cut, "road_memory": a.road_memory,
                      "episodes": len(rows), "collisions": sum(r["collision"] for r in rows),
                      "offroad": sum(r["offroad"] for r in rows),
                      "successes": sum(r["outcome"] == "success" for r in rows), "per_episode": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
