"""The yield head: decision scores on known counts, learning a decision the image shows, resume after
a kill, the checkpoint round trip (the corridors stay the checkpoint's), and the planner's yield
stop line with its commitment rule."""
import json

import numpy as np
import pytest
import torch
from conftest import shipped_checkpoint_without

from corridor_planner.yield_stop import YieldStopConfig, yield_stop_line
from perception.checkpoint import load_checkpoint
from perception.commands import command_id
from perception.data import write_episode
from perception.policy import DEFAULT_CHECKPOINT, ContourDiffPolicy
from perception.yield_head import (YieldHead, YieldHeadConfig, YieldTrainConfig, decision_scores, roc_auc,
                                   train_yield_head)


def test_decision_scores_on_known_counts():
    prob = np.array([0.9, 0.8, 0.2, 0.7, 0.1, 0.3])
    tgt = np.array([True, True, True, False, False, False])  # tp 2, fn 1, fp 1, tn 2
    s = decision_scores(prob, tgt)
    assert s["accuracy"] == pytest.approx(4 / 6) and s["precision"] == pytest.approx(2 / 3)
    assert s["recall"] == pytest.approx(2 / 3) and s["balanced_accuracy"] == pytest.approx(2 / 3)
    assert s["positives"] == pytest.approx(0.5)
    assert np.isnan(decision_scores(np.zeros(3), np.zeros(3, bool))["recall"])


def test_roc_auc_on_known_rankings():
    tgt = np.array([True, True, True, False, False, False])
    assert roc_auc(np.array([0.9, 0.8, 0.7, 0.3, 0.2, 0.1]), tgt) == 1.0
    assert roc_auc(np.array([0.1, 0.2, 0.3, 0.7, 0.8, 0.9]), tgt) == 0.0
    # 9 positive-negative pairs: 0.9 and 0.8 beat all three negatives, 0.2 beats 0.1 only: 7 / 9
    assert roc_auc(np.array([0.9, 0.8, 0.2, 0.7, 0.1, 0.3]), tgt) == pytest.approx(7 / 9)
    assert roc_auc(np.full(6, 0.5), tgt) == pytest.approx(0.5)  # ties count half
    assert np.isnan(roc_auc(np.ones(3), np.ones(3, bool)))


def test_the_head_checks_its_feature_size():
    head = YieldHead(16, YieldHeadConfig(feature_hw=(12, 48)))
    lg, stop = head(torch.randn(3, 16, 12, 48), torch.tensor([0, 1, 2]), torch.tensor([0.0, 5.0, 9.0]))
    assert lg.shape == (3,) and stop.shape == (3,) and bool((stop >= 0).all())
    with pytest.raises(ValueError, match="built for"):
        head(torch.randn(1, 16, 6, 24), torch.tensor([0]), torch.tensor([1.0]))


def _episode(path, rng, yields: np.ndarray, scenario_class="intersection", command="turn_left"):
    """Frames whose decision the image shows: a bright block left of the centre means "wait, 8 m"."""
    T = len(yields)
    img = rng.integers(40, 90, size=(T, 96, 384, 3)).astype(np.uint8)
    img[yields, 40:70, 120:170] = 250
    arrays = {"image": img, "command": np.full(T, command_id(command), np.int64),
              "ego_speed": rng.uniform(0.0, 9.0, T), "yield_stop_m": np.where(yields, 8.0, np.nan),
              "expert_state": np.array(["yield" if y else "go" for y in yields])}
    write_episode(path, arrays, {"scenario_class": scenario_class})


@pytest.fixture(scope="module")
def yield_data(tmp_path_factory):
    d = tmp_path_factory.mktemp("yield_ds")
    rng = np.random.default_rng(7)
    for e in range(6):
        _episode(d / f"ep_{e:06d}.npz", rng, rng.random(24) < 0.4)
    # frames the head must not train on: a highway scene and a follow_lane command
    _episode(d / "ep_000006.npz", rng, np.ones(10, bool), scenario_class="multi_lane")
    _episode(d / "ep_000007.npz", rng, np.ones(10, bool), command="follow_lane")
    return d


CFG = YieldTrainConfig(iters=150, batch=32, lr=3e-3, val_interval=75, ckpt_interval=75, val_every_nth_episode=3)


