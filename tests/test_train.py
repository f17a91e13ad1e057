import json

import numpy as np
import pytest
import torch

from perception.checkpoint import load_checkpoint, load_tensors
from perception.commands import COMMANDS
from perception.model import ModelConfig
from perception.train import TrainConfig, train

TINY = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16))


def _cfg(method="contourdiff", iters=4):
    return TrainConfig(method=method, iters=iters, batch=4, samples_per_image=2, warmup=2, val_interval=100,
                       ckpt_interval=1, val_images=4, model=TINY)


def test_resume_after_kill_gives_the_same_weights(tiny_dataset, tmp_path):
    straight = train(str(tiny_dataset), str(tmp_path / "a"), _cfg(), progress=False)
    train(str(tiny_dataset), str(tmp_path / "b"), _cfg(), progress=False, stop_at=2)  # "killed" at step 2
    assert json.loads((tmp_path / "b" / "state.json").read_text())["step"] == 2
    resumed = train(str(tiny_dataset), str(tmp_path / "b"), _cfg(), progress=False)
    wa, ca, _ = load_checkpoint(straight)
    wb, cb, _ = load_checkpoint(resumed)
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k
    sa = load_tensors(tmp_path / "a" / "state.safetensors")
    sb = load_tensors(tmp_path / "b" / "state.safetensors")
    assert all(torch.equal(sa[k], sb[k]) for k in sa if k.startswith("model."))
    # the checkpoint carries what inference needs
    assert ca["rig"]["cameras"][0]["intrinsics"]["width"] == 128 and str(tiny_dataset) in ca["data"]["manifest_sha256"]
    assert (tmp_path / "a" / "metrics.csv").exists()
    assert not list(tmp_path.rglob("*.tmp"))


def test_other_config_on_the_same_run_is_refused(tiny_dataset, tmp_path):
    train(str(tiny_dataset), str(tmp_path / "r"), _cfg(iters=1), progress=False)
    with pytest.raises(ValueError, match="another configuration"):
        train(str(tiny_dataset), str(tmp_path / "r"), TrainConfig(iters=2, batch=8, model=TINY), progress=False)


@pytest.mark.parametrize("method", ["segmentation", "mask_diffusion"])
def test_baselines_train_and_load(tiny_dataset, tmp_path, method):
    from perception.baselines import load_baseline
    ck = train(str(tiny_dataset), str(tmp_path / method), _cfg(method, iters=2), progress=False)
    net, cfg = load_baseline(ck)
    assert cfg["method"] == method
    img = torch.zeros(1, 96, 384, 3, dtype=torch.uint8)
    assert net.predict_masks(img, k=2).shape == (1, 2, 96, 384)


def test_several_dataset_folders_are_concatenated(tiny_dataset, tmp_path):
    from perception.train import load_split
    one, val1, _ = load_split(str(tiny_dataset), _cfg())
    two, val2, split = load_split([str(tiny_dataset), str(tiny_dataset)], _cfg())
    assert len(two["image"]) == 2 * len(one["image"])
    assert torch.equal(two["contour"][len(one["image"]):], one["contour"])
    assert split["episodes"] == 4 and len(split["val_episodes"]) == 1  # one entry per distinct folder
    ck = train([str(tiny_dataset), str(tiny_dataset)], str(tmp_path / "m"), _cfg(iters=1), progress=False)
    _, cfg, _ = load_checkpoint(ck)
    assert cfg["data"]["dirs"] == [str(tiny_dataset)] * 2 and cfg["data"]["frames_train"] == len(two["image"])


