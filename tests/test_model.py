import json

import numpy as np
import pytest
import torch

from perception.camera import default_rig
from perception.checkpoint import load_checkpoint, save_checkpoint
from perception.diffusion import SchedulerConfig
from perception.model import ContourDiff, ModelConfig
from perception.policy import ContourDiffPolicy, obstacle_fields

SMALL = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16))


def _model(seed=0, cfg=SMALL):
    torch.manual_seed(seed)
    m = ContourDiff(cfg).eval()
    for p in m.head.parameters():  # the head starts at zero; give it weights so outputs differ
        torch.nn.init.normal_(p, std=0.1)
    return m


def test_grid_sample_convention_hits_cell_centres():
    """A point at a feature cell's centre (normalized coords) samples exactly that cell."""
    m = _model()
    img = torch.randint(0, 255, (1, 96, 384, 3), dtype=torch.uint8)
    with torch.no_grad():
        ctx = m.encode(img)
    f8 = ctx.f8
    h, w = f8.shape[-2:]
    assert (h, w) == (12, 48)  # stride 8
    i, j = 5, 31
    u = (j + 0.5) / w * 2 - 1
    v = (i + 0.5) / h * 2 - 1
    s = torch.nn.functional.grid_sample(f8, torch.tensor([[[[u, v]]]]), align_corners=False)
    assert torch.allclose(s[0, :, 0, 0], f8[0, :, i, j], atol=1e-6)


def test_context_shared_by_samples_and_commands_matter():
    m = _model()
    imgs = torch.randint(0, 255, (2, 96, 384, 3), dtype=torch.uint8)
    with torch.no_grad():
        ctx = m.encode(imgs)
        c6 = m.select(ctx, torch.tensor([0, 0, 0, 1, 1, 1]))
        x = torch.randn(6, 50, 2)
        t = torch.full((6,), 10)
        out = m.denoise(x, t, c6, torch.tensor([0, 1, 6, 0, 1, 6]))
        # a sample's output depends on its own image only: same as encoding that image alone
        alone = m.denoise(x[3:4], t[3:4], m.encode(imgs[1:2]), torch.tensor([0]))
    assert out.shape == (6, 50, 2)
    assert torch.allclose(out[3], alone[0], atol=1e-5)
    assert not torch.allclose(out[0], out[1])  # the command token changes the output
    # the copy-free per-image context gives the same outputs as the copied rows
    with torch.no_grad():
        rep = m.denoise(x, t, m.repeat(ctx, 3), torch.tensor([0, 1, 6, 0, 1, 6]))
    assert torch.allclose(rep, out, atol=1e-5)
    with pytest.raises(ValueError, match="samples for a context"):
        m.denoise(x[:5], t[:5], m.repeat(ctx, 3))


def _policy(seed=0):
    m = _model(seed)
    return ContourDiffPolicy(m, SchedulerConfig(), default_rig(), templates=torch.zeros(6, 50, 2))


def test_predict_shapes_seeds_and_errors():
    pol = _policy()
    img = np.random.default_rng(0).integers(0, 255, (96, 384, 3), dtype=np.uint8)
    a = pol.predict(img, "turn_left", k=3, seed=1)
    b = pol.predict(img, "turn_left", k=3, seed=1)
    c = pol.predict(img, "turn_left", k=3, seed=2)
    assert a.shape == (1, 3, 50, 2) and a.dtype == np.float32
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert pol.predict(img, None, k=2, sampler="ddpm").shape == (1, 2, 50, 2)
    with pytest.raises(ValueError, match="uint8"):
        pol.predict(img.astype(np.float32))
    with pytest.raises(ValueError, match="rig is"):
        pol.predict(img[:50])
    with pytest.raises(ValueError, match="unknown command"):
        pol.predict(img, "fly")
    with pytest.raises(ValueError, match="unknown sampler"):
        pol.predict(img, sampler="euler")


def test_obstacle_guidance_pushes_points_out():
    # an x0-predicting model whose head is zero puts every point at the normalizer's mean,
    # (0, 0.3) -> pixel (191.5, 61.9): inside the obstacle below
    torch.manual_seed(0)
    pol = ContourDiffPolicy(ContourDiff(SMALL).eval(), SchedulerConfig(prediction_type="sample"), default_rig())
    img = np.full((96, 384, 3), 100, np.uint8)
    om = np.zeros((96, 384), bool)
    om[20:90, 100:300] = True  # a big obstacle in the middle
    f = obstacle_fields(om)
    assert f[0, 55, 200] > 30 and f[0, 0, 0] == 0

    def inside(cs):
        px = ((cs + 1) / 2 * np.array([384, 96]) - 0.5).round().astype(int)
        px = np.clip(px, 0, [383, 95])
        return om[px[..., 1], px[..., 0]].mean()

    free = pol.predict(img, None, k=6, seed=0)
    guided = pol.predict(img, None, k=6, seed=0, obstacle_masks=om)
    assert inside(guided) < 0.5 * inside(free) and inside(guided) < 0.05


