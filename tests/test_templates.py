"""Noise templates (perception.templates): the K canonical labels nearest the medoid."""
import numpy as np
import pytest
import torch

from perception.camera import default_rig
from perception.commands import COMMANDS
from perception.templates import TemplateConfig, command_templates, medoid_mean


def _cluster(centre, n, spread, rng):
    return centre[None] + rng.normal(0, spread, (n, 50, 2))


def test_medoid_mean_averages_the_k_labels_nearest_the_medoid():
    rng = np.random.default_rng(0)
    a = np.zeros((50, 2))
    b = np.full((50, 2), 0.5)
    x = np.concatenate([_cluster(a, 12, 0.01, rng), _cluster(b, 5, 0.01, rng)])
    t = medoid_mean(x, k=8)
    assert np.abs(t - a).max() < 0.02  # the majority's typical contour
    d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1)).mean(-1)
    near = np.argsort(d[np.argmin(d.sum(1))])[:8]
    assert np.array_equal(t, x[near].mean(0)) and set(near) <= set(range(12))
    assert np.allclose(medoid_mean(x, k=None), x.mean(0)) and np.allclose(medoid_mean(x, k=100), x.mean(0))
    assert np.abs(x.mean(0) - a).max() > 0.1  # the plain mean is pulled towards the minority
    with pytest.raises(ValueError, match="NaN"):
        medoid_mean(np.full((3, 50, 2), np.nan), k=2)
    with pytest.raises(ValueError, match="non-empty"):
        medoid_mean(np.zeros((0, 50, 2)), k=2)
    with pytest.raises(ValueError, match="k must be"):
        TemplateConfig(k=0)


def test_all_label_templates_are_the_per_command_means_and_canonical_ones_need_the_rig():
    rng = np.random.default_rng(1)
    x = rng.normal(0, 0.3, (30, 50, 2)).astype(np.float32)
    c = np.array([i % 3 for i in range(30)])  # turn_left, turn_right, go_straight only
    tpl, info = command_templates(torch.from_numpy(x), torch.from_numpy(c), None, TemplateConfig(canonical=False, k=None))
    assert tpl.shape == (6, 50, 2) and tpl.dtype == torch.float32
    for cid in range(3):
        assert torch.allclose(tpl[cid], torch.from_numpy(x[c == cid].mean(0)), atol=1e-6)
        assert info[COMMANDS[cid]] == {"labels": 10, "canonical": 0, "used": 10, "source": "all", "manoeuvre": None}
    assert torch.allclose(tpl[4], torch.from_numpy(x.mean(0)), atol=1e-6) and info["change_lane_left"]["source"] == "overall"
    with pytest.raises(ValueError, match="rig"):
        command_templates(x, c, None, TemplateConfig())
    with pytest.raises(ValueError, match="need contours"):
        command_templates(x, c[:5], None, TemplateConfig(canonical=False))


def test_canonical_templates_keep_the_labels_that_show_the_command(tiny_dataset):
    """On real labels (a lane change and a right turn): only the labels the one classifier calls the
    command are averaged, and with k = 1 the template is one of them (so it is the command)."""
    from perception.data import CorridorDataset
    from perception.manoeuvre import classify_contour, family_of

    ds = CorridorDataset(tiny_dataset, only_valid=True)
    x = np.stack([ds[i]["contour"] for i in range(len(ds))])
    c = np.array([ds[i]["command"] for i in range(len(ds))])
    rig = default_rig()
    tpl, info = command_templates(x, c, rig, TemplateConfig(k=4))
    _, info1 = command_templates(x, c, rig, TemplateConfig(k=1))  # the medoid: one canonical label
    for name in ("change_lane_right", "turn_right"):
        cid = COMMANDS.index(name)
        canon = [classify_contour(ct, rig, family_of(name)).command == name for ct in x[c == cid]]
        assert info[name]["labels"] == int((c == cid).sum()) and info[name]["canonical"] == sum(canon)
        if sum(canon):
            assert info[name]["source"] == "canonical" and info[name]["used"] == min(4, sum(canon))
            assert info1[name]["manoeuvre"] == name