@pytest.fixture(scope="module")
def plain_checkpoint(tmp_path_factory):
    """The shipped checkpoint without its yield head."""
    return shipped_checkpoint_without(tmp_path_factory.mktemp("plain_y") / "ck", "yield_head")


@pytest.fixture(scope="module")
def head_run(yield_data, tmp_path_factory, plain_checkpoint):
    out = tmp_path_factory.mktemp("yh") / "run"
    torch.manual_seed(0)
    res = train_yield_head(str(plain_checkpoint), [str(yield_data)], str(out), CFG, progress=False)
    return out, res


def test_the_shipped_checkpoint_carries_a_yield_head():
    pol = ContourDiffPolicy.from_checkpoint(DEFAULT_CHECKPOINT)
    assert pol.has_yield_head and pol.has_obstacle_head and pol.yield_head.config.threshold == 0.5
    y = pol.meta["yield_head"]
    assert y["val"]["step"] == y["train"]["iters"] and y["val"]["val_balanced_accuracy"] > 0.85
    assert y["frames_train"] > 10000


def test_the_head_learns_a_decision_the_image_shows(head_run):
    out, res = head_run
    # episodes 2 and 5 (and 8, absent) are validation; 6 and 7 are not junction frames
    assert res["frames_train"] == 4 * 24 and res["frames_val"] == 2 * 24
    v = res["val"]
    assert v["step"] == CFG.iters
    assert v["val_balanced_accuracy"] >= 0.95, v
    assert v["val_stop_mae_m"] < 1.5, v
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,loss,val_accuracy") and len(rows) == 3


def test_resume_after_kill_gives_the_same_head(head_run, yield_data, tmp_path, plain_checkpoint):
    out, _ = head_run
    src = str(plain_checkpoint)
    assert train_yield_head(src, [str(yield_data)], str(tmp_path / "b"), CFG, progress=False, stop_at=75) is None
    assert not (tmp_path / "b" / "checkpoint").exists()
    train_yield_head(src, [str(yield_data)], str(tmp_path / "b"), CFG, progress=False)
    _, _, ea = load_checkpoint(out / "checkpoint")
    _, _, eb = load_checkpoint(tmp_path / "b" / "checkpoint")
    heads = [k for k in ea if k.startswith("yield_head.")]
    assert len(heads) == 8
    for k in heads:
        torch.testing.assert_close(ea[k], eb[k], rtol=0, atol=0)
    with pytest.raises(ValueError, match="another configuration"):
        train_yield_head(src, [str(yield_data)], str(out), YieldTrainConfig(iters=7), progress=False)


def test_finetune_starts_from_the_checkpoints_head_and_commands_filter_frames(head_run, yield_data, tmp_path,
                                                                             plain_checkpoint):
    from dataclasses import replace

    out, _ = head_run
    src = ContourDiffPolicy.from_checkpoint(out / "checkpoint").yield_head
    # a fine-tune at a negligible learning rate keeps the source head (and its configuration)
    ft = replace(CFG, iters=2, lr=1e-12, val_interval=2, ckpt_interval=2, finetune=True, head=YieldHeadConfig(hidden=16))
    res = train_yield_head(str(out / "checkpoint"), [str(yield_data)], str(tmp_path / "ft"), ft, progress=False)
    assert res["config"]["hidden"] == src.config.hidden == 128 and res["train"]["finetune"]
    new = ContourDiffPolicy.from_checkpoint(tmp_path / "ft" / "checkpoint").yield_head
    for k, v in src.state_dict().items():
        torch.testing.assert_close(new.state_dict()[k], v, rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="no yield head to start from"):
        train_yield_head(str(plain_checkpoint), [str(yield_data)], str(tmp_path / "ft2"), ft, progress=False)
    # the data holds turn_left junction frames only
    with pytest.raises(ValueError, match="no train frames"):
        train_yield_head(str(plain_checkpoint), [str(yield_data)], str(tmp_path / "r"),
                         replace(CFG, commands=("turn_right",)), progress=False)
    with pytest.raises(ValueError, match="junction commands"):
        train_yield_head(str(plain_checkpoint), [str(yield_data)], str(tmp_path / "f"),
                         replace(CFG, commands=("follow_lane",)), progress=False)


