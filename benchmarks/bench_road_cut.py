"""Would a road mask keep ContourDiff's corridors on the road? The upper bound, with the true mask.

    python benchmarks/bench_road_cut.py [--command turn_right] [--seeds 9000:9010] [--no-cut]

Runs closed-loop ContourDiff episodes (the shipped checkpoint, the default planner) where every
sampled contour is first intersected with the simulator's own road mask of the frame (the front
camera's `road_mask`, dilated by 1 px; the part nearest the ego, made canonical again) and only
then handed to the planner. A learned road head could at best match this. `--no-cut` runs the
same episodes without the intersection. Prints one JSON object: the settings, the counts
(episodes, collisions, off-road, successes) and one row per episode (outcome, off-road steps).
"""
from __future__ import annotations

import argparse
import json

import cv2
import numpy as np

from closed_loop.planners import ContourDiffPlanner
from closed_loop.run import EpisodeConfig, run_episode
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


class RoadCutPlanner(ContourDiffPlanner):
    """ContourDiff whose samples are cut to the frame's true road mask before planning."""

    def _act(self, env, frame):
        self._road = None if frame is None else frame.road_mask
        return super()._act(env, frame)

    def _source(self, image, command):
        out = super()._source(image, command)
        c, om = out if isinstance(out, tuple) else (out, None)
        if getattr(self, "_road", None) is not None:
            c = cut_to_road(c, self._road)
        return (c, om) if om is not None else c


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--command", default="turn_right")
    ap.add_argument("--seeds", default="9000:9010", help="A:B")
    ap.add_argument("--no-cut", action="store_true")
    a = ap.parse_args(argv)
    lo, hi = (int(x) for x in a.seeds.split(":"))
    rows = []
    for s in range(lo, hi):
        pl = ContourDiffPlanner() if a.no_cut else RoadCutPlanner()
        rec = run_episode(EpisodeConfig(command=a.command, seed=s, planner="contourdiff"), pl)
        rows.append({"seed": s, "outcome": rec["outcome"], "collision": bool(rec["collision"]),
                     "offroad": bool(rec["offroad"]), "offroad_steps": int(rec["offroad_steps"])})
    print(json.dumps({"command": a.command, "seeds": a.seeds, "cut_to_true_road": not a.no_cut,
                      "episodes": len(rows), "collisions": sum(r["collision"] for r in rows),
                      "offroad": sum(r["offroad"] for r in rows),
                      "successes": sum(r["outcome"] == "success" for r in rows), "per_episode": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
