"""The departure extension: a car that resumes after waiting at a junction line gets a corridor
long enough to clear the crossing; obstacles in the image still stop it."""
import numpy as np
import pytest
import shapely

from corridor_planner import CorridorPlanner, PlannerConfig
from corridor_planner.corridor import build_corridor
from corridor_planner.departure import DepartureConfig, extend_corridor
from corridor_planner.synthetic import corridor_polygon, future_poses, path_poses
from corridor_planner.synthetic import vehicle_mask as box_mask
from perception.camera import default_rig
from perception.labels import make_label


@pytest.fixture(scope="module")
def rig():
    return default_rig()


def label_contour(rig, speed):
    lab = make_label(rig, future_poses("straight", speed=speed, n=40), np.zeros((0, 4, 2)),
                     np.zeros((rig.height, rig.width), bool), 0.1)
    assert lab.valid
    return lab.contour


def waiting_contours(rig, k=6):
    """The label of a car that crawls 4 m in 4 s: usable 6.6 m, as at a junction line in closed loop."""
    return np.stack([label_contour(rig, 1.0)] * k)


def test_extend_corridor_continues_the_usable_end_straight():
    short = build_corridor(corridor_polygon(path_poses("straight", 6.0), 1.3))
    assert short.ok and short.usable_length < 8.0
    ext = extend_corridor(short, 12.0)
    assert ext is not None and ext.ok and 12.0 <= ext.usable_length <= 14.0
    # it keeps all of the original and adds a straight, centred strip as wide as the last section
    assert ext.polygon.buffer(1e-6).contains(short.polygon)
    s = np.array([9.0, 11.0])
    q = ext.interp(s)
    np.testing.assert_allclose(q["centre"][:, 1], 0.0, atol=0.05)
    np.testing.assert_allclose(q["heading"], 0.0, atol=0.02)
    np.testing.assert_allclose(q["hi"] - q["lo"], 2.6, atol=0.05)
    # a corridor that is long enough, or not ok, is left alone
    assert extend_corridor(ext, 12.0) is None
    assert extend_corridor(build_corridor(shapely.Polygon([(5, 5), (6, 5), (6, 6)])), 12.0) is None
    # a narrow end: the strip is at least the car + 2 clearance_m wide
    narrow = build_corridor(corridor_polygon(path_poses("straight", 6.0), 1.0))
    q = extend_corridor(narrow, 12.0, DepartureConfig(clearance_m=0.3)).interp(np.array([10.0]))
    assert float(q["hi"][0] - q["lo"][0]) == pytest.approx(2.6, abs=0.05)
    for bad in (dict(min_length_m=0.0), dict(clearance_m=-0.1)):
        with pytest.raises(ValueError, match="departure"):
            DepartureConfig(**bad)


def test_an_arc_extension_keeps_the_turn_going():
    """arc=True: the extension keeps the usable end's curvature (a left turn of radius 10 m goes on
    turning left), where the straight one keeps its heading; the curvature is clipped."""
    short = build_corridor(corridor_polygon(path_poses("left_turn", 9.0, radius_m=10.0, lead_in_m=2.0), 1.3))
    assert short.ok and short.usable_length < 9.0
    k_end = float(np.interp(short.usable_length - 1.0, short.s, short.curvature))
    assert 0.05 < k_end < 0.15  # it still turns at its end (smoothed, so under 1 / 10 m)
    straight, arc = extend_corridor(short, 14.0), extend_corridor(short, 14.0, arc=True)
    assert straight is not None and arc is not None and arc.ok and arc.usable_length >= 14.0
    assert arc.polygon.buffer(1e-6).contains(short.polygon)
    s = np.array([short.usable_length, 13.0])
    h_straight, h_arc = straight.interp(s)["heading"], arc.interp(s)["heading"]
    # heading gained over the extension: ~ curvature x length for the arc, ~0 for the straight one
    gain = float(h_arc[1] - h_arc[0])
    assert abs(float(h_straight[1] - h_straight[0])) < 0.08
    assert gain == pytest.approx(k_end * (13.0 - short.usable_length), rel=0.35)
    # the curvature is clipped: with a limit of 0 the arc is the straight extension
    flat = extend_corridor(short, 14.0, DepartureConfig(arc_max_curvature=0.0), arc=True)
    np.testing.assert_allclose(flat.interp(s)["heading"], h_straight, atol=1e-6)
    with pytest.raises(ValueError, match="departure"):
        DepartureConfig(arc_max_curvature=-0.1)
    with pytest.raises(ValueError, match="unknown command"):
        DepartureConfig(arc_commands=("fly",))


