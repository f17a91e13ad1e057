"""The obstacle stop line: a corridor ends before the first footprint an obstacle in the image covers."""
import numpy as np
import pytest

from corridor_planner import CorridorPlanner
from corridor_planner.obstacle_stop import ObstacleStopConfig, obstacle_stop_lengths
from corridor_planner.synthetic import future_poses
from corridor_planner.synthetic import vehicle_mask as box_mask
from perception.camera import default_rig
from perception.labels import make_label


@pytest.fixture(scope="module")
def rig():
    return default_rig()


def straight_contours(rig, k=6):
    lab = make_label(rig, future_poses("straight", speed=10.0, n=45), np.zeros((0, 4, 2)),
                     np.zeros((rig.height, rig.width), bool), 0.1)
    assert lab.valid
    return np.stack([lab.contour] * k)


def test_a_vehicle_ahead_in_the_lane_puts_the_stop_line_before_it(rig):
    mask = box_mask(rig, 22.0, 0.0)  # rear bumper at x = 19.5 m
    pl = CorridorPlanner(rig)
    p = pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0, obstacle_mask=mask)
    free = pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0)
    stop = p.info["obstacle_stop_m"]
    # 1 m plus one image row's worth of ground (2.2 m at 20 m) before the first covered sample point,
    # which the mask's 1-pixel resolution puts within ~1 m of the bumper
    assert 15.5 <= stop <= 18.5
    assert all(c.features.get("obstacle_stop_m") == pytest.approx(stop) for c in p.candidates)
    assert free.info["obstacle_stop_m"] is None
    assert free.candidates[free.selected].features["usable_length_m"] > 30.0
    # the plan brakes and its front bumper stays behind the vehicle; without the mask it drives on
    front = p.states[:, 0] + 2.5
    assert front.max() <= 19.5 and p.states[-1, 3] < 2.0
    assert free.states[-1, 3] > 8.0 and free.states[-1, 0] > 25.0
    assert p.timings["obstacles"] < 20.0


def test_vehicles_beside_the_corridor_do_not_stop_it(rig):
    mask = box_mask(rig, 12.0, 3.75) | box_mask(rig, 25.0, -3.75)  # the lanes left and right
    pl = CorridorPlanner(rig)
    p = pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0, obstacle_mask=mask)
    free = CorridorPlanner(rig).plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0)
    assert p.info["obstacle_stop_m"] is None
    np.testing.assert_allclose(p.states, free.states, atol=1e-9)


def test_stop_lengths_per_corridor_and_bad_masks(rig):
    pl = CorridorPlanner(rig)
    p = pl.plan_from_contours(straight_contours(rig, 2), "follow_lane", speed=10.0)
    cors = [c.corridor for c in p.candidates] + [None]
    cfg = ObstacleStopConfig()
    near = obstacle_stop_lengths(cors, box_mask(rig, 12.0, 0.0), rig, cfg)
    far = obstacle_stop_lengths(cors, box_mask(rig, 30.0, 0.0), rig, cfg)
    assert near[2] is None and far[2] is None
    assert near[0] == pytest.approx(near[1]) and 7.5 <= near[0] <= 9.0  # rear bumper at 9.5 m
    assert 21.5 <= far[0] <= 26.5  # at 27.5 m: one row there is 3.8 m of ground
    assert obstacle_stop_lengths(cors, np.zeros((rig.height, rig.width), bool), rig, cfg) == [None] * 3
    with pytest.raises(ValueError, match="obstacle_mask"):
        obstacle_stop_lengths(cors, np.zeros((10, 10), bool), rig, cfg)
    with pytest.raises(ValueError, match="obstacle_mask"):
        pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0, obstacle_mask=np.zeros((3, 3), bool))
    with pytest.raises(ValueError, match="dtype float32"):
        pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0,
                              obstacle_mask=np.full((rig.height, rig.width), 0.2, np.float32))
    with pytest.raises(ValueError, match="bool"):
        obstacle_stop_lengths(cors, np.zeros((rig.height, rig.width), np.uint8), rig, cfg)


def test_the_stop_line_can_be_switched_off(rig):
    mask = box_mask(rig, 22.0, 0.0)
    pl = CorridorPlanner(rig, config=CorridorPlanner(rig).cfg.with_overrides(["obstacle_stop.enabled=false"]))
    p = pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=10.0, obstacle_mask=mask)
    assert p.info["obstacle_stop_m"] is None and "obstacles" not in p.timings


def test_the_side_margin_widens_the_footprint_in_its_contexts_only(rig):
    pl = CorridorPlanner(rig)
    p = pl.plan_from_contours(straight_contours(rig, 1), "go_straight", speed=10.0)
    cors = [p.candidates[0].corridor]
    mask = box_mask(rig, 15.0, 2.3)  # its right side 1.3 m from the path's centre, 0.3 m from the car's side
    plain = ObstacleStopConfig()
    wide = ObstacleStopConfig(side_margin_m=1.0)
    assert obstacle_stop_lengths(cors, mask, rig, plain, "intersection") == [None]
    assert obstacle_stop_lengths(cors, mask, rig, wide, "multi_lane") == [None]
    stop = obstacle_stop_lengths(cors, mask, rig, wide, "intersection")[0]
    assert stop is not None and stop < 12.5  # before the box's rear at 12.5 m


def test_the_planner_can_override_the_heads_threshold(rig):
    from types import SimpleNamespace

    head = SimpleNamespace(obstacle_head=SimpleNamespace(config=SimpleNamespace(threshold=0.5)))
    assert CorridorPlanner(rig).obstacle_threshold(head) == 0.5
    cfg = CorridorPlanner(rig).cfg.with_overrides(["obstacle_stop.threshold=0.3"])
    assert CorridorPlanner(rig, config=cfg).obstacle_threshold(head) == 0.3


def test_a_kept_corridor_stops_before_an_obstacle_of_the_current_frame(rig):
    """No candidate fits (the previous corridor is kept, moved into this frame): the obstacles of
    this frame's mask still end it, as they end every candidate."""
    pl = CorridorPlanner(rig)
    first = pl.plan_from_contours(straight_contours(rig), "follow_lane", speed=5.0)
    assert first.selection == "selected" and first.info["obstacle_stop_m"] is None
    bad = np.full((6, 50, 2), np.nan, np.float32)  # no candidate at all this frame
    kept = pl.plan_from_contours(bad, "follow_lane", speed=5.0, obstacle_mask=box_mask(rig, 16.0, 0.0))
    assert kept.selection == "fallback_keep"
    assert 9.0 <= kept.info["obstacle_stop_m"] <= 12.5  # rear bumper at 13.5 m
    assert float(np.max(kept.states[:, 0])) + 2.5 <= 13.5
    again = CorridorPlanner(rig)
    again.plan_from_contours(straight_contours(rig), "follow_lane", speed=5.0)
    free = again.plan_from_contours(bad, "follow_lane", speed=5.0)
    assert free.selection == "fallback_keep" and free.info["obstacle_stop_m"] is None
    assert float(np.max(free.states[:, 0])) + 2.5 > 13.5
