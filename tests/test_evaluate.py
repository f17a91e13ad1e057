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
    for v in VARIANTS:
        r = res["variants"][v]
        assert set(KEYS) <= set(r) and r["scenarios"]
        assert all({"iou", "dd_mean", "dd_std", "dd_extent"} <= set(s) for s in r["scenarios"].values())
        assert 0.0 <= r["iou"] <= 1.0
    assert "command_accuracy" in res and "command_accuracy_per_command" in res
    assert out.with_suffix(".md").exists() and (out.parent / "out_grid.png").exists()