def _cfg(overrides=()):
    """The default planner, resuming after two calm calls (yield_stop.resume_frames, 3 by default):
    these tests' probability sequences put the resume on call 2."""
    return PlannerConfig().with_overrides(["yield_stop.resume_frames=2", *overrides])


def _drive(rig, config, probs, mask, speeds=None, motions=None, cont=None, command="go_straight"):
    """Plans for a sequence of yield probabilities (stop line 3 m ahead) at the given speeds (and
    odometry: ego_motion per call; None: the previous plan followed) on the same samples (default:
    six waiting ones)."""
    calls = iter(probs)
    cont = waiting_contours(rig) if cont is None else cont
    pl = CorridorPlanner(rig, config=config, corridor_source=lambda image, cmd: (cont, mask, (next(calls), 3.0)))
    img = np.zeros((rig.height, rig.width, 3), np.uint8)
    speeds = speeds or [0.0] * len(probs)
    motions = motions or [None] * len(probs)
    return [pl.plan(img, command, speed=v, target_speed=9.0, context="intersection", ego_motion=m)
            for v, m in zip(speeds, motions)]


def test_a_resumed_car_departs_briskly_and_an_obstacle_still_stops_it(rig):
    assert PlannerConfig().departure.enabled  # on by default (measured: docs/experiments/closed_loop.md)
    free = np.zeros((rig.height, rig.width), bool)
    probs = [0.9, 0.1, 0.1, 0.1]  # wait, two calm calls (the resume), one more call of the go hold
    on = _drive(rig, _cfg(), probs, free)
    off = _drive(rig, _cfg(["departure.enabled=false"]), probs, free)
    assert [p.info["yield"]["decision"] for p in on] == ["yield", "hold", "go", "go"]
    assert [p.info["departure_m"] for p in on] == [None, None, 12.0, 12.0]
    assert all(p.info["departure_m"] is None for p in off)
    # over the 3 s horizon the waiting corridors let the car move under 4.5 m, the extension on
    d_on, d_off = (float(np.hypot(*p.states[-1, :2])) for p in (on[2], off[2]))
    assert d_off < 4.5 and d_on > d_off + 3.0
    assert on[2].controls[0, 0] > off[2].controls[0, 0] + 0.5  # it accelerates harder
    assert on[2].ok and on[2].footprint_depth_m <= 0.01
    # a car 10 m ahead (rear bumper at 7.5 m) in the mask: the extension ends before it
    blocked = _drive(rig, _cfg(), probs, box_mask(rig, 10.0, 0.0))[2]
    assert blocked.info["departure_m"] is None or blocked.info["departure_m"] < 7.5
    assert float(np.max(blocked.states[:, 0])) + 2.5 <= 7.5
    # no obstacle mask (a checkpoint without the obstacle head): no evidence, no extension
    assert _drive(rig, _cfg(), probs, None)[2].info["departure_m"] is None