def test_max_speed_keeps_the_slower_frames_only(yield_data, tmp_path, plain_checkpoint):
    from dataclasses import replace

    # episodes 0, 1, 3, 4 train and 2, 5 validate (CFG's split); frames at >= 4.5 m/s are dropped
    speeds = [np.load(yield_data / f"ep_{e:06d}.npz")["ego_speed"] for e in range(6)]
    want_train = sum(int((speeds[e] < 4.5).sum()) for e in (0, 1, 3, 4))
    want_val = sum(int((speeds[e] < 4.5).sum()) for e in (2, 5))
    assert 0 < want_train < 4 * 24 and 0 < want_val < 2 * 24
    cfg = replace(CFG, iters=2, val_interval=2, ckpt_interval=2, max_speed_mps=4.5)
    res = train_yield_head(str(plain_checkpoint), [str(yield_data)], str(tmp_path / "slow"), cfg, progress=False)
    assert (res["frames_train"], res["frames_val"]) == (want_train, want_val)
    assert res["train"]["max_speed_mps"] == 4.5
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="max_speed_mps"):
            train_yield_head(str(plain_checkpoint), [str(yield_data)], str(tmp_path / "bad"),
                             replace(cfg, max_speed_mps=bad), progress=False)


def test_a_checkpoint_with_a_yield_head_samples_the_same_corridors(head_run, yield_data, plain_checkpoint):
    out, _ = head_run
    plain = ContourDiffPolicy.from_checkpoint(plain_checkpoint)
    withh = ContourDiffPolicy.from_checkpoint(out / "checkpoint")
    assert withh.has_yield_head and not plain.has_yield_head and withh.has_obstacle_head
    w0, _, e0 = load_checkpoint(plain_checkpoint)
    w1, _, e1 = load_checkpoint(out / "checkpoint")
    for k in w0:
        assert torch.equal(w0[k], w1[k])
    for k in e0:  # the obstacle head and the templates travel unchanged
        assert torch.equal(e0[k], e1[k])
    z = np.load(yield_data / "ep_000002.npz")
    img = z["image"][:4]
    c0 = plain.predict(img, "turn_left", k=3, seed=5)
    c1, prob, (py, stop, f8) = withh.predict(img, "turn_left", k=3, seed=5, return_obstacles=True, yield_speed=3.0)
    np.testing.assert_array_equal(c0, c1)
    assert prob.shape == (4, 96, 384)
    p2, s2 = withh.predict_yield(img, "turn_left", 3.0)
    np.testing.assert_allclose(py, p2, atol=1e-6)
    np.testing.assert_allclose(stop, s2, atol=1e-5)
    assert py.shape == (4,) and stop.shape == (4,) and ((py > 0.5) == np.isfinite(z["yield_stop_m"][:4])).all()
    with pytest.raises(ValueError, match="no yield head"):
        plain.predict_yield(img, "turn_left", 3.0)
    with pytest.raises(ValueError, match="finite"):
        withh.predict_yield(img, "turn_left", float("nan"))
    cfg = json.loads((out / "checkpoint" / "config.json").read_text())
    assert cfg["yield_head"]["config"]["feature_hw"] == [12, 48] and "obstacle_head" in cfg


def test_the_planner_waits_where_the_head_says_at_a_junction_only(head_run, yield_data):
    from corridor_planner import CorridorPlanner, PlannerConfig

    out, _ = head_run
    pol = ContourDiffPolicy.from_checkpoint(out / "checkpoint")
    z = np.load(yield_data / "ep_000002.npz")
    ys = np.isfinite(z["yield_stop_m"])
    wait, go = int(np.flatnonzero(ys)[0]), int(np.flatnonzero(~ys)[0])
    cp = CorridorPlanner(policy=pol)
    p = cp.plan(z["image"][wait], "turn_left", speed=0.0, context="intersection")
    assert p.info["yield"]["decision"] == "yield" and p.info["external_stop_m"] == pytest.approx(p.info["yield"]["stop_m"])
    cp.reset()
    p = cp.plan(z["image"][go], "turn_left", speed=0.0, context="intersection")
    assert p.info["yield"]["decision"] == "go" and p.info["external_stop_m"] is None
    cp.reset()
    p = cp.plan(z["image"][wait], "turn_left", speed=0.0, context="multi_lane")
    assert p.info["yield"] is None and p.info["external_stop_m"] is None
    off = CorridorPlanner(policy=pol, config=PlannerConfig().with_overrides(["yield_stop.enabled=false"]))
    p = off.plan(z["image"][wait], "turn_left", speed=0.0, context="intersection")
    assert p.info["yield"] is None and p.info["external_stop_m"] is None