def test_checkpoint_round_trip(tmp_path):
    pol = _policy(seed=3)
    cfg = {"method": "contourdiff", "model": SMALL.to_dict(), "scheduler": SchedulerConfig().to_dict(),
           "rig": default_rig().to_dict()}
    save_checkpoint(tmp_path / "ck", pol.model.state_dict(), cfg, extra={"templates": torch.ones(6, 50, 2)})
    w, c, extra = load_checkpoint(tmp_path / "ck")
    assert c == json.loads(json.dumps(cfg)) and torch.equal(extra["templates"], torch.ones(6, 50, 2))
    pol2 = ContourDiffPolicy.from_checkpoint(tmp_path / "ck")
    img = np.random.default_rng(1).integers(0, 255, (96, 384, 3), dtype=np.uint8)
    assert np.array_equal(pol.predict(img, 2, k=2), pol2.predict(img, 2, k=2))
    with pytest.raises(FileNotFoundError, match="not a checkpoint"):
        ContourDiffPolicy.from_checkpoint(tmp_path / "nothing")


def test_folded_batchnorm_gives_the_same_outputs():
    from perception.model import fuse_batchnorm
    m = _model(3)
    for mod in m.modules():  # non-trivial running statistics
        if isinstance(mod, torch.nn.BatchNorm2d):
            mod.running_mean.normal_(0.0, 0.3)
            mod.running_var.uniform_(0.5, 2.0)
    m.eval()
    f = fuse_batchnorm(m)
    assert not any(isinstance(x, torch.nn.BatchNorm2d) for x in f.modules())
    assert any(isinstance(x, torch.nn.BatchNorm2d) for x in m.modules())  # the original is untouched
    imgs = torch.randint(0, 255, (2, 96, 384, 3), dtype=torch.uint8)
    x, t = torch.randn(4, 50, 2), torch.full((4,), 7)
    with torch.no_grad():
        a = m.denoise(x, t, m.repeat(m.encode(imgs), 2))
        b = f.denoise(x, t, f.repeat(f.encode(imgs), 2))
    assert torch.allclose(a, b, atol=1e-4), (a - b).abs().max()


def test_classifier_free_guidance_weights():
    """w = 0 is the unconditioned sampler, w = 1 the plain conditioned one (same noise, same seed)."""
    from dataclasses import replace
    pol = _policy(4)
    img = np.random.default_rng(0).integers(0, 255, (96, 384, 3), dtype=np.uint8)
    plain = pol.predict(img, "turn_left", k=3, seed=5)
    uncond = pol.predict(img, None, k=3, seed=5)
    pol.sampling = replace(pol.sampling, command_scale=0.0)
    assert np.allclose(pol.predict(img, "turn_left", k=3, seed=5), uncond, atol=1e-5)
    pol.sampling = replace(pol.sampling, command_scale=2.0)
    guided = pol.predict(img, "turn_left", k=3, seed=5)
    assert not np.allclose(guided, plain, atol=1e-4)
    pol.sampling = replace(pol.sampling, command_scale=1.0)
    assert np.allclose(pol.predict(img, "turn_left", k=3, seed=5), plain)


