"""Front-camera rendering speed at the default rig size, intersection and highway scenes, one thread.

    python benchmarks/bench_camera.py [--frames 300]

Prints one JSON object: fps overall and per scene, the image size and the renderer config.
"""
from __future__ import annotations

import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402,F401
import numpy as np  # noqa: E402

from closed_loop.front_camera import AppearanceConfig, FrontCamera, FrontCameraConfig  # noqa: E402


def bench(env_id: str, frames: int, randomize: bool) -> dict:
    env = gym.make(env_id, config={"action": {"type": "ContinuousAction"}, "observation": {"type": "Kinematics"},
                                   "policy_frequency": 10, "simulation_frequency": 10})
    env.reset(seed=0)
    u = env.unwrapped
    cam = FrontCamera(FrontCameraConfig(appearance=AppearanceConfig(randomize=randomize)))
    cam.reset(u.road, seed=0)
    times, n_vis = [], []
    for i in range(frames):
        if i % 10 == 0:  # move the scene on a little, as an episode would
            env.step(np.array([0.1, 0.0]))
        t0 = time.perf_counter()
        f = cam.render(u.road, u.vehicle)
        times.append(time.perf_counter() - t0)
        n_vis.append(int((f.visible_px > 0).sum()))
    t = np.array(times)
    return {"fps": float(1.0 / t.mean()), "ms_median": float(np.median(t) * 1e3), "ms_p95": float(np.percentile(t, 95) * 1e3),
            "mean_visible_vehicles": float(np.mean(n_vis)), "frames": frames}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--randomize", action="store_true", help="appearance randomisation on (training setting)")
    args = ap.parse_args()
    scenes = {name: bench(env_id, args.frames, args.randomize)
              for name, env_id in (("intersection", "intersection-v0"), ("highway", "highway-v0"))}
    cfg = FrontCameraConfig(appearance=AppearanceConfig(randomize=args.randomize))
    cam = FrontCamera(cfg)
    fps = 1.0 / np.mean([1.0 / s["fps"] for s in scenes.values()])
    print(json.dumps({"benchmark": "camera", "fps": float(fps), "scenes": scenes,
                      "image_hw": [cam.H, cam.W], "threads": 1, "config": cfg.to_dict()}, sort_keys=True))


if __name__ == "__main__":
    main()
