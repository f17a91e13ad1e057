"""corridor_planner: corridors back-projected to the ground, mode selection, a kinematic-bicycle MPC.

Frames: the ego frame (ISO 8855: x forward, y left, yaw CCW positive), metres, seconds, radians;
contours in normalized coordinates of the stitched rig image (DESIGN.md). Never imports the
simulator. Entry points: `CorridorPlanner` (stateful), `plan(image, command, speed=...)`.
"""
from corridor_planner.backproject import BackprojectConfig, GroundPolygon, backproject_contour
from corridor_planner.corridor import Corridor, CorridorConfig, build_corridor
from corridor_planner.modes import Manoeuvre, ManoeuvreConfig, ModeSelector, SelectorConfig, classify_manoeuvre
from corridor_planner.mpc import MPC, MPCConfig, MPCResult, footprint_violation, to_highway_env_action
from corridor_planner.obstacle_stop import ObstacleStopConfig, obstacle_stop_lengths
from corridor_planner.planner import Candidate, CorridorPlanner, Plan, PlannerConfig, default_planner, plan

__all__ = [
    "BackprojectConfig", "GroundPolygon", "backproject_contour",
    "Corridor", "CorridorConfig", "build_corridor",
    "Manoeuvre", "ManoeuvreConfig", "ModeSelector", "SelectorConfig", "classify_manoeuvre",
    "MPC", "MPCConfig", "MPCResult", "footprint_violation", "to_highway_env_action",
    "ObstacleStopConfig", "obstacle_stop_lengths",
    "Candidate", "CorridorPlanner", "Plan", "PlannerConfig", "default_planner", "plan",
]
