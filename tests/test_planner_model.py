"""plan(image, command) end to end through a (tiny, random-weight) ContourDiff checkpoint."""
import numpy as np
import pytest
import torch

from corridor_planner import CorridorPlanner, MPCConfig, Plan, PlannerConfig
from perception.camera import default_rig
from perception.checkpoint import save_checkpoint
from perception.diffusion import SchedulerConfig
from perception.model import ContourDiff, ModelConfig

SMALL = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(0)
    m = ContourDiff(SMALL).eval()
    for p in m.head.parameters():  # the head starts at zero; give it weights so samples differ
        torch.nn.init.normal_(p, std=0.1)
    folder = tmp_path_factory.mktemp("ck") / "contourdiff"
    cfg = {"method": "contourdiff", "model": SMALL.to_dict(), "scheduler": SchedulerConfig().to_dict(),
           "rig": default_rig().to_dict()}
    # templates: a plausible corridor (a trapezoid from the bottom centre) for every command
    t = np.linspace(0, 1, 50, endpoint=False)
    tpl = np.stack([0.3 * np.cos(2 * np.pi * t), 0.6 + 0.35 * np.sin(2 * np.pi * t)], 1)
    save_checkpoint(folder, m.state_dict(), cfg, extra={"templates": torch.tensor(tpl, dtype=torch.float32).repeat(6, 1, 1)})
    return folder


def _image(rig, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (rig.height, rig.width, 3), dtype=np.uint8)


CFG = PlannerConfig(torch_threads=1)  # one thread: deterministic timing on a busy 2-core machine


def test_plan_runs_the_model_end_to_end(checkpoint):
    n_threads = torch.get_num_threads()
    pl = CorridorPlanner(config=CFG, checkpoint=checkpoint)
    assert pl.policy is None and pl.model_loads == 0  # loaded lazily
    p = pl.plan(_image(pl.rig), "turn_left", speed=8.0)
    T = MPCConfig().horizon
    assert isinstance(p, Plan) and isinstance(p.status, str) and p.status
    assert len(p.candidates) == 6 and p.states.shape == (T + 1, 4) and p.controls.shape == (T, 2)
    assert np.all(np.isfinite(p.states))
    assert all(c.contour is not None and c.contour.shape == (50, 2) for c in p.candidates)
    assert p.timings["model"] > 0.0 and "model_load" in p.timings and p.timings["total"] >= p.timings["model"]
    # the model is loaded once per planner; later calls reuse it
    p2 = pl.plan(_image(pl.rig, 1), 1, speed=5.0)
    assert pl.model_loads == 1 and "model_load" not in p2.timings and len(p2.candidates) == 6
    assert torch.get_num_threads() == n_threads  # restored after sampling
    # samples are seeded per frame: a fresh planner reproduces the first frame
    p3 = CorridorPlanner(config=CFG, checkpoint=checkpoint).plan(_image(pl.rig), "turn_left", speed=8.0)
    assert np.array_equal(np.stack([c.contour for c in p.candidates]), np.stack([c.contour for c in p3.candidates]))


def test_template_samples_and_bad_inputs(checkpoint):
    pl = CorridorPlanner(config=PlannerConfig(k=6, template_samples=2, torch_threads=1), checkpoint=checkpoint)
    p = pl.plan(_image(pl.rig), "change_lane_left", speed=20.0)
    assert len(p.candidates) == 6
    with pytest.raises(ValueError, match="shape"):
        pl.plan(np.zeros((10, 10, 3), np.uint8), "turn_left", speed=5.0)
    with pytest.raises(ValueError, match="command"):
        pl.plan(_image(pl.rig), "fly", speed=5.0)
    with pytest.raises(ValueError, match="template_samples"):
        CorridorPlanner(config=PlannerConfig(k=3, template_samples=4))
