"""Manoeuvre classification of corridors and the mode selector."""
import numpy as np
import pytest

from corridor_planner.corridor import build_corridor
from corridor_planner.modes import CandidateView, ModeSelector, SelectorConfig, classify_manoeuvre
from corridor_planner.synthetic import corridor_polygon, path_poses
from perception.commands import INTERSECTION_COMMANDS, MULTILANE_COMMANDS


def _centre(kind, **kw):
    return path_poses(kind, 50.0, **kw)[:, :2]


@pytest.mark.parametrize("kind,expected", [
    ("left_turn", "turn_left"), ("right_turn", "turn_right"),
    ("lane_change_left", "change_lane_left"), ("lane_change_right", "change_lane_right"),
])
def test_manoeuvres_of_synthetic_centre_lines(kind, expected):
    m = classify_manoeuvre(_centre(kind))
    assert m.command == expected and expected in m.compatible
    if "turn" in kind:
        assert abs(abs(m.heading_change_deg) - 90.0) < 5.0
    else:
        assert abs(abs(m.lateral_offset_m) - 4.0) < 0.5 and abs(m.heading_change_deg) < 5.0


def test_straight_and_gentle_curves_follow_the_lane():
    m = classify_manoeuvre(_centre("straight"))
    assert m.command == "follow_lane" and {"go_straight", "follow_lane"} <= set(m.compatible)
    assert not any(c.startswith("change_lane") or c.startswith("turn") for c in m.compatible)
    m = classify_manoeuvre(_centre("curve_left"))  # a road bending 19 deg over 50 m
    assert m.command == "follow_lane" and "follow_lane" in m.compatible
    assert not any(c.startswith("change_lane") for c in m.compatible)
    assert classify_manoeuvre(_centre("straight"), "intersection").command == "go_straight"


def test_context_restricts_labels():
    for kind in ("left_turn", "lane_change_right", "straight"):
        assert classify_manoeuvre(_centre(kind), "intersection").command in INTERSECTION_COMMANDS
        assert classify_manoeuvre(_centre(kind), "multi_lane").command in MULTILANE_COMMANDS
    with pytest.raises(ValueError, match="context"):
        classify_manoeuvre(_centre("straight"), "roundabout")


def test_short_or_empty_centre_lines_are_unknown():
    m = classify_manoeuvre(np.array([[0.0, 0.0], [2.0, 0.0]]))
    assert len(m.compatible) == 6
    assert classify_manoeuvre(np.zeros((0, 2))).length_m == 0.0


@pytest.fixture(scope="module")
def corridors():
    out = {k: build_corridor(corridor_polygon(path_poses(k, 45.0), 1.5))
           for k in ("straight", "left_turn", "right_turn", "lane_change_left")}
    return out


def _views(cors):
    return [CandidateView(c, classify_manoeuvre(c.centre[c.s >= 0]), True) for c in cors]


def test_selector_picks_the_commanded_corridor(corridors):
    cands = [corridors["straight"], corridors["left_turn"], corridors["right_turn"], corridors["lane_change_left"]]
    for cmd, want in [("turn_left", 1), ("turn_right", 2), ("go_straight", 0), ("follow_lane", 0),
                      ("change_lane_left", 3), (0, 1)]:
        sel = ModeSelector().select(_views(cands), cmd)
        assert sel.mode == "selected" and sel.index == want, (cmd, sel.index, sel.scores)
    # a turn the command forbids is rejected with a reason
    sel = ModeSelector().select(_views(cands), "turn_left")
    assert sel.reasons[2].startswith("manoeuvre_") and np.isnan(sel.scores[2])


def test_selector_hysteresis_keeps_the_previous_corridor():
    def straight(L):
        return build_corridor(corridor_polygon(path_poses("straight", L), 1.5))

    def shifted(L):  # a slight drift to the left (still lane following), ~1 m from the straight one
        return build_corridor(corridor_polygon(path_poses("lane_change_left", L, lane_width_m=1.4,
                                                          change_length_m=8.0), 1.5))

    s = ModeSelector(SelectorConfig(w_stay=0.5))
    first = s.select(_views([straight(30.0), shifted(34.0)]), "follow_lane")
    assert first.index == 1  # longer
    # next frame the straight one is a little longer: the previous choice stays
    second = s.select(_views([straight(34.0), shifted(30.0)]), "follow_lane", motion=(0.0, 0.0, 0.0))
    assert second.index == 1
    # without memory it would switch
    assert ModeSelector().select(_views([straight(34.0), shifted(30.0)]), "follow_lane").index == 0
    # a much better candidate still wins
    third = s.select(_views([straight(45.0), shifted(8.0)]), "follow_lane", motion=(0.0, 0.0, 0.0))
    assert third.index == 0


def test_selector_falls_back_to_keep_then_brake(corridors):
    s = ModeSelector(SelectorConfig(keep_max_frames=2))
    assert s.select(_views([corridors["left_turn"]]), "turn_left").mode == "selected"
    for k in (1, 2):
        sel = s.select(_views([corridors["right_turn"]]), "turn_left", motion=(1.0, 0.0, 0.0))
        assert sel.mode == "fallback_keep" and sel.index == -1 and sel.kept_frames == k
        assert sel.corridor is not None and sel.corridor.ok
    sel = s.select(_views([corridors["right_turn"]]), "turn_left", motion=(1.0, 0.0, 0.0))
    assert sel.mode == "fallback_brake" and sel.corridor is None
    # unusable candidates only, no history: brake
    bad = CandidateView(None, None, False, "nan")
    sel = ModeSelector().select([bad], "follow_lane")
    assert sel.mode == "fallback_brake" and sel.reasons == ["nan"]


