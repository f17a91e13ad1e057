"""Ground-truth corridors (closed_loop.oracle) in known scenes."""
import numpy as np
import pytest
import shapely
from highway_env.vehicle.kinematics import Vehicle
from shapely.geometry import Polygon

from closed_loop.frames import sim_to_ego
from closed_loop.oracle import CorridorOracle, OracleConfig
from closed_loop.scenarios import SCENARIOS, make_env


def _place_ahead(env, distance, lane_offset=0, speed=0.0):
    """A vehicle `distance` m ahead of the ego's centre on its lane (+lane_offset lanes)."""
    u = env.unwrapped
    ego = u.vehicle
    a, b, k = ego.lane_index
    lane = u.road.network.get_lane((a, b, k + lane_offset))
    s = lane.local_coordinates(ego.position)[0] + distance
    v = Vehicle(u.road, lane.position(s, 0.0), lane.heading_at(s), speed)
    u.road.vehicles.append(v)
    return v


@pytest.fixture
def empty_highway():
    env = make_env(SCENARIOS["highway"], "follow_lane", 3, traffic=0.0)
    yield env
    env.close()


def test_lane_ahead_is_in_the_corridor(empty_highway):
    env = empty_highway
    cor = CorridorOracle(env, "follow_lane", SCENARIOS["highway"]).corridor(env)
    poly = Polygon(cor.polygon)
    assert poly.is_valid and cor.cut_by == -1 and cor.kind == "lane"
    # the lane centre from behind the ego to 45 m ahead, and the lane's width (4 m) around it
    xs = np.arange(-4.0, 45.0, 1.0)
    assert shapely.contains_xy(poly, xs, np.zeros_like(xs)).all()
    assert shapely.contains_xy(poly, xs, np.full_like(xs, 1.9)).all()
    assert shapely.contains_xy(poly, xs, np.full_like(xs, -1.9)).all()
    assert not shapely.contains_xy(poly, xs, np.full_like(xs, 2.2)).any()  # not the next lane
    assert cor.length_ahead >= 115.0  # 5 s at 25 m/s, capped at 120 m


def test_corridor_stops_before_a_vehicle_in_the_lane(empty_highway):
    env = empty_highway
    _place_ahead(env, 30.0)
    _place_ahead(env, 12.0, lane_offset=-1)  # in the next lane: does not cut
    oracle = CorridorOracle(env, "follow_lane", SCENARIOS["highway"], OracleConfig(cut_margin_m=1.0))
    cor = oracle.corridor(env)
    poly = Polygon(cor.polygon)
    rear = 30.0 - 2.5
    assert cor.cut_kind == "footprint"
    assert rear - 1.0 - 1e-6 <= cor.length_ahead <= rear - 1.0 + 1e-6
    assert shapely.contains_xy(poly, 20.0, 0.0)
    assert not shapely.contains_xy(poly, rear - 0.5, 0.0)
    # its footprint never overlaps the corridor
    v = env.unwrapped.road.vehicles[-2]
    from closed_loop.metrics import vehicle_corners_sim
    foot = Polygon(sim_to_ego(vehicle_corners_sim(v), env.unwrapped.vehicle.position, env.unwrapped.vehicle.heading))
    assert poly.intersection(foot).area == 0.0
    # the lane baseline does not see it
    lane = CorridorOracle(env, "follow_lane", SCENARIOS["highway"], OracleConfig(cut=False)).corridor(env)
    assert lane.cut_by == -1 and shapely.contains_xy(Polygon(lane.polygon), 35.0, 0.0)