def test_fine_point_strides_sample_their_own_maps():
    """point_strides=(8, 4, 2): the context carries the stride-4 and stride-2 maps (the encoder's
    own, one pass), each point samples them at its position, and their projections start at zero."""
    cfg = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16), point_strides=(8, 4, 2))
    m = _model(cfg=cfg)
    img = torch.randint(0, 255, (1, 96, 384, 3), dtype=torch.uint8)
    with torch.no_grad():
        ctx = m.encode(img)
        x = (img.permute(0, 3, 1, 2).float() / 255.0 - m.img_mean) / m.img_std
        f2 = m.encoder.s2(x)
        f4 = m.encoder.s4(f2)
    assert [tuple(f.shape[-2:]) for f in ctx.fine] == [(24, 96), (48, 192)]
    assert torch.allclose(ctx.fine[0], f4, atol=1e-6) and torch.allclose(ctx.fine[1], f2, atol=1e-6)
    assert all(float(p.detach().abs().sum()) == 0.0 for p in m.point_feat_fine.parameters())
    # with the projections at zero the output is the stride-8 model's; a weight on the stride-4 map
    # moves it, and only through that map
    base = _model(cfg=SMALL)
    base.load_state_dict({k: v for k, v in m.state_dict().items() if not k.startswith("point_feat_fine.")})
    xt, t = torch.randn(3, 50, 2), torch.full((3,), 7)
    with torch.no_grad():
        out = m.denoise(xt, t, m.repeat(ctx, 3))
        ref = base.denoise(xt, t, base.repeat(base.encode(img), 3))
        assert torch.allclose(out, ref, atol=1e-6)
        torch.nn.init.normal_(m.point_feat_fine[0].weight, std=0.5)
        moved = m.denoise(xt, t, m.repeat(ctx, 3))
        sel = m.denoise(xt, t, m.select(ctx, torch.tensor([0, 0, 0])))
    assert float((moved - out).abs().max()) > 1e-3
    assert torch.allclose(sel, moved, atol=1e-5)  # select() carries the fine maps as repeat() does
    # a point at a stride-4 cell centre samples exactly that cell
    i, j = 13, 70
    u, v = (j + 0.5) / 96 * 2 - 1, (i + 0.5) / 24 * 2 - 1
    s = torch.nn.functional.grid_sample(ctx.fine[0], torch.tensor([[[[u, v]]]]), align_corners=False)
    assert torch.allclose(s[0, :, 0, 0], ctx.fine[0][0, :, i, j], atol=1e-6)


@pytest.mark.parametrize("strides", [(4,), (8, 8), (8, 16), (4, 8, 8)])
def test_bad_point_strides_are_refused(strides):
    with pytest.raises(ValueError, match="point_strides"):
        ModelConfig(point_strides=strides)


def test_model_config_from_an_older_file_samples_stride_8_only():
    d = ModelConfig().to_dict()
    d.pop("point_strides")
    assert ModelConfig.from_dict(d).point_strides == (8,)
    assert ModelConfig.from_dict(json.loads(json.dumps(ModelConfig(point_strides=(8, 4)).to_dict()))).point_strides == (8, 4)


def test_fast_inference_gives_the_default_kernels_outputs():
    """SamplingConfig.fast_inference (oneDNN's fused linear layers, a channels-last encoder) changes
    the kernels, not the values: the same contours to float rounding, and autograd never takes it."""
    from dataclasses import replace

    from perception.model import linear
    cfg = ModelConfig(d_model=32, n_heads=2, n_layers=2, enc_channels=(8, 16, 16, 16), point_strides=(8, 4))
    torch.manual_seed(5)
    m = ContourDiff(cfg).eval()
    for p in list(m.head.parameters()) + [p for lin in m.point_feat_fine for p in lin.parameters()]:
        torch.nn.init.normal_(p, std=0.1)
    pol = ContourDiffPolicy(m, SchedulerConfig(), default_rig())
    assert pol.sampling.fast_inference and pol._net.fast_inference
    img = np.random.default_rng(2).integers(0, 255, (2, 96, 384, 3), dtype=np.uint8)
    fast = pol.predict(img, ["turn_left", None], k=3, seed=1)
    pol.sampling = replace(pol.sampling, fast_inference=False)
    plain = pol.predict(img, ["turn_left", None], k=3, seed=1)
    assert not pol._net.fast_inference and all(not b.fast for b in pol._net.blocks)
    # switched off, the encoder's convolutions are back in the default layout (torch's kernels as before)
    convs = [c.weight for c in pol._net.encoder.modules() if isinstance(c, torch.nn.Conv2d)]
    assert convs and all(w.is_contiguous() for w in convs)
    err = np.abs(fast - plain).max()
    assert 0.0 <= err < 1e-5, err
    assert np.abs(plain).max() > 0.1  # real contours, not zeros
    # the linear layer itself, with and without the fused GELU
    lin = torch.nn.Linear(32, 48)
    x = torch.randn(3, 7, 32)
    with torch.inference_mode():
        assert torch.allclose(linear(x, lin, fast=True), lin(x), atol=1e-5)
        assert torch.allclose(linear(x, lin, gelu=True, fast=True), torch.nn.functional.gelu(lin(x)), atol=1e-5)
    y = linear(x, lin, gelu=True, fast=True)  # autograd on: torch's own kernels, exactly
    assert y.requires_grad and torch.equal(y, torch.nn.functional.gelu(lin(x)))
