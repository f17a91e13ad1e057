"""Benchmark aggregation (Wilson intervals, pooled latency), sharding and merging."""
import json

import numpy as np
import pytest

from closed_loop.benchmark import aggregate, episode_list, main, merge, parse_seeds, parse_shard, write_outputs
from closed_loop.metrics import wilson_interval


def _rec(planner, command, seed, collision=False, offroad=False, success=True, lat=(10.0, 20.0), faults="none",
         fallbacks=0):
    return {"config": {"planner": planner, "command": command, "seed": seed, "traffic": 1.0, "faults": faults,
                       "max_steps": 100},
            "outcome": "collision" if collision else "success" if success else "timeout",
            "collision": collision, "collision_kind": "rear_ended" if collision else None, "offroad": offroad,
            "command_completed": success and not collision, "steps": len(lat), "sim_time_s": 0.1 * len(lat),
            "min_ttc_s": None if not collision else 0.0, "progress_m": 50.0, "mean_speed_mps": 5.0,
            "jerk_rms_mps3": 1.0, "fallbacks": fallbacks,
            "fallback_reasons": {"deadline": fallbacks} if fallbacks else {}, "latencies_ms": list(lat)}


def test_rates_wilson_and_pooled_latency():
    recs = [_rec("oracle", "turn_left", s, collision=s < 2, offroad=s == 5, success=s >= 3,
                 lat=(float(s), 100.0 + s), fallbacks=s % 2) for s in range(10)]
    recs += [_rec("oracle", "go_straight", s) for s in range(4)]
    res = aggregate(recs)["none"]["oracle"]
    g = res["turn_left"]
    assert g["episodes"] == 10
    assert g["collision_rate"] == 0.2 and g["collision_count"] == 2
    assert g["collision_rate_ci95"] == pytest.approx(list(wilson_interval(2, 10)))
    assert g["offroad_rate"] == 0.1 and g["offroad_rate_ci95"] == pytest.approx(list(wilson_interval(1, 10)))
    assert g["success_rate"] == 0.7 and g["rear_ended_count"] == 2
    pooled = np.array([[float(s), 100.0 + s] for s in range(10)]).ravel()
    assert g["latency_p95_ms"] == pytest.approx(np.percentile(pooled, 95))
    assert g["fallbacks"] == 5 and g["episodes_with_fallback"] == 5 and g["fallback_reasons"] == {"deadline": 5}
    assert g["steps"] == 20 and g["fallback_step_rate"] == 0.25
    assert res["go_straight"]["collision_rate"] == 0.0
    assert res["go_straight"]["collision_rate_ci95"] == pytest.approx(list(wilson_interval(0, 4)))
    assert res["all"]["episodes"] == 14 and res["all"]["collision_count"] == 2


def test_output_document_has_the_required_keys(tmp_path):
    recs = [_rec(p, c, s) for p in ("oracle", "lane") for c in ("turn_left", "follow_lane") for s in range(3)]
    recs += [_rec("oracle", "turn_left", s, faults="blank:0.1", success=False) for s in range(3)]
    doc = write_outputs(recs, {"traffic": 1.0, "seeds_spec": "0:3"}, tmp_path / "b.json", make_plots=True)
    on_disk = json.loads((tmp_path / "b.json").read_text())
    for p in ("oracle", "lane"):
        for c in ("turn_left", "follow_lane"):
            g = on_disk["results"][p][c]
            assert {"episodes", "collision_rate", "offroad_rate", "success_rate", "latency_p95_ms"} <= set(g)
    assert on_disk["results_by_fault"]["blank:0.1"]["oracle"]["turn_left"]["success_rate"] == 0.0
    assert on_disk["config"]["results_fault_setting"] == "none"
    md = (tmp_path / "b.md").read_text()
    assert "| oracle | turn_left | 3 |" in md and "## Faults: blank:0.1" in md
    for suffix in ("_rates.png", "_latency.png", "_faults.png"):
        assert (tmp_path / f"b{suffix}").stat().st_size > 1000
    assert doc["results"] == on_disk["results"]


def test_seeds_shards_and_episode_order():
    assert parse_seeds("3:6") == [3, 4, 5] and parse_seeds("7") == [7] and parse_seeds("1,4") == [1, 4]
    for bad in ("5:5", "a:b", "x"):
        with pytest.raises(ValueError):
            parse_seeds(bad)
    assert parse_shard("1/3") == (1, 3) and parse_shard(None) == (0, 1)
    for bad in ("3/3", "1", "-1/2"):
        with pytest.raises(ValueError):
            parse_shard(bad)
    jobs = episode_list(["oracle", "lane"], ["turn_left", "go_straight"], [0, 1, 2], ["none", "noise:8"])
    assert len(jobs) == 24 and jobs == episode_list(["oracle", "lane"], ["turn_left", "go_straight"], [0, 1, 2],
                                                    ["none", "noise:8"])
    shards = [jobs[i::3] for i in range(3)]
    assert sorted(sum(shards, [])) == sorted(jobs) and sum(len(s) for s in shards) == len(jobs)