def test_lane_change_corridor_joins_the_target_lane():
    env = make_env(SCENARIOS["highway"], "change_lane_left", 3, traffic=0.0)
    cor = CorridorOracle(env, "change_lane_left", SCENARIOS["highway"]).corridor(env)
    assert cor.kind == "lane_change"
    poly = Polygon(cor.polygon)
    assert shapely.contains_xy(poly, 0.0, 0.0)  # starts at the ego, in its lane
    far = cor.centre[cor.sigma > 0.9 * cor.sigma.max()]
    assert np.allclose(far[:, 1], 4.0, atol=0.05)  # ends on the centre of the lane to the LEFT (y_ego > 0)
    assert shapely.contains_xy(poly, far[:-1, 0], far[:-1, 1] + 1.9).all()
    # blocked target lane (a car right beside the ego): wait in the current lane
    env2 = make_env(SCENARIOS["highway"], "change_lane_left", 3, traffic=0.0)
    _place_ahead(env2, 2.0, lane_offset=-1, speed=float(env2.unwrapped.vehicle.speed))
    wait = CorridorOracle(env2, "change_lane_left", SCENARIOS["highway"]).corridor(env2)
    assert wait.kind == "lane_change_wait" and np.allclose(wait.centre[:, 1], 0.0, atol=1e-6)
    env2.close()
    env.close()


def test_intersection_route_corridor_turns_left():
    env = make_env(SCENARIOS["intersection"], "turn_left", 0, traffic=0.0)
    u = env.unwrapped
    oracle = CorridorOracle(env, "turn_left", SCENARIOS["intersection"],
                            OracleConfig(ahead_min_m=90.0, ahead_max_m=90.0))
    assert [ln[:2] for ln in oracle.path.lanes] == [("o0", "ir0"), ("ir0", "il1"), ("il1", "o1")]
    cor = oracle.corridor(env)
    poly = Polygon(cor.polygon)
    # points of the route's lanes (approach, junction arc, exit) in the ego frame are inside
    pts = []
    for idx in oracle.path.lanes:
        lane = u.road.network.get_lane(idx)
        pts += [lane.position(s, 0.0) for s in np.linspace(0.0, lane.length, 15)]
    ego = u.vehicle
    p = sim_to_ego(np.array(pts), ego.position, ego.heading)
    keep = (p[:, 0] > -3.0) & (np.linalg.norm(p, axis=1) < 60.0)
    assert keep.sum() > 10 and shapely.contains_xy(poly.buffer(1e-6), p[keep, 0], p[keep, 1]).all()
    assert cor.centre[-1, 1] > 10.0  # it turns to the left (y_ego > 0)
    env.close()


def test_a_slower_crossing_makes_the_yield_labels_gap_check_wait_where_the_experts_goes():
    """FrameDecisions' gap check with the ego crossing at <= 4 m/s (a car slower than the expert)
    yields on go_straight seed 1 at steps 23-28, where the expert's 9 m/s crossing goes, and never
    goes where that one waits."""
    import math

    from closed_loop.collect import CollectConfig, FrameDecisions
    from closed_loop.expert import Expert

    sc = SCENARIOS["intersection"]
    env = make_env(sc, "go_straight", 1)
    ex = Expert(env, "go_straight", sc)
    fast, slow = FrameDecisions.start(env, "go_straight", sc), FrameDecisions.start(env, "go_straight", sc, 4.0)
    assert fast.oracle.cfg.crossing_speed_mps is None and slow.oracle.cfg.crossing_speed_mps == 4.0
    for _ in range(30):
        env.step(ex.act())
        fast.record(env, ex)
        slow.record(env, ex)
    env.close()
    waits_fast = [not math.isnan(r[2]) for r in fast.rows]
    waits_slow = [not math.isnan(r[2]) for r in slow.rows]
    assert not any(waits_fast)
    assert [i for i, w in enumerate(waits_slow) if w] == [23, 24, 25, 26, 27, 28]
    with pytest.raises(ValueError, match="yield_label_crossing_speed_mps"):
        CollectConfig(yield_label_crossing_speed_mps=0.0)


def test_route_options_branch_at_the_junction():
    from closed_loop.oracle import route_options

    env = make_env(SCENARIOS["intersection"], "go_straight", 0, traffic=0.0)
    net = env.unwrapped.road.network
    env.close()
    # an approach lane ends at the junction: right, straight and left
    opts = route_options(net, ("o1", "ir1", 0))
    assert sorted(r[-1][1] for r in opts) == ["il0", "il2", "il3"] and all(len(r) == 1 for r in opts)
    # inside the junction the lane itself is the route; what follows does not branch within reach
    inner = route_options(net, ("ir0", "il1", 0))
    assert all(r[0] == ("il1", "o1", None) for r in inner)


