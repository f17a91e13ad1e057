"""corridor_planner: corridors back-projected to the ground, mode selection, a kinematic-bicycle MPC.

Work in progress (issue #4)."""