def test_shards_merge_to_the_full_run(tmp_path):
    common = ["--commands", "go_straight", "--seeds", "0:3", "--planners", "expert", "--max-steps", "4",
              "--no-plots", "--quiet", "--torch-threads", "0"]
    assert main(common + ["--json", str(tmp_path / "full.json")]) == 0
    assert main(common + ["--json", str(tmp_path / "s0.json"), "--shard", "0/2"]) == 0
    assert main(common + ["--json", str(tmp_path / "s1.json"), "--shard", "1/2"]) == 0
    s0 = json.loads((tmp_path / "s0.json").read_text())
    assert [r["config"]["seed"] for r in s0["episodes"]] == [0, 2]
    assert main(["--merge", str(tmp_path / "s0.json"), str(tmp_path / "s1.json"), str(tmp_path / "s0.json"),
                 "--json", str(tmp_path / "merged.json"), "--no-plots"]) == 0
    full = json.loads((tmp_path / "full.json").read_text())["results"]["expert"]["go_straight"]
    merged = json.loads((tmp_path / "merged.json").read_text())["results"]["expert"]["go_straight"]
    assert merged["episodes"] == full["episodes"] == 3
    for k in ("collision_rate", "offroad_rate", "success_rate", "steps", "progress_m_mean"):
        assert merged[k] == full[k]
    recs, cfg = merge([str(tmp_path / "s0.json"), str(tmp_path / "s1.json")])
    assert len(recs) == 3 and cfg["merged_from"]


def test_planner_settings_from_the_command_line(tmp_path):
    """--planner-set KEY=VALUE reaches the MPC planners' PlannerConfig and the saved config: a
    selector that accepts no corridor shorter than 1 km makes the oracle fall back (brake) every
    step; a bad key is a clear error before anything runs."""
    common = ["--commands", "go_straight", "--seeds", "0", "--planners", "oracle", "--max-steps", "5",
              "--no-plots", "--quiet", "--torch-threads", "0"]
    assert main(common + ["--json", str(tmp_path / "base.json")]) == 0
    assert main(common + ["--json", str(tmp_path / "set.json"),
                          "--planner-set", "selector.min_usable_length_m=1000"]) == 0
    base = json.loads((tmp_path / "base.json").read_text())
    got = json.loads((tmp_path / "set.json").read_text())
    assert got["config"]["planner_overrides"] == ["selector.min_usable_length_m=1000"]
    assert got["episodes"][0]["config"]["planner_overrides"] == ["selector.min_usable_length_m=1000"]
    assert base["episodes"][0]["fallbacks"] == 0
    assert got["episodes"][0]["fallbacks"] == got["episodes"][0]["steps"] == 5
    assert main(common + ["--json", str(tmp_path / "bad.json"), "--planner-set", "selector.nope=1"]) == 2
    assert not (tmp_path / "bad.json").exists()


def test_planner_config_overrides():
    from corridor_planner import PlannerConfig

    c = PlannerConfig().with_overrides(["selector.stop_quantile=0.2", "repair_px=1", "mpc.iter_budget_warm=250",
                                        "mpc.rescue_without_trust=false"])
    assert (c.selector.stop_quantile, c.repair_px, c.mpc.iter_budget_warm, c.mpc.rescue_without_trust) == \
        (0.2, 1.0, 250, False)
    assert isinstance(c.repair_px, float) and PlannerConfig().selector.stop_quantile == 0.2
    assert PlannerConfig().with_overrides({"mpc.horizon": 30}).mpc.horizon == 30
    assert PlannerConfig().with_overrides(["selector.stop_quantile=null"]).selector.stop_quantile is None
    for bad, msg in ((["selector.nope=1"], "unknown planner setting 'selector.nope'"),
                     (["mpc=3"], "group of settings"), (["mpc.horizon=2.5"], "integer"),
                     (["mpc.rescue_without_trust=3"], "expected bool"), (["k"], "KEY=VALUE"),
                     (["repair_px=abc"], "finite number"), (["mpc.horizon=null"], "cannot be null")):
        with pytest.raises(ValueError, match=msg):
            PlannerConfig().with_overrides(bad)


def test_keep_crashed_is_recorded_and_the_two_worlds_do_not_merge(tmp_path):
    common = ["--commands", "go_straight", "--seeds", "0", "--planners", "expert", "--max-steps", "3",
              "--no-plots", "--quiet", "--torch-threads", "0"]
    assert main(common + ["--json", str(tmp_path / "towed.json")]) == 0
    assert main(common + ["--json", str(tmp_path / "kept.json"), "--keep-crashed"]) == 0
    towed = json.loads((tmp_path / "towed.json").read_text())
    kept = json.loads((tmp_path / "kept.json").read_text())
    assert towed["config"]["keep_crashed"] is False and kept["config"]["keep_crashed"] is True
    assert towed["config"]["scenarios"]["intersection"]["tow_crashed_after_s"] == 5.0
    assert towed["episodes"][0]["config"]["tow_crashed_after_s"] == 5.0
    assert kept["episodes"][0]["config"]["tow_crashed_after_s"] is None
    assert towed["episodes"][0]["towed_vehicles"] == 0
    with pytest.raises(ValueError, match="keep-crashed"):
        merge([str(tmp_path / "towed.json"), str(tmp_path / "kept.json")])
