"""The obstacle head: scores on known shapes, training with resume, the checkpoint round trip, and
that a head leaves the corridors the checkpoint samples unchanged."""
import json

import numpy as np
import pytest
import torch
from conftest import shipped_checkpoint_without

from perception.checkpoint import load_checkpoint
from perception.obstacles import ObstacleTrainConfig, mask_scores, train_obstacle_head
from perception.policy import DEFAULT_CHECKPOINT, ContourDiffPolicy


def test_mask_scores_on_known_shapes():
    t = np.zeros((1, 10, 10), bool)
    t[0, 0:4, 0:5] = True  # 20 px
    p = np.zeros((1, 10, 10), np.float32)
    p[0, 0:4, 2:7] = 0.9  # 20 px, 12 of them on the target
    s = mask_scores(p, t)
    assert s["iou"] == pytest.approx(12 / 28) and s["precision"] == pytest.approx(0.6) and s["recall"] == pytest.approx(0.6)
    assert np.isnan(mask_scores(np.zeros((1, 4, 4)), np.zeros((1, 4, 4), bool))["iou"])
    with pytest.raises(ValueError, match="shape"):
        mask_scores(np.zeros((1, 4, 4)), np.zeros((1, 4, 5), bool))


CFG = ObstacleTrainConfig(iters=6, batch=8, val_interval=3, ckpt_interval=3, frame_stride=3)


@pytest.fixture(scope="module")
def plain_checkpoint(tmp_path_factory):
    """The shipped checkpoint without its obstacle head."""
    return shipped_checkpoint_without(tmp_path_factory.mktemp("plain") / "ck", "obstacle_head")


@pytest.fixture(scope="module")
def head_run(tiny_dataset, tmp_path_factory, plain_checkpoint):
    out = tmp_path_factory.mktemp("oh") / "run"
    res = train_obstacle_head(str(plain_checkpoint), [str(tiny_dataset)], str(out), CFG, progress=False)
    return out, res


def test_the_shipped_checkpoint_carries_a_head():
    pol = ContourDiffPolicy.from_checkpoint(DEFAULT_CHECKPOINT)
    assert pol.has_obstacle_head and pol.obstacle_head.config.threshold == 0.5
    v = pol.meta["obstacle_head"]["val"]
    assert v["step"] == pol.meta["obstacle_head"]["train"]["iters"] and v["precision"] > 0.7 and v["recall"] > 0.7


def test_resume_after_kill_gives_the_same_head(head_run, tiny_dataset, tmp_path, plain_checkpoint):
    out, res = head_run
    src = str(plain_checkpoint)
    assert train_obstacle_head(src, [str(tiny_dataset)], str(tmp_path / "b"), CFG, progress=False, stop_at=4) is None
    assert not (tmp_path / "b" / "checkpoint").exists()
    train_obstacle_head(src, [str(tiny_dataset)], str(tmp_path / "b"), CFG, progress=False)
    wa, _, ea = load_checkpoint(out / "checkpoint")
    wb, _, eb = load_checkpoint(tmp_path / "b" / "checkpoint")
    heads = [k for k in ea if k.startswith("obstacle_head.")]
    assert len(heads) == 6
    for k in heads:
        torch.testing.assert_close(ea[k], eb[k], rtol=0, atol=0)
    # the contour model's weights are copied unchanged
    w0, _, _ = load_checkpoint(plain_checkpoint)
    for k in w0:
        assert torch.equal(w0[k], wa[k])
    assert res["frames_train"] > 0 and res["frames_val"] > 0 and 0.0 <= res["val"]["iou"] <= 1.0
    rows = (out / "metrics.csv").read_text().strip().splitlines()
    assert rows[0].startswith("step,loss,iou") and len(rows) == 3  # steps 3 and 6
    with pytest.raises(ValueError, match="another configuration"):
        train_obstacle_head(src, [str(tiny_dataset)], str(out), ObstacleTrainConfig(iters=7, batch=8), progress=False)


def test_a_checkpoint_with_a_head_samples_the_same_corridors(head_run, tiny_dataset, plain_checkpoint):
    out, _ = head_run
    plain = ContourDiffPolicy.from_checkpoint(plain_checkpoint)
    withh = ContourDiffPolicy.from_checkpoint(out / "checkpoint")
    assert withh.has_obstacle_head and not plain.has_obstacle_head
    z = np.load(sorted(tiny_dataset.glob("ep_*.npz"))[0])
    img = z["image"][:2]
    c0 = plain.predict(img, "turn_right", k=3, seed=5)
    c1, prob = withh.predict(img, "turn_right", k=3, seed=5, return_obstacles=True)
    np.testing.assert_array_equal(c0, c1)
    assert prob.shape == (2, 96, 384) and prob.dtype == np.float32 and 0.0 <= prob.min() <= prob.max() <= 1.0
    np.testing.assert_allclose(withh.predict_obstacles(img), prob, atol=1e-6)
    # guidance with the predicted mask is guidance with that mask
    thr = withh.obstacle_head.config.threshold
    g1 = withh.predict(img, None, k=3, seed=5, obstacle_masks="predicted")
    g2 = withh.predict(img, None, k=3, seed=5, obstacle_masks=prob > thr)
    np.testing.assert_array_equal(g1, g2)
    with pytest.raises(ValueError, match="no obstacle head"):
        plain.predict_obstacles(img)
    with pytest.raises(ValueError, match="predicted"):
        withh.predict(img, None, k=1, obstacle_masks="guess")
    cfg = json.loads((out / "checkpoint" / "config.json").read_text())
    assert cfg["obstacle_head"]["config"]["threshold"] == thr and cfg["obstacle_head"]["data"] == [str(tiny_dataset)]


def test_evaluate_scores_the_head_and_guides_with_its_mask(head_run, tiny_dataset, tmp_path):
    from perception.evaluate import evaluate

    out, _ = head_run
    res = evaluate(str(tiny_dataset), str(tmp_path / "e.json"), checkpoint=str(out / "checkpoint"), max_frames=2, k=2,
                   progress=False)
    assert set(res["obstacle_head"]) == {"iou", "precision", "recall", "threshold"}
    v = res["variants"]["obstacle_guidance_predicted"]
    assert v["frames"] == 2 and 0.0 <= v["iou"] <= 1.0
    assert "Obstacle head" in (tmp_path / "e.md").read_text()