def test_lane_change_tokens_from_the_label():
    """lane_change_tokens="label": a lane-change frame keeps its token only where its label shows
    that lane change (the one classifier); a straight label trains follow_lane; others unchanged."""
    from test_manoeuvre import path

    from perception.camera import default_rig
    from perception.commands import command_id
    from perception.labels import make_label
    from perception.train import training_command

    rig = default_rig()

    def contour(kind):
        P = path(kind, 60.0, 0.05)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P[:, :2], axis=0), axis=1))])
        q = 12.0 * 0.1 * np.arange(1, 41)
        fut = np.stack([np.interp(q, s, P[:, i]) for i in range(3)], 1)
        return make_label(rig, fut, np.zeros((0, 4, 2)), np.zeros((rig.height, rig.width), bool), 0.1).contour

    left, right, straight = contour("change_lane_left"), contour("change_lane_right"), contour("straight")
    cl, cr, fl = command_id("change_lane_left"), command_id("change_lane_right"), command_id("follow_lane")
    assert training_command(cl, left, rig) == cl and training_command(cr, right, rig) == cr
    assert training_command(cl, straight, rig) == fl and training_command(cr, left, rig) == fl
    assert training_command(command_id("turn_left"), straight, rig) == command_id("turn_left")
    with pytest.raises(ValueError, match="lane_change_tokens"):
        from perception.train import load_split
        load_split("nowhere", TrainConfig(lane_change_tokens="sometimes"))


def test_balanced_frame_weights():
    import torch

    from perception.train import frame_weights

    cmds = torch.tensor([0, 0, 0, 3, 4, 4])
    w = frame_weights(cmds)
    np.testing.assert_allclose(w.sum().item(), 1.0)
    # each command present carries a third of the weight, split equally among its frames
    for c, n in ((0, 3), (3, 1), (4, 2)):
        np.testing.assert_allclose(w[cmds == c].numpy(), np.full(n, 1 / (3 * n)), rtol=1e-12)
    g = torch.Generator().manual_seed(0)
    draws = cmds[torch.multinomial(w, 30000, replacement=True, generator=g)]
    share = torch.bincount(draws, minlength=5).double() / 30000
    np.testing.assert_allclose(share[[0, 3, 4]].numpy(), np.full(3, 1 / 3), atol=0.01)
    with pytest.raises(ValueError, match="non-empty"):
        frame_weights(torch.tensor([], dtype=torch.long))


def test_fine_tune_from_an_x0_checkpoint_to_v_prediction_starts_where_it_was(tiny_dataset, tmp_path):
    """--init-from: the x0 model's weights, its head negated for v (at the noisiest step v = -x0):
    before any step, the v model's x0 at t = T-1 is the x0 model's (up to sqrt(ab) x_t)."""
    from dataclasses import replace

    from perception.diffusion import DDIMScheduler, SchedulerConfig
    from perception.model import ContourDiff
    from perception.train import init_weights

    src = train(str(tiny_dataset), str(tmp_path / "x0"), _cfg(iters=3), progress=False)
    w, c, _ = load_checkpoint(src)
    assert c["scheduler"]["prediction_type"] == "sample"
    cfg_v = replace(_cfg(iters=3), init_from=str(src), final_timestep=12,
                    scheduler=SchedulerConfig(prediction_type="v_prediction"))
    m_x0, m_v = ContourDiff(TINY), ContourDiff(TINY)
    m_x0.load_state_dict(w)
    init_weights(m_v, cfg_v)
    assert torch.equal(m_v.head.weight, -m_x0.head.weight) and torch.equal(m_v.encoder.s2[0][0].weight,
                                                                           m_x0.encoder.s2[0][0].weight)
    g = torch.Generator().manual_seed(0)
    img = (torch.rand(2, 64, 128, 3, generator=g) * 255).to(torch.uint8)
    x = torch.randn(2, 50, 2, generator=g)
    t = torch.full((2,), 49)
    with torch.no_grad():
        out_x0 = m_x0.denoise(x, t, m_x0.encode(img))
        out_v = m_v.denoise(x, t, m_v.encode(img))
    sv = DDIMScheduler(SchedulerConfig(prediction_type="v_prediction", clip_sample=None))
    x0_v, _ = sv.split(out_v, 49, x)
    ab = sv.alphas_cumprod[49].item()
    assert ab < 1e-3 and torch.allclose(x0_v, out_x0, atol=3 * ab ** 0.5 * x.abs().max().item() + 1e-6)
    # the run trains from there and its checkpoint carries the sampler's final timestep
    ck = train(str(tiny_dataset), str(tmp_path / "v"), cfg_v, progress=False)
    _, cv, _ = load_checkpoint(ck)
    assert cv["scheduler"]["prediction_type"] == "v_prediction" and cv["sampling"] == {"final_timestep": 12}
    assert cv["train"]["init_from"] == str(src)
    with pytest.raises(ValueError, match="cannot start"):
        init_weights(ContourDiff(TINY), replace(cfg_v, scheduler=SchedulerConfig(prediction_type="epsilon")))