def test_yield_stop_line_commits_once_the_line_is_out_of_reach():
    cfg = YieldStopConfig(overshoot_m=0.0)  # commit_decel 4.5 m/s^2, car 5 m long
    assert yield_stop_line(0.4, 10.0, 5.0, cfg, 0.5) == (None, "go")
    assert yield_stop_line(0.9, 10.0, 5.0, cfg, 0.5) == (10.0, "yield")  # needs 25 / 15 = 1.7 m/s^2
    # 10 m/s needs 100 / (2 * 7.5) = 6.7 m/s^2 before a line 10 m ahead: committed
    assert yield_stop_line(0.9, 10.0, 10.0, cfg, 0.5) == (None, "committed")
    # at walking pace at (or just past) the line it holds
    assert yield_stop_line(0.9, 2.3, 0.4, cfg, 0.5) == (2.3, "yield")


def test_bench_yield_head_scores_every_junction_frame(head_run, yield_data, plain_checkpoint):
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "bench_yield_head", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_yield_head.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out, _ = head_run
    res = mod.bench([str(yield_data)], str(out / "checkpoint"))
    assert res["all"]["frames"] == 6 * 24 and set(res["per_command"]) == {"turn_left"}
    assert res["all"]["balanced_accuracy"] >= 0.95 and res["all"]["stop_mae_m"] < 1.5
    assert res["threshold"] == 0.5
    assert res["all"]["auc"] >= 0.95
    # every frame falls in one speed bin
    assert sum(r["frames"] for r in res["per_speed_mps"].values()) == res["all"]["frames"]
    json.dumps(res)
    # the training's held-out episodes only: every 3rd of the 6 turn_left episodes, as the head's
    val = mod.bench([str(yield_data)], str(out / "checkpoint"), split="val", val_every=3)
    assert val["split"].startswith("val") and val["all"]["frames"] == 2 * 24 == res["all"]["frames"] - 96
    with pytest.raises(ValueError, match="unknown split"):
        mod.bench([str(yield_data)], str(out / "checkpoint"), split="train")
    with pytest.raises(ValueError, match="no yield head"):
        mod.bench([str(yield_data)], str(plain_checkpoint))


def test_a_waiting_car_resumes_only_after_calm_calls_in_a_row():
    from corridor_planner.yield_stop import YieldGate

    g = YieldGate(YieldStopConfig(resume_threshold=0.2, resume_frames=3))
    assert YieldStopConfig().resume_threshold == 0.35 and YieldStopConfig().resume_frames == 3
    assert g.step(0.9, 3.0, 0.0, 0.5) == (3.0, "yield") and g.waiting
    # a flicker under the yield threshold but above the resume threshold holds the car
    assert g.step(0.4, 3.1, 0.0, 0.5) == (3.1, "hold")
    assert g.step(0.1, 3.1, 0.0, 0.5) == (3.1, "hold")
    assert g.step(0.1, 3.1, 0.0, 0.5) == (3.1, "hold")
    assert g.step(0.1, 3.1, 0.0, 0.5) == (None, "go") and not g.waiting  # the third calm call in a row
    # a moving car that was never stopped by the head goes at once
    g.reset()
    assert g.step(0.4, 12.0, 6.0, 0.5) == (None, "go")
    # overshoot: at 1.5 m/s with the line 0.1 m ahead it stops within 0.25 m: held with 1 m allowed
    assert yield_stop_line(0.9, 2.6, 1.5, YieldStopConfig(overshoot_m=0.0), 0.5)[1] == "committed"
    assert yield_stop_line(0.9, 2.6, 1.5, YieldStopConfig(overshoot_m=1.0), 0.5) == (2.6, "yield")


