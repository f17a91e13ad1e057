import json

import torch

from perception.camera import default_rig
from perception.checkpoint import save_checkpoint
from perception.diffusion import SchedulerConfig
from perception.evaluate import KEYS, VARIANTS, evaluate
from perception.model import ContourDiff, ModelConfig

TINY = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16))


def test_evaluate_writes_the_paper_tables(tiny_dataset, tmp_path):
    torch.manual_seed(0)
    m = ContourDiff(TINY)
    cfg = {"method": "contourdiff", "model": TINY.to_dict(), "scheduler": SchedulerConfig().to_dict(),
           "rig": default_rig().to_dict()}
    save_checkpoint(tmp_path / "ck", m.state_dict(), cfg, extra={"templates": torch.zeros(6, 50, 2)})
    out = tmp_path / "ev" / "out.json"
    evaluate(str(tiny_dataset), str(out), checkpoint=str(tmp_path / "ck"), max_frames=3, k=2, progress=False)
    res = json.loads(out.read_text())
    assert res["frames"] == 3
    assert set(KEYS) <= set(res["methods"]["contourdiff"])
    for m, r in res["methods"].items():  # Table I per scenario class: the frames add up, the base sampler's IoU
        assert sum(s["frames"] for s in r["scenarios"].values()) == r["frames"] == 3
    assert res["methods"]["contourdiff"]["scenarios"] == res["variants"]["base"]["scenarios"]
    assert "IoU per scenario class" in out.with_suffix(".md").read_text()
    for m, r in res["methods"].items():  # ... and per episode command: the frames add up, the mean is the frames'
        assert sum(c["frames"] for c in r["commands"].values()) == 3
        assert abs(sum(c["iou"] * c["frames"] for c in r["commands"].values()) / 3 - r["iou"]) < 1e-9
    assert "IoU per episode command" in out.with_suffix(".md").read_text()
    for v in VARIANTS:
        r = res["variants"][v]
        assert set(KEYS) <= set(r) and r["scenarios"]
        assert all({"iou", "dd_mean", "dd_std", "dd_extent"} <= set(s) for s in r["scenarios"].values())
        assert 0.0 <= r["iou"] <= 1.0
    assert "command_accuracy" in res and "command_accuracy_per_command" in res
    assert out.with_suffix(".md").exists() and (out.parent / "out_grid.png").exists()


def test_contour_precision_bench_measures_the_label_passed_through(tiny_dataset, tmp_path):
    """benchmarks/bench_contour_precision.py on a v-prediction model whose head is zero (v = 0, so
    x0 = sqrt(alpha_bar) x_t): its x0 from the noised label is that noised label (shrunk by
    sqrt(alpha_bar), ~1 near t = 0), whose IoU falls as t grows; a bad schedule is refused."""
    import argparse
    import importlib.util
    from pathlib import Path

    import pytest

    spec = importlib.util.spec_from_file_location(
        "bench_contour_precision", Path(__file__).resolve().parents[1] / "benchmarks" / "bench_contour_precision.py")
    bench = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bench)
    torch.manual_seed(0)
    m = ContourDiff(TINY)
    cfg = {"method": "contourdiff", "model": TINY.to_dict(),
           "scheduler": SchedulerConfig(prediction_type="v_prediction").to_dict(), "rig": default_rig().to_dict()}
    save_checkpoint(tmp_path / "ck", m.state_dict(), cfg)
    out = tmp_path / "p.json"
    assert bench.main(["--data", str(tiny_dataset), "--checkpoint", str(tmp_path / "ck"), "--frames", "3", "--k", "2",
                       "--schedules", "49,0", "--lane-change-frames", "2", "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    x0, inp = res["x0_iou_at_t"], res["noised_label_iou_at_t"]
    assert inp["0"] > 0.85 and inp["0"] > inp["10"] > inp["25"] and inp["49"] < 0.6
    assert abs(x0["0"] - inp["0"]) < 0.01 and abs(x0["10"] - inp["10"]) < 0.03
    assert set(res["schedules"]["49,0"]) == {"base", "class_conditioned", "command_accuracy", "command_frames"}
    with pytest.raises(argparse.ArgumentTypeError, match="strictly decreasing"):
        bench.parse_schedule("0,49")
    lc = res["lane_changes"]  # the tiny set's change_lane_right episode
    assert 1 <= lc["frames"] <= 2 and len(lc["rows"]) == lc["frames"]
    for r in lc["rows"]:
        assert r["command"] == "change_lane_right" and r["label"]["command"] == "change_lane_right"
        assert r["label"]["lateral_m"] <= -1.5 and len(r["samples"]) == 2
