"""The blind-zone memory: ground seen outside every corridor, carried by odometry, kept out of the fill."""
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import box

from corridor_planner.backproject import BackprojectConfig, add_blind_zone, backproject_contour
from corridor_planner.corridor import build_corridor
from corridor_planner.ground_memory import GroundMemory, GroundMemoryConfig, move_to_current_frame
from corridor_planner.planner import CorridorPlanner, PlannerConfig
from corridor_planner.synthetic import path_poses
from perception.camera import default_rig
from perception.geometry import box_corners, relative_poses, world_to_ego
from perception.labels import make_label


@pytest.fixture(scope="module")
def rig():
    return default_rig()


def test_move_to_current_frame_is_the_pose_change():
    rng = np.random.default_rng(3)
    for _ in range(20):
        a = rng.uniform([-20, -20, -math.pi], [20, 20, math.pi])
        b = rng.uniform([-20, -20, -math.pi], [20, 20, math.pi])
        pts = rng.uniform(-30, 30, (7, 2))
        motion = relative_poses(b[None], a)[0]  # pose b in the frame of pose a
        moved = move_to_current_frame(shapely.multipoints(world_to_ego(pts, a)), motion)
        np.testing.assert_allclose(shapely.get_coordinates(moved), world_to_ego(pts, b), atol=1e-9)


def test_seen_ground_outside_every_corridor_is_blocked_and_unseen_ground_unknown(rig):
    mem = GroundMemory()
    mem.update(rig, [box(3.0, -2.0, 30.0, 2.0)])
    assert mem.frames == 1
    blocked = mem.blocked_at(np.array([[8.0, -5.0], [8.0, 5.0], [8.0, 0.0], [8.0, -2.1], [-1.0, -2.0], [0.0, 0.0]]))
    # seen beside the corridor: blocked; in it or within corridor_grow_m of it: free; beside the
    # car, where no camera sees: unknown (not blocked)
    assert blocked.tolist() == [True, True, False, False, False, False]
    # a frame with no usable corridor says nothing
    before = mem.blocked
    mem.update(rig, [])
    assert mem.blocked.equals(before) and mem.frames == 1
    # a later frame that sees the same ground inside a corridor frees it
    mem.update(rig, [box(3.0, -7.0, 30.0, 2.0)])
    assert mem.blocked_at(np.array([[8.0, -5.0], [8.0, 5.0]])).tolist() == [False, True]
    # no odometry: the memory is forgotten
    mem.move(None)
    assert mem.blocked.is_empty and mem.frames == 0


def test_memory_moves_with_the_ego(rig):
    mem = GroundMemory()
    mem.update(rig, [box(3.0, -2.0, 30.0, 2.0)])
    assert mem.blocked_at(np.array([[8.0, -5.0]]))[0]
    mem.move((6.0, 0.0, 0.0))  # 6 m forward: that ground is now beside the car
    assert mem.blocked_at(np.array([[2.0, -5.0], [2.0, 0.0]])).tolist() == [True, False]
    mem.move((0.0, 0.0, math.pi / 2))  # a quarter turn left on the spot: it is now behind, to the right
    assert mem.blocked_at(np.array([[-5.0, -2.0], [2.0, -5.0]])).tolist() == [True, False]


def test_fill_falls_back_to_the_hull_when_the_memory_cuts_the_corridor_off():
    poly = box(4.0, -2.0, 30.0, 2.0)
    plain = add_blind_zone(poly)
    wall = box(2.7, -20.0, 3.9, 20.0)  # "known blocked" right across the gap
    out, kind = add_blind_zone(poly, blocked=wall, return_kind=True)
    assert kind == "hull_disconnected" and out.equals(plain)
    # blocked ground away from the hull changes nothing
    out, kind = add_blind_zone(poly, blocked=box(10.0, -9.0, 12.0, -5.0), return_kind=True)
    assert kind == "hull" and out.equals(plain)
    # blocked ground inside the hull is left out, the ego's footprint never is
    side = box(-3.0, -6.0, 2.9, -1.15)
    out, kind = add_blind_zone(box(3.0, -6.0, 30.0, 2.0), blocked=side, return_kind=True)
    assert kind == "memory"
    assert out.intersection(side).area < 1e-6
    assert out.buffer(1e-6).covers(box(-2.5, -1.1, 2.5, 1.1))
    assert out.buffer(1e-6).covers(box(3.0, -6.0, 30.0, 2.0))