def test_fine_tune_adding_a_stride_4_map_starts_where_it_was(tiny_dataset, tmp_path):
    """--init-from a stride-8 checkpoint into a run with point_strides (8, 4): every weight is the
    checkpoint's, the new projection is zero (so the outputs are the checkpoint's), and it trains."""
    from dataclasses import replace

    from perception.model import ContourDiff
    from perception.train import init_weights

    src = train(str(tiny_dataset), str(tmp_path / "s8"), _cfg(iters=3), progress=False)
    w, _, _ = load_checkpoint(src)
    fine = replace(TINY, point_strides=(8, 4))
    cfg = replace(_cfg(iters=3), init_from=str(src), model=fine)
    m8, m84 = ContourDiff(TINY).eval(), ContourDiff(fine).eval()
    m8.load_state_dict(w)
    init_weights(m84, cfg)
    g = torch.Generator().manual_seed(0)
    img = (torch.rand(2, 64, 128, 3, generator=g) * 255).to(torch.uint8)
    x, t = torch.randn(2, 50, 2, generator=g), torch.tensor([3, 30])
    with torch.no_grad():
        assert torch.equal(m8.denoise(x, t, m8.encode(img)), m84.denoise(x, t, m84.encode(img)))
    ck = train(str(tiny_dataset), str(tmp_path / "s84"), cfg, progress=False)
    w84, c84, _ = load_checkpoint(ck)
    assert c84["model"]["point_strides"] == [8, 4]
    assert float(w84["point_feat_fine.0.weight"].abs().sum()) > 0.0  # it learned to use the map
    # the other way round (dropping a stride) is refused
    with pytest.raises(ValueError, match="may only append"):
        init_weights(ContourDiff(TINY), replace(_cfg(), init_from=str(ck)))


def test_a_run_saved_before_point_strides_existed_resumes(tiny_dataset, tmp_path):
    """state.json of an older run has no model.point_strides: it resumes as the default (8,), and
    to the same weights as a run never interrupted."""
    straight = train(str(tiny_dataset), str(tmp_path / "a"), _cfg(), progress=False)
    train(str(tiny_dataset), str(tmp_path / "b"), _cfg(), progress=False, stop_at=2)
    sj = tmp_path / "b" / "state.json"
    meta = json.loads(sj.read_text())
    del meta["config"]["model"]["point_strides"]
    sj.write_text(json.dumps(meta))
    resumed = train(str(tiny_dataset), str(tmp_path / "b"), _cfg(), progress=False)
    wa, _, _ = load_checkpoint(straight)
    wb, _, _ = load_checkpoint(resumed)
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_token_tuning_changes_only_the_tuned_commands_tokens(tiny_dataset, tmp_path):
    """--tune-commands: every weight and buffer of init_from is kept to the bit except the tuned
    command's token row, which moves; init_from's heads are kept; a bad request is refused."""
    from dataclasses import replace

    from perception.commands import COMMANDS

    from perception.checkpoint import save_checkpoint_with_head

    base = train(str(tiny_dataset), str(tmp_path / "base"), _cfg(iters=2), progress=False)
    src = tmp_path / "with_head"  # a head on the frozen features travels along: they are unchanged
    head = {"w": torch.arange(6.0).view(2, 3)}
    save_checkpoint_with_head(base, src, "yield_head.", "yield_head", head, {"config": {"threshold": 0.5}})
    w0, _, _ = load_checkpoint(src)
    cfg = replace(_cfg(iters=3), init_from=str(src), tune_commands=("change_lane_right",), lr=1e-2)
    ck = train(str(tiny_dataset), str(tmp_path / "tune"), cfg, progress=False)
    w1, c1, e1 = load_checkpoint(ck)
    assert torch.equal(e1["yield_head.w"], head["w"]) and c1["yield_head"] == {"config": {"threshold": 0.5}}
    assert c1["init_from_record"]["step"] == 2 and c1["init_from_record"]["train"]["iters"] == 2
    assert set(w1) == set(w0)
    for k in w0:
        if k != "cmd.weight":
            assert torch.equal(w0[k], w1[k]), k
    row = COMMANDS.index("change_lane_right")
    others = [i for i in range(w0["cmd.weight"].shape[0]) if i != row]
    assert torch.equal(w0["cmd.weight"][others], w1["cmd.weight"][others])
    assert (w0["cmd.weight"][row] - w1["cmd.weight"][row]).abs().max() > 1e-4
    assert c1["train"]["tune_commands"] == ["change_lane_right"] and "templates" in c1
    with pytest.raises(ValueError, match="unknown command"):
        train(str(tiny_dataset), str(tmp_path / "bad"), replace(cfg, tune_commands=("fly",)), progress=False)
    with pytest.raises(ValueError, match="init_from"):
        train(str(tiny_dataset), str(tmp_path / "bad2"), replace(cfg, init_from=None), progress=False)
    with pytest.raises(ValueError, match="no training frame"):
        train(str(tiny_dataset), str(tmp_path / "bad3"), replace(cfg, tune_commands=("turn_left",)), progress=False)