def test_no_departure_without_a_wait_or_once_moving(rig):
    free = np.zeros((rig.height, rig.width), bool)
    # a car that never waited (no resume, no go hold)
    assert all(p.info["departure_m"] is None for p in _drive(rig, _cfg(), [0.1, 0.1], free))
    # resumed: below extend_below_mps the reach grows with speed (min_length_m + lookahead_s x
    # speed); above it the chosen sample's own length replaces the consensus cap (two of six
    # samples stop 4 m shorter here), up to max_speed_mps
    cfg = PlannerConfig().departure
    assert (cfg.min_length_m, cfg.lookahead_s, cfg.extend_below_mps, cfg.max_speed_mps, cfg.distance_m) == \
        (12.0, 2.0, 3.0, 8.0, 30.0)
    mixed = np.stack([label_contour(rig, 3.0)] * 4 + [label_contour(rig, 2.0)] * 2)
    ps = _drive(rig, _cfg(), [0.9, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1], free,
                speeds=[0.0, 0.0, 0.0, 2.5, 4.0, 2.0, 8.5], cont=mixed)
    own = ps[4].candidates[ps[4].selected].features["usable_length_m"]
    assert ps[4].info["stop_cap_m"] < own - 3.0 and own < 17.0
    # slower again after it was fast (mid-junction): no extension, the samples' own length
    assert [p.info["departure_m"] for p in ps[2:]] == [12.0, 17.0, pytest.approx(own), pytest.approx(own), None]
    # for the other commands the departure ends at extend_below_mps: the usual caps from there on
    assert cfg.own_length_commands == ("go_straight",)
    ps = _drive(rig, _cfg(), [0.9, 0.1, 0.1, 0.1, 0.1, 0.1], free,
                speeds=[0.0, 0.0, 0.0, 2.5, 4.0, 2.0], cont=mixed, command="turn_right")
    assert [p.info["departure_m"] for p in ps[2:]] == [12.0, 17.0, None, None]
    # ... and ends once the car has driven distance_m since it resumed (odometry)
    short = _cfg(["departure.distance_m=1.5"])
    ps = _drive(rig, short, [0.9, 0.1, 0.1, 0.1, 0.1], free, motions=[(0.0, 0.0, 0.0)] * 3 + [(1.0, 0.0, 0.0)] * 2)
    assert [p.info["departure_m"] for p in ps[2:]] == [12.0, 12.0, None]
    # not outside its contexts: the same calls on the road have no yield gate at all
    cont = waiting_contours(rig)
    pl = CorridorPlanner(rig, corridor_source=lambda image, cmd: (cont, free, (0.1, 3.0)))
    img = np.zeros((rig.height, rig.width, 3), np.uint8)
    assert pl.plan(img, "go_straight", speed=0.0, context="multi_lane").info["departure_m"] is None


def test_departure_applies_to_its_commands_only(rig):
    free = np.zeros((rig.height, rig.width), bool)
    probs = [0.9, 0.1, 0.1]
    assert PlannerConfig().departure.commands == ("go_straight", "turn_right")
    assert _drive(rig, _cfg(), probs, free, command="turn_right")[2].info["departure_m"] == 12.0
    assert _drive(rig, _cfg(), probs, free, command="turn_left")[2].info["departure_m"] is None
    on = _cfg(['departure.commands=["turn_left"]'])
    assert _drive(rig, on, probs, free, command="turn_left")[2].info["departure_m"] == 12.0
    for bad in (dict(commands=("reverse",)), dict(own_length_commands=("reverse",))):
        with pytest.raises(ValueError, match="unknown command"):
            DepartureConfig(**bad)


def test_a_moving_go_after_a_yield_departs_when_asked(rig):
    """departure.moving_resume_below_mps: a yield -> go decision of the gate while the car still
    moves (slower than that) starts the departure, as a resume from a standstill does; off by
    default, and not for a go without a yield before it or a faster car."""
    free = np.zeros((rig.height, rig.width), bool)
    probs, speeds = [0.9, 0.1, 0.1], [2.0, 2.0, 2.0]  # slow enough to stop 3 m ahead: a yield
    assert all(p.info["departure_m"] is None for p in _drive(rig, _cfg(), probs, free, speeds=speeds))
    on = _cfg(["departure.moving_resume_below_mps=6", "departure.extend_below_mps=6"])
    ps = _drive(rig, on, probs, free, speeds=speeds)
    assert ps[0].info["departure_m"] is None  # the yield call itself
    assert [p.info["departure_m"] for p in ps[1:]] == [pytest.approx(16.0)] * 2  # 12 m + 2 s x 2 m/s
    assert ps[0].info["yield"]["decision"] == "yield" and ps[1].info["yield"]["decision"] == "go"
    assert all(p.info["departure_m"] is None for p in _drive(rig, on, [0.1, 0.1], free, speeds=[2.0, 2.0]))
    slow_only = _cfg(["departure.moving_resume_below_mps=1.5", "departure.extend_below_mps=6"])
    assert all(p.info["departure_m"] is None for p in _drive(rig, slow_only, probs, free, speeds=speeds))