def test_a_standing_head_resumes_under_its_own_threshold():
    """YieldGate.step(standing_head=True): the standing head's resume threshold
    (standing_resume_threshold, 0.5) replaces resume_threshold (0.35); None keeps resume_threshold."""
    from corridor_planner.yield_stop import YieldGate

    assert YieldStopConfig().standing_resume_threshold == 0.5
    for standing_head, cfg, want in [(False, YieldStopConfig(), "hold"), (True, YieldStopConfig(), "go"),
                                     (True, YieldStopConfig(standing_resume_threshold=None), "hold")]:
        g = YieldGate(cfg)
        assert g.step(0.9, 3.0, 0.0, 0.6, standing_head) == (3.0, "yield")
        for _ in range(cfg.resume_frames - 1):  # the calm calls before the last one hold the car
            assert g.step(0.45, 3.0, 0.0, 0.6, standing_head) == (3.0, "hold")
        assert g.step(0.45, 3.0, 0.0, 0.6, standing_head)[1] == want, (standing_head, cfg)


def test_a_resumed_car_keeps_going_through_flickers_unless_the_head_is_sure():
    from corridor_planner.yield_stop import YieldGate

    assert YieldStopConfig().go_hold_frames == 20  # on by default (measured: the README's Closed loop)
    cfg = YieldStopConfig(resume_threshold=0.35, resume_frames=2, go_hold_frames=3, go_hold_until_mps=3.0,
                          go_hold_abort=0.95)
    g = YieldGate(cfg)
    assert g.step(0.9, 3.0, 0.0, 0.5) == (3.0, "yield")
    assert g.step(0.2, 3.0, 0.0, 0.5) == (3.0, "hold")
    assert g.step(0.2, 3.0, 0.0, 0.5) == (None, "go")  # resumed: the hold starts
    # a flicker above the threshold does not stop it for the next 3 calls
    assert g.step(0.8, 3.0, 0.2, 0.5) == (None, "going")
    assert g.step(0.3, 2.8, 0.5, 0.5) == (None, "go")
    assert g.step(0.8, 2.5, 0.9, 0.5) == (None, "going")
    # the hold is over: the same flicker stops it again
    assert g.step(0.8, 2.4, 1.0, 0.5) == (2.4, "yield")
    # a head that is nearly sure ends the hold at once
    g.reset()
    g.step(0.9, 3.0, 0.0, 0.5), g.step(0.2, 3.0, 0.0, 0.5), g.step(0.2, 3.0, 0.0, 0.5)
    assert g.step(0.97, 3.0, 0.2, 0.5) == (3.0, "yield") and g.going == 0
    # so does speed: at go_hold_until_mps the usual rules (here: committed) apply again
    g.reset()
    g.step(0.9, 3.0, 0.0, 0.5), g.step(0.2, 3.0, 0.0, 0.5), g.step(0.2, 3.0, 0.0, 0.5)
    assert g.step(0.8, 2.6, 3.5, 0.5) == (None, "committed")
    # without the hold the flicker stops the car at once
    g = YieldGate(YieldStopConfig(go_hold_frames=0))
    g.step(0.9, 3.0, 0.0, 0.5), g.step(0.2, 3.0, 0.0, 0.5), g.step(0.2, 3.0, 0.0, 0.5)
    assert g.step(0.8, 3.0, 0.2, 0.5) == (3.0, "yield")
    for bad, match in [(dict(go_hold_frames=-1), "go_hold_frames"), (dict(go_hold_frames=2.5), "go_hold_frames"),
                       (dict(go_hold_abort=1.5), "go_hold_abort")]:
        with pytest.raises(ValueError, match=match):
            YieldStopConfig(**bad)