def test_any_route_gap_check_waits_wherever_the_own_route_one_does():
    """With every route the others' lanes allow swept (what no image can rule out: highway-env's
    cars do not signal), the yield labels' gap check waits on go_straight seed 0 for an oncoming car
    that could turn left across the ego's path (its own route goes straight), at steps 0-17 where
    the privileged check goes; over three junction episodes it never goes where that one waits,
    nor stops further on."""
    import math

    from closed_loop.collect import CollectConfig, FrameDecisions
    from closed_loop.expert import Expert

    sc = SCENARIOS["intersection"]
    for cmd, seed, steps in (("go_straight", 0, 30), ("turn_left", 1, 60), ("go_straight", 2, 30)):
        env = make_env(sc, cmd, seed)
        ex = Expert(env, cmd, sc)
        own, any_ = FrameDecisions.start(env, cmd, sc), FrameDecisions.start(env, cmd, sc, None, "any")
        assert own.oracle.cfg.others_routes == "own" and any_.oracle.cfg.others_routes == "any"
        for _ in range(steps):
            env.step(ex.act())
            own.record(env, ex)
            any_.record(env, ex)
        env.close()
        for o, a in zip(own.rows, any_.rows):
            if not math.isnan(o[2]):
                assert a[2] <= o[2] + 1e-9
        if (cmd, seed) == ("go_straight", 0):
            assert not any(not math.isnan(r[2]) for r in own.rows)
            assert [i for i, r in enumerate(any_.rows) if not math.isnan(r[2])] == list(range(18))
    with pytest.raises(ValueError, match="yield_label_others_routes"):
        CollectConfig(yield_label_others_routes="mine")
    assert CollectConfig(yield_label_others_routes="priority").yield_label_others_routes == "priority"
    env = make_env(sc, "go_straight", 0, traffic=0.0)
    with pytest.raises(ValueError, match="others_routes"):
        CorridorOracle(env, "go_straight", sc, OracleConfig(others_routes="mine"))
    env.close()


def test_priority_routes_leave_out_the_routes_that_give_way():
    """others_routes="priority" sweeps the routes on which the other car does not give way to the
    ego (highway-env's lane priorities): for an ego going straight on the minor road (junction
    lane priority 1), an oncoming car's left turn (priority 0) is left out, the major road's
    turns are kept; on the expert's drive of go_straight seed 1 it waits on fewer steps than
    "any" and on every step "own" waits."""
    import math

    from closed_loop.collect import FrameDecisions
    from closed_loop.expert import Expert
    from closed_loop.oracle import _route_priority, route_options

    sc = SCENARIOS["intersection"]
    env = make_env(sc, "go_straight", 1)
    net = env.unwrapped.road.network
    oncoming = {r[-1][1]: _route_priority(net, ("o2", "ir2", 0), r) for r in route_options(net, ("o2", "ir2", 0))}
    major = {r[-1][1]: _route_priority(net, ("o1", "ir1", 0), r) for r in route_options(net, ("o1", "ir1", 0))}
    assert oncoming == {"il1": 1, "il3": 0, "il0": 1} and min(major.values()) == 2
    ex = Expert(env, "go_straight", sc)
    fs = {m: FrameDecisions.start(env, "go_straight", sc, None, m) for m in ("own", "any", "priority")}
    assert fs["priority"].oracle.ego_priority == 1 and fs["own"].oracle.ego_priority == 1
    for _ in range(60):
        env.step(ex.act())
        for f in fs.values():
            f.record(env, ex)
    env.close()
    waits = {m: {i for i, r in enumerate(f.rows) if not math.isnan(r[2])} for m, f in fs.items()}
    assert waits["own"] <= waits["priority"] <= waits["any"]
    assert (len(waits["own"]), len(waits["priority"]), len(waits["any"])) == (0, 12, 29)
