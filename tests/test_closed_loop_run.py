"""`python -m closed_loop.run`: short episodes write the JSON, plot and video with the expected keys."""
import json

import numpy as np
import pytest
import torch

from closed_loop.run import main

KEYS = {"config", "outcome", "collision", "collision_kind", "offroad", "offroad_steps", "command_completed",
        "steps", "min_ttc_s", "progress_m", "jerk_rms_mps3", "latency_ms", "cpu_ms", "fallbacks",
        "fallback_reasons", "statuses", "latencies_ms", "trace", "plans", "driven_xy"}
CONFIG_KEYS = {"command", "seed", "planner", "traffic", "faults", "scenario", "scenario_class", "max_steps",
               "policy_hz", "simulation_hz"}


def _read(path):
    rec = json.loads(path.read_text())
    assert KEYS <= set(rec), KEYS - set(rec)
    assert CONFIG_KEYS <= set(rec["config"]), CONFIG_KEYS - set(rec["config"])
    assert {"p50", "p95", "max", "mean"} <= set(rec["latency_ms"])
    return rec


@pytest.mark.parametrize("planner,command", [("expert", "turn_right"), ("oracle", "change_lane_left")])
def test_run_writes_json_and_plot(tmp_path, capsys, planner, command):
    out = tmp_path / "ep.json"
    rc = main(["--command", command, "--seed", "2", "--planner", planner, "--max-steps", "6", "--json", str(out),
               "--torch-threads", "0"])
    assert rc == 0
    rec = _read(out)
    assert rec["config"]["planner"] == planner and rec["config"]["max_steps"] == 6
    assert rec["steps"] == len(rec["trace"]) == len(rec["latencies_ms"]) <= 6
    assert rec["outcome"] in ("step_limit", "success", "collision")
    assert (tmp_path / "ep_trajectories.png").stat().st_size > 1000
    text = capsys.readouterr().out
    for word in ("outcome:", "collision:", "footprint off-road:", "command completed:", "min time-to-collision:",
                 "planner latency: p50", "fallbacks:", "crashed traffic towed: 0 car(s) (after 5 s)"):
        assert word in text
    assert rec["config"]["tow_crashed_after_s"] == 5.0 and rec["towed_vehicles"] == 0
    if planner == "oracle":
        assert rec["plans"] and len(rec["plans"][0]["xy"]) > 2  # planned trajectories for the plot


def test_run_video(tmp_path):
    cv2 = pytest.importorskip("cv2")
    out = tmp_path / "ep.mp4"
    assert main(["--command", "go_straight", "--planner", "oracle", "--max-steps", "3", "--video", str(out),
                 "--faults", "noise:5", "--torch-threads", "0"]) == 0
    cap = cv2.VideoCapture(str(out))
    n, w, h = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)), int(cap.get(3)), int(cap.get(4))
    assert n == 4 and w > 2 * h  # camera + top-down side by side; 3 steps and the end state
    assert (tmp_path / "ep_trajectories.png").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.mp4", "ep_trajectories.png"]  # no temporary left


def test_video_appears_under_its_name_only_when_closed(tmp_path):
    pytest.importorskip("cv2")
    from closed_loop.video import VideoWriter

    out = tmp_path / "v.mp4"
    w = VideoWriter(out, 10.0)
    for _ in range(3):
        w.add(None, None, np.zeros((60, 120, 3), np.uint8), ["line"])
    # while it is written (or after a kill) only a hidden temporary exists
    assert not out.exists() and len(list(tmp_path.glob(".v.*.partial.mp4"))) == 1
    w.close()
    assert out.stat().st_size > 0 and not list(tmp_path.glob(".v.*"))


@pytest.fixture(scope="module")
def tiny_checkpoint(tmp_path_factory):
    from perception.camera import default_rig
    from perception.checkpoint import save_checkpoint
    from perception.diffusion import SchedulerConfig
    from perception.model import ContourDiff, ModelConfig

    small = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16))
    torch.manual_seed(0)
    m = ContourDiff(small).eval()
    for p in m.head.parameters():
        torch.nn.init.normal_(p, std=0.1)
    folder = tmp_path_factory.mktemp("ck") / "tiny"
    cfg = {"method": "contourdiff", "model": small.to_dict(), "scheduler": SchedulerConfig().to_dict(),
           "rig": default_rig().to_dict(), "sampling": {"k": 3, "steps": 2}}
    save_checkpoint(folder, m.state_dict(), cfg, extra={"templates": torch.zeros(6, 50, 2)})
    return folder


def test_run_contourdiff_with_any_checkpoint(tmp_path, tiny_checkpoint):
    out = tmp_path / "cd.json"
    rc = main(["--command", "turn_left", "--planner", "contourdiff", "--checkpoint", str(tiny_checkpoint),
               "--max-steps", "3", "--json", str(out), "--faults", "blank:0.5", "--torch-threads", "0"])
    assert rc == 0
    rec = _read(out)
    assert rec["steps"] == 3 and rec["config"]["checkpoint"] == str(tiny_checkpoint)
    # random weights: whatever the corridors, every step is either planned or a counted fallback
    assert sum(rec["statuses"].values()) == 3
    assert all(np.isfinite(s["action"]).all() for s in rec["trace"])


def test_missing_checkpoint_is_a_clear_error(tmp_path, capsys):
    rc = main(["--command", "turn_left", "--planner", "contourdiff", "--checkpoint", str(tmp_path / "nope")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "checkpoint not found" in err and "--checkpoint" in err and "oracle" in err


def test_contourdiff_changes_one_lane_and_settles():
    """The shipped model driving change_lane_left (seed 9000): before the planner ended a lane change
    after one lane, the car went on across two more lanes (11 m) and timed out."""
    from closed_loop.run import EpisodeConfig, run_episode

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as closed_loop.run and the benchmark (--torch-threads 1)
    try:
        rec = run_episode(EpisodeConfig("change_lane_left", 9000, "contourdiff", max_steps=80), trace=True)
    finally:
        torch.set_num_threads(threads)
    y = np.array([t["pose"][1] for t in rec["trace"]])  # ISO world frame, left +
    assert rec["outcome"] == "success" and not rec["collision"] and not rec["offroad"]
    assert 3.0 < y[-1] - y[0] < 5.0  # one 4 m lane