def _drive_right_turn(rig, memory: bool):
    """Label corridors along a right turn (radius 8 m) every 1.2 m; per frame: (heading deg, fill
    area off the swept path within 3 m of the ego, kind, corridor ok)."""
    P = path_poses("right_turn", length_m=70.0, step_m=0.05, radius_m=8.0, lead_in_m=20.0)
    swept = shapely.union_all([shapely.Polygon(c) for c in box_corners(P[::4], 5.0, 2.0)]).buffer(0.3)
    mem = GroundMemory()
    prev, rows = None, []
    for k in range(0, 560, 24):
        pose = P[k]
        if prev is not None:
            mem.move(relative_poses(P[k:k + 1], prev)[0])
        fut = relative_poses(P[k + 1:k + 801:10], pose)
        lab = make_label(rig, fut, np.zeros((0, 4, 2)), np.zeros((rig.height, rig.width), bool), 0.1)
        g = backproject_contour(rig, lab.contour, BackprojectConfig(), mem.near_ego() if memory else None)
        assert g.ok
        near = box(-3.0, -8.0, 4.0, 8.0)
        off = g.polygon.intersection(near).difference(move_to_current_frame(swept, pose)).area
        rows.append((-math.degrees(pose[2]), off, g.blind_zone, build_corridor(g.polygon).ok))
        mem.update(rig, [g.visible])
        prev = pose
    return rows


def test_right_turn_fill_leaves_out_the_kerb_seen_earlier(rig):
    plain, mem = _drive_right_turn(rig, False), _drive_right_turn(rig, True)
    turning = [i for i, r in enumerate(plain) if r[0] > 1.0]
    assert len(turning) >= 2
    # the hull spans ground off the swept path beside the car (the inside of the turn) ...
    assert min(plain[i][1] for i in turning) > 0.5
    # ... which the frames before saw, a few metres ahead, outside the corridor
    assert max(mem[i][1] for i in turning) < 0.05
    assert all(mem[i][2] == "memory" for i in turning)
    assert all(r[2] != "hull_disconnected" and r[3] for r in mem)
    assert all(r[2] == "hull" for r in plain)


def test_planner_reports_and_resets_the_memory(rig):
    from corridor_planner.backproject import project_polygon_to_contour

    contour = project_polygon_to_contour(rig, box(3.0, -2.0, 45.0, 2.0)).contour
    cfg = PlannerConfig().with_overrides({"ground_memory.enabled": True})
    cp = CorridorPlanner(rig, cfg)
    p1 = cp.plan_from_contours(contour[None], "follow_lane", speed=5.0, ego_motion=(0.0, 0.0, 0.0))
    assert p1.info["blind_zone"] == {"hull": 1} and "memory" in p1.timings
    assert cp.ground_memory.frames == 1
    p2 = cp.plan_from_contours(contour[None], "follow_lane", speed=5.0, ego_motion=(0.5, 0.0, 0.0))
    assert p2.ok and cp.ground_memory.frames == 2
    assert cp.ground_memory.blocked_at(np.array([[8.0, -5.0]]))[0]
    cp.reset()
    assert cp.ground_memory.blocked.is_empty
    # off (the default): nothing is kept or reported
    cp0 = CorridorPlanner(rig, PlannerConfig())
    p0 = cp0.plan_from_contours(contour[None], "follow_lane", speed=5.0)
    assert "blind_zone" not in p0.info and cp0.ground_memory.frames == 0
    assert GroundMemoryConfig().to_dict()["enabled"] is False