def test_consensus_stop_line_caps_the_chosen_corridor():
    """stop_quantile: the samples are the model's uncertainty about the free space; where enough of
    the samples that follow the chosen path end early, its stop line (usable length) moves there."""
    def straight(L):
        return build_corridor(corridor_polygon(path_poses("straight", L), 1.5))

    lengths = [40.0, 38.0, 36.0, 12.0, 12.5, 35.0]
    cands = _views([straight(L) for L in lengths])
    own = ModeSelector(SelectorConfig(stop_quantile=None)).select(cands, "go_straight")  # no cap: the longest wins
    assert own.index == 0 and own.stop_cap_m is None
    assert own.corridor.usable_length == pytest.approx(cands[0].corridor.usable_length)
    sel = ModeSelector(SelectorConfig(stop_quantile=0.2)).select(cands, "go_straight")
    u = sorted(c.corridor.usable_length for c in cands)
    want = np.quantile(u, 0.2)  # = the 2nd shortest of 6: two samples saying "stop" are enough
    assert sel.index == 0 and sel.stop_cap_m == pytest.approx(want) and want < 13.0
    assert sel.corridor.usable_length == pytest.approx(want)
    assert sel.own_length_m == pytest.approx(cands[0].corridor.usable_length)
    assert sel.corridor.polygon.equals(cands[0].corridor.polygon)  # geometry unchanged
    # one short outlier is not enough at this quantile
    one = _views([straight(L) for L in (40.0, 38.0, 36.0, 12.0, 37.0, 35.0)])
    sel = ModeSelector(SelectorConfig(stop_quantile=0.2)).select(one, "go_straight")
    assert sel.corridor.usable_length > 34.0
    # short samples that take another path (a left turn) are not evidence about this one
    turns = [build_corridor(corridor_polygon(path_poses("left_turn", 25.0, radius_m=8.0), 1.5)) for _ in range(2)]
    other = _views([straight(L) for L in (40.0, 38.0, 36.0, 35.0)] + turns)
    sel = ModeSelector(SelectorConfig(stop_quantile=0.2)).select(other, "go_straight")
    assert sel.corridor.usable_length > 34.0
    # a sample too short to compare (an obstacle right ahead) always counts
    near = _views([straight(L) for L in (40.0, 38.0, 36.0, 35.0)]) + _views([straight(2.0)] * 2)
    sel = ModeSelector(SelectorConfig(stop_quantile=0.2)).select(near, "go_straight")
    assert sel.corridor.usable_length < 3.0


def test_consensus_cap_travels_with_a_kept_corridor():
    def straight(L):
        return build_corridor(corridor_polygon(path_poses("straight", L), 1.5))

    s = ModeSelector(SelectorConfig(stop_quantile=0.2))
    sel = s.select(_views([straight(L) for L in (40.0, 39.0, 20.0, 20.5, 38.0, 37.0)]), "go_straight")
    cap = sel.corridor.usable_length
    assert cap < 21.0
    right = build_corridor(corridor_polygon(path_poses("right_turn", 45.0), 1.5))
    kept = s.select(_views([right]), "go_straight", motion=(2.0, 0.0, 0.0))  # no straight candidate
    assert kept.mode == "fallback_keep"
    assert kept.corridor.usable_length == pytest.approx(cap - 2.0, abs=0.05)


def test_stop_memory_holds_a_stop_line_for_its_frames():
    """stop_memory_frames = 3 at an intersection: a frame whose samples stop at ~12 m caps the next two
    frames' corridor at that stop less the distance driven (2 m a frame), then it is forgotten; off,
    or in another (or no) context, only the frame itself is capped."""
    def straight(L):
        return build_corridor(corridor_polygon(path_poses("straight", L), 1.5))

    short = _views([straight(L) for L in (12.0, 12.5, 12.2, 11.8, 12.1, 12.3)])
    long_ = _views([straight(L) for L in (40.0, 39.0, 38.0, 37.0, 36.0, 35.0)])
    for n, ctx, want in ((3, "intersection", [True, True, False]), (0, "intersection", [False, False, False]),
                         (3, "multi_lane", [False, False, False]), (3, None, [False, False, False])):
        s = ModeSelector(SelectorConfig(stop_memory_frames=n))
        stop = s.select(short, "go_straight", context=ctx).corridor.usable_length
        held = []
        for k in range(1, 4):
            sel = s.select(long_, "go_straight", motion=(2.0, 0.0, 0.0), context=ctx)
            u = sel.corridor.usable_length
            held.append(abs(u - (stop - 2.0 * k)) < 0.05)
            if held[-1]:
                assert sel.stop_cap_m == pytest.approx(stop - 2.0 * k, abs=0.05)
            else:
                assert u > 30.0
        assert held == want, (n, held)