def test_command_thresholds_apply_to_their_command_only(head_run, yield_data):
    from corridor_planner import CorridorPlanner, PlannerConfig

    cfg = YieldStopConfig(threshold=0.6, command_thresholds=[["turn_right", 0.15]])
    assert cfg.command_thresholds == (("turn_right", 0.15),)
    assert cfg.threshold_for("turn_right") == 0.15 and cfg.threshold_for("turn_left") == 0.6
    assert YieldStopConfig().threshold_for("turn_right") is None  # the head's own
    for bad, match in [([["reverse", 0.2]], "unknown command"), ([["turn_left", 1.5]], "probability"),
                       ([["turn_left", 0.2], ["turn_left", 0.3]], "named twice"), ([0.2], "pairs")]:
        with pytest.raises(ValueError, match=match):
            YieldStopConfig(command_thresholds=bad)
    # in the planner: a frame the head scores p, planned as turn_left with a threshold above p
    # for turn_left only, goes; with the head's own it yields
    out, _ = head_run
    pol = ContourDiffPolicy.from_checkpoint(out / "checkpoint")
    z = np.load(yield_data / "ep_000002.npz")
    wait = int(np.flatnonzero(np.isfinite(z["yield_stop_m"]))[0])
    p = CorridorPlanner(policy=pol).plan(z["image"][wait], "turn_left", speed=0.0, context="intersection")
    prob = p.info["yield"]["prob"]
    assert p.info["yield"]["decision"] == "yield" and 0.5 < prob < 1.0
    over = PlannerConfig().with_overrides([f'yield_stop.command_thresholds=[["turn_left", {min(1.0, prob + 1e-3)}]]'])
    cp = CorridorPlanner(policy=pol, config=over)
    assert cp.yield_threshold(pol, "turn_left") > prob and cp.yield_threshold(pol, "go_straight") == 0.5
    p = cp.plan(z["image"][wait], "turn_left", speed=0.0, context="intersection")
    assert p.info["yield"]["decision"] == "go" and p.info["yield"]["prob"] == pytest.approx(prob)
    over = PlannerConfig().with_overrides(['yield_stop.command_thresholds=[["turn_right", 0.99]]'])
    p = CorridorPlanner(policy=pol, config=over).plan(z["image"][wait], "turn_left", speed=0.0,
                                                       context="intersection")
    assert p.info["yield"]["decision"] == "yield"


def test_yield_sources_on_the_command_line():
    from closed_loop.planners import ContourDiffPlanner
    from closed_loop.run import contourdiff_options

    assert "yield_source" not in contourdiff_options("contourdiff", None, None, False, "none")
    assert contourdiff_options("contourdiff", None, None, False, "oracle")["yield_source"] == "oracle"
    assert contourdiff_options("oracle", None, None, False, "oracle") == {}  # other planners take none
    with pytest.raises(ValueError, match="yield-source"):
        contourdiff_options("contourdiff", None, None, False, "psychic")
    with pytest.raises(ValueError, match="yield_source"):
        ContourDiffPlanner(yield_source="psychic")
    # oracle_any: the oracle's gap check with the others swept along every route their lanes allow
    from closed_loop.scenarios import SCENARIOS, make_env

    assert contourdiff_options("contourdiff", None, None, False, "oracle_any")["yield_source"] == "oracle_any"
    env = make_env(SCENARIOS["intersection"], "go_straight", 0)
    for source, routes in (("oracle", "own"), ("oracle_any", "any"), ("oracle_priority", "priority")):
        pl = ContourDiffPlanner(yield_source=source)
        pl.reset(env, "go_straight", 0, SCENARIOS["intersection"])
        assert pl.yield_oracle.cfg.others_routes == routes
        assert pl.describe()["yield_source"] == source
    env.close()


def test_decision_weights_balance_each_group():
    from perception.yield_head import decision_weights

    # standing frames: 3 wait, 1 go; moving: 1 wait, 3 go; plus a group with one decision only
    wait = torch.tensor([1, 1, 1, 0, 1, 0, 0, 0, 1, 1], dtype=torch.bool)
    group = torch.tensor([0, 0, 0, 0, 1, 1, 1, 1, 2, 2])
    w = decision_weights(wait, group)
    assert float(w.mean()) == pytest.approx(1.0)
    for g in (0, 1):
        m = group == g
        assert float(w[m & wait].sum()) == pytest.approx(float(w[m & ~wait].sum()))
        assert float(w[m].sum()) == pytest.approx(float(w[group == 0].sum()))  # groups keep their share
    assert float(w[8]) == pytest.approx(float(w[9]))
    assert float(w[0]) == pytest.approx(float(w[3]) / 3)  # the rarer decision of a group weighs more