def test_tuning_the_unconditioned_token_keeps_every_command_s_samples(tiny_dataset, tmp_path):
    """--tune-commands none: only the unconditioned token's row moves, trained on every frame, so
    every command samples to the bit what init_from samples and the unconditioned sampler moves;
    "none" beside a command is refused."""
    from dataclasses import replace

    from perception.model import NULL_COMMAND
    from perception.policy import ContourDiffPolicy

    base = train(str(tiny_dataset), str(tmp_path / "base"), _cfg(iters=2), progress=False)
    cfg = replace(_cfg(iters=3), init_from=str(base), tune_commands=("none",), lr=1e-2)
    ck = train(str(tiny_dataset), str(tmp_path / "tune_null"), cfg, progress=False)
    w0, _, _ = load_checkpoint(base)
    w1, c1, _ = load_checkpoint(ck)
    for k in w0:
        if k != "cmd.weight":
            assert torch.equal(w0[k], w1[k]), k
    assert torch.equal(w0["cmd.weight"][:NULL_COMMAND], w1["cmd.weight"][:NULL_COMMAND])
    assert (w0["cmd.weight"][NULL_COMMAND] - w1["cmd.weight"][NULL_COMMAND]).abs().max() > 1e-4
    assert c1["train"]["tune_commands"] == ["none"]
    p0, p1 = ContourDiffPolicy.from_checkpoint(base), ContourDiffPolicy.from_checkpoint(ck)
    img = np.random.default_rng(0).integers(0, 255, (1, *p0.image_hw, 3), dtype=np.uint8)
    for cmd in COMMANDS:
        assert np.array_equal(p0.predict(img, cmd, k=2, seed=3), p1.predict(img, cmd, k=2, seed=3)), cmd
    assert not np.array_equal(p0.predict(img, None, k=2, seed=3), p1.predict(img, None, k=2, seed=3))
    with pytest.raises(ValueError, match="alone"):
        train(str(tiny_dataset), str(tmp_path / "bad"), replace(cfg, tune_commands=("none", "turn_left")),
              progress=False)


def test_validation_split_per_group_covers_every_group():
    from closed_loop.collect import CollectConfig, episode_job
    from perception.data import validation_episodes, validation_episodes_by_group

    # collect's round-robin schedule over the junction commands: every 12th episode is go_straight
    cfg = CollectConfig(commands=("turn_left", "turn_right", "go_straight"))
    cmds = [episode_job(i, cfg)[1] for i in range(240)]
    assert {cmds[e] for e in validation_episodes(240, 12)} == {"go_straight"}
    val = validation_episodes_by_group(cmds, 12)
    assert len(val) == 18
    assert {c: sum(cmds[e] == c for e in val) for c in set(cmds)} == {"turn_left": 6, "turn_right": 6, "go_straight": 6}
    # each held-out episode is its group's (12k + 11)-th
    for e in val:
        rank = sum(cmds[i] == cmds[e] for i in range(e))
        assert rank % 12 == 11
    # small groups keep their last episode; a group of one trains
    assert validation_episodes_by_group(["a", "a", "b", "a", "c"], 12) == {3}
    assert validation_episodes_by_group(["a", "b", "a", "b"], 12) == {2, 3}
