"""A yield head that compares the image with an earlier one: the driving logs store the earlier
images, the head learns a decision that only the motion shows (a one-image head cannot), the policy
and the planner feed it the features of the right earlier call."""
import json

import numpy as np
import pytest
import torch
from conftest import shipped_checkpoint_without

from closed_loop.collect import CollectConfig, collect
from closed_loop.dagger import DaggerConfig, dagger
from corridor_planner.yield_stop import YieldHistory
from perception.commands import command_id
from perception.data import write_episode
from perception.policy import ContourDiffPolicy
from perception.yield_head import YieldHead, YieldHeadConfig, YieldTrainConfig, train_yield_head


def test_logs_store_the_image_lag_steps_before_each_frame(tmp_path):
    cc = CollectConfig(seed=201, commands=("turn_left",), history_lag_steps=3)
    collect(tmp_path / "c", 1, cc, workers=1, progress=False)
    with np.load(tmp_path / "c" / "ep_000000.npz") as z:
        step, prev_step, img, prev = z["step"], z["prev_step"], z["image"], z["prev_image"]
        meta = json.loads(str(z["meta"]))
    assert meta["history_lag_steps"] == 3 and prev.shape == img.shape and prev.dtype == np.uint8
    np.testing.assert_array_equal(prev_step, np.maximum(step - 3, 0))
    logged = {int(s): j for j, s in enumerate(step)}
    both = [j for j, s in enumerate(prev_step) if int(s) in logged]
    assert len(both) >= 10  # turn_left logs every 3rd step: most earlier images are logged frames too
    for j in both:
        np.testing.assert_array_equal(prev[j], img[logged[int(prev_step[j])]])
    moving = [j for j in both if prev_step[j] < step[j]]
    assert np.mean([np.abs(prev[j].astype(int) - img[j]).mean() for j in moving]) > 1.0  # the scene moves
    # the DAgger loop (the expert driving) stores the same earlier images
    m = dagger(tmp_path / "d", 1, DaggerConfig(collect=cc, beta=1.0, max_steps=10), workers=1, progress=False)
    assert m["episodes"] == 1
    with np.load(tmp_path / "d" / "ep_000000.npz") as b:
        n = len(b["step"])
        np.testing.assert_array_equal(b["prev_step"], prev_step[:n])
        np.testing.assert_array_equal(b["prev_image"], prev[:n])
    with pytest.raises(ValueError, match="history_lag_steps"):
        CollectConfig(history_lag_steps=-1)


def test_history_keeps_the_call_closest_to_the_lag():
    h = YieldHistory()
    assert h.earlier(0.0, 0.3) is None
    for i in range(8):
        t = round(0.1 * i, 10)
        got = h.earlier(t, 0.3)
        # the call 0.3 s before, or the first call while the episode is younger
        assert got == (None if i == 0 else max(i - 3, 0)), (i, got)
        h.push(t, i, 0.3)
    assert len(h._items) <= 4  # only what the lag needs is kept
    with pytest.raises(ValueError, match="time went back"):
        h.push(0.2, 99, 0.3)
    h.reset()
    assert h.earlier(1.0, 0.3) is None


def _motion_episode(path, rng, T: int):
    """A bright block at the same kind of place in every image; it came from the left (moved right
    since the earlier image: "wait, 8 m") or from the right ("go"). One image cannot tell them apart."""
    wait = rng.random(T) < 0.5
    img = rng.integers(40, 90, size=(T, 96, 384, 3)).astype(np.uint8)
    prev = img.copy()
    x0 = rng.integers(100, 260, T)
    for j in range(T):
        img[j, 40:64, x0[j]:x0[j] + 24] = 250
        xp = x0[j] - 32 if wait[j] else x0[j] + 32
        prev[j, 40:64, xp:xp + 24] = 250
    arrays = {"image": img, "prev_image": prev, "command": np.full(T, command_id("turn_left"), np.int64),
              "ego_speed": np.zeros(T), "yield_stop_m": np.where(wait, 8.0, np.nan)}
    write_episode(path, arrays, {"scenario_class": "intersection", "history_lag_steps": 3, "dt": 0.1})


@pytest.fixture(scope="module")
def motion_runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("motion_ds")
    rng = np.random.default_rng(11)
    for e in range(6):
        _motion_episode(d / f"ep_{e:06d}.npz", rng, 28)
    ck = shipped_checkpoint_without(tmp_path_factory.mktemp("plain_h") / "ck", "yield_head")
    cfg = YieldTrainConfig(iters=200, batch=32, lr=3e-3, val_interval=100, ckpt_interval=100, val_every_nth_episode=3)
    out = {}
    for name, hist, head in (("one", False, YieldHeadConfig()), ("two", True, YieldHeadConfig()),
                             ("pix", True, YieldHeadConfig(input="pixels"))):
        torch.manual_seed(0)
        run = tmp_path_factory.mktemp(f"yh_{name}") / "run"
        res = train_yield_head(str(ck), [str(d)], str(run),
                               YieldTrainConfig(**{**cfg.__dict__, "history": hist, "head": head}), progress=False)
        out[name] = (run, res)
    return d, ck, out


def test_only_a_head_with_the_earlier_image_learns_the_motion(motion_runs):
    _, _, runs = motion_runs
    one, two = runs["one"][1], runs["two"][1]
    assert two["config"]["history_lag_s"] == pytest.approx(0.3) and one["config"]["history_lag_s"] is None
    assert two["val"]["val_balanced_accuracy"] >= 0.9, two["val"]
    assert one["val"]["val_balanced_accuracy"] <= 0.75, one["val"]
    # the same with a head that reads the pixels (its own CNN on the image and its difference)
    pix = runs["pix"][1]
    assert pix["config"]["input"] == "pixels" and tuple(pix["config"]["image_hw"]) == (96, 384)
    assert pix["config"]["history_lag_s"] == pytest.approx(0.3)
    assert pix["val"]["val_balanced_accuracy"] >= 0.9, pix["val"]


@pytest.mark.parametrize("name", ["two", "pix"])
def test_the_policy_feeds_the_earlier_features(motion_runs, name):
    d, _, runs = motion_runs
    pol = ContourDiffPolicy.from_checkpoint(runs[name][0] / "checkpoint")
    assert pol.yield_on_pixels == (name == "pix")
    assert pol.yield_history_lag_s == pytest.approx(0.3)
    z = np.load(d / "ep_000002.npz")
    img, prev = z["image"][:6], z["prev_image"][:6]
    p_img, s_img = pol.predict_yield(img, "turn_left", 0.0, history=prev)
    assert ((p_img > 0.5) == np.isfinite(z["yield_stop_m"][:6])).all()
    *_, (_, _, f8_prev) = pol.predict(prev, "turn_left", k=1, seed=0, yield_speed=0.0)
    if name == "pix":  # the head's input is the image itself, kept as a copy
        assert f8_prev.dtype == torch.uint8
        np.testing.assert_array_equal(f8_prev.numpy(), prev)
        buf = prev.copy()
        *_, (_, _, kept) = pol.predict(buf, "turn_left", k=1, seed=0, yield_speed=0.0)
        buf[:] = 0  # the caller reuses its buffer
        np.testing.assert_array_equal(kept.numpy(), prev)
    *_, (p_f, s_f, _) = pol.predict(img, "turn_left", k=1, seed=0, yield_speed=0.0, yield_history=f8_prev)
    np.testing.assert_allclose(p_f, p_img, atol=1e-5)
    np.testing.assert_allclose(s_f, s_img, atol=1e-4)
    # no earlier image: the head compares the image with itself
    p0, _ = pol.predict_yield(img, "turn_left", 0.0)
    p1, _ = pol.predict_yield(img, "turn_left", 0.0, history=img)
    np.testing.assert_allclose(p0, p1, atol=1e-6)
    with pytest.raises(ValueError, match="history images"):
        pol.predict_yield(img, "turn_left", 0.0, history=prev[:2])
    head = YieldHead(8, YieldHeadConfig(feature_hw=(12, 48)))
    with pytest.raises(ValueError, match="one image"):
        head(torch.randn(1, 8, 12, 48), torch.tensor([0]), torch.tensor([0.0]), torch.randn(1, 8, 12, 48))


@pytest.mark.parametrize("name", ["two", "pix"])
def test_the_planner_gives_the_head_the_call_lag_before(motion_runs, name):
    from corridor_planner import CorridorPlanner

    d, _, runs = motion_runs
    pol = ContourDiffPolicy.from_checkpoint(runs[name][0] / "checkpoint")
    z = np.load(d / "ep_000003.npz")
    imgs = z["image"][:6]
    cp = CorridorPlanner(policy=pol)
    for i in range(6):
        p = cp.plan(imgs[i], "turn_left", speed=0.0, elapsed_s=0.1, context="intersection")
        want, _ = pol.predict_yield(imgs[i], "turn_left", 0.0, history=imgs[max(i - 3, 0)])
        assert p.info["yield"]["prob"] == pytest.approx(float(want[0]), abs=1e-5), i
    cp.reset()  # a new episode starts without history
    p = cp.plan(imgs[5], "turn_left", speed=0.0, elapsed_s=0.1, context="intersection")
    want, _ = pol.predict_yield(imgs[5], "turn_left", 0.0)
    assert p.info["yield"]["prob"] == pytest.approx(float(want[0]), abs=1e-5)


def test_training_with_history_needs_earlier_images(tmp_path, motion_runs):
    _, ck, _ = motion_runs
    rng = np.random.default_rng(0)
    for e in range(3):
        T = 6
        write_episode(tmp_path / "ds" / f"ep_{e:06d}.npz",
                      {"image": rng.integers(0, 255, (T, 96, 384, 3)).astype(np.uint8),
                       "command": np.full(T, command_id("turn_left"), np.int64), "ego_speed": np.zeros(T),
                       "yield_stop_m": np.full(T, np.nan)}, {"scenario_class": "intersection"})
    with pytest.raises(ValueError, match="--history-lag"):
        train_yield_head(str(ck), [str(tmp_path / "ds")], str(tmp_path / "run"),
                         YieldTrainConfig(iters=2, val_every_nth_episode=3, history=True), progress=False)


@pytest.mark.parametrize("name", ["two", "pix"])
def test_the_closed_loop_planner_gives_the_head_the_step_lag_before(motion_runs, name):
    from closed_loop.front_camera import FrontCamera, FrontCameraConfig
    from closed_loop.planners import ContourDiffPlanner
    from closed_loop.scenarios import SCENARIOS, make_env

    _, _, runs = motion_runs
    ck = runs[name][0] / "checkpoint"
    sc = SCENARIOS["intersection"]
    env = make_env(sc, "turn_left", 3)
    u = env.unwrapped
    cam = FrontCamera(FrontCameraConfig())
    cam.reset(u.road, 3)
    pl = ContourDiffPlanner(checkpoint=ck)
    pl.reset(env, "turn_left", 3, sc)
    imgs = []
    for i in range(6):
        fr = cam.render(u.road, u.vehicle)
        imgs.append(fr.image)
        v = float(u.vehicle.speed)
        a, info = pl.act(env, fr)
        want, _ = pl.policy.predict_yield(fr.image, "turn_left", v, history=imgs[max(i - 3, 0)])
        assert pl.cp._last_plan.info["yield"]["prob"] == pytest.approx(float(want[0]), abs=1e-5), i
        env.step(a)
    env.close()


def test_a_head_on_pixels_checks_its_config_and_input():
    with pytest.raises(ValueError, match="input must be one of"):
        YieldHeadConfig(input="rgb")
    with pytest.raises(ValueError, match="image_hw"):
        YieldHead(8, YieldHeadConfig(input="pixels"))
    cfg = YieldHeadConfig(input="pixels", image_hw=(96, 384), history_lag_s=0.3)
    assert YieldHeadConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    head = YieldHead(8, cfg).eval()
    img = torch.from_numpy(np.random.default_rng(0).integers(0, 255, (2, 96, 384, 3)).astype(np.uint8))
    lg, st = head(img, torch.tensor([0, 1]), torch.tensor([0.0, 3.0]), img)
    assert lg.shape == (2,) and st.shape == (2,) and bool((st >= 0).all())
    with pytest.raises(ValueError, match="uint8"):
        head(img.float(), torch.tensor([0, 1]), torch.tensor([0.0, 3.0]))
    with pytest.raises(ValueError, match="uint8"):
        head(img[:, :48], torch.tensor([0, 1]), torch.tensor([0.0, 3.0]))
    with pytest.raises(ValueError, match="earlier input"):
        head(img, torch.tensor([0, 1]), torch.tensor([0.0, 3.0]), img[:1])
    # no earlier image: the difference channels are zero, as with the image given as its own history
    a, _ = head(img, torch.tensor([0, 1]), torch.tensor([0.0, 3.0]))
    torch.testing.assert_close(a, lg)


def test_a_standing_head_decides_while_the_ego_stands_and_the_main_head_otherwise(motion_runs, tmp_path):
    """--as-standing-head: the head trains as usual and is stored beside the checkpoint's own yield
    head (kept bit for bit); the policy takes the standing head's decision below its below_mps and
    the main head's above, and the planner gives the standing head the call lag before."""
    from corridor_planner import CorridorPlanner
    from perception.checkpoint import load_checkpoint
    from perception.policy import DEFAULT_CHECKPOINT

    d, ck_plain, runs = motion_runs
    cfg = YieldTrainConfig(iters=200, batch=32, lr=3e-3, val_interval=100, ckpt_interval=100, val_every_nth_episode=3,
                           history=True, as_standing_head=True, standing_mps=0.5)
    torch.manual_seed(0)
    res = train_yield_head(str(DEFAULT_CHECKPOINT), [str(d)], str(tmp_path / "run"), cfg, progress=False)
    assert res["below_mps"] == 0.5 and res["config"]["history_lag_s"] == pytest.approx(0.3)
    _, c0, e0 = load_checkpoint(DEFAULT_CHECKPOINT)
    _, c1, e1 = load_checkpoint(tmp_path / "run" / "checkpoint")
    assert c1["yield_head"] == c0["yield_head"] and "yield_head_standing" in c1
    for k, v in e0.items():
        if k.startswith("yield_head."):
            assert torch.equal(e1[k], v), k
    assert any(k.startswith("yield_head_standing.") for k in e1)

    pol = ContourDiffPolicy.from_checkpoint(tmp_path / "run" / "checkpoint")
    main = ContourDiffPolicy.from_checkpoint(DEFAULT_CHECKPOINT)
    main.standing_blend_below_mps = None  # the shipped checkpoint's yield head alone from 0.5 m/s up
    alone = ContourDiffPolicy.from_checkpoint(runs["two"][0] / "checkpoint")  # the same training, as the only head
    assert pol.yield_history_lag_s == pytest.approx(0.3) and pol.standing_below_mps == 0.5
    z = np.load(d / "ep_000002.npz")
    img, prev = z["image"][:6], z["prev_image"][:6]
    speed = np.array([0.0, 0.3, 0.49, 0.5, 3.0, 8.0])
    p, s = pol.predict_yield(img, "turn_left", speed, history=prev)
    p_s, s_s = alone.predict_yield(img, "turn_left", speed, history=prev)
    p_m, s_m = main.predict_yield(img, "turn_left", speed)
    standing = speed < 0.5
    np.testing.assert_allclose(p[standing], p_s[standing], atol=1e-5)
    np.testing.assert_allclose(s[standing], s_s[standing], atol=1e-4)
    np.testing.assert_allclose(p[~standing], p_m[~standing], atol=1e-6)
    np.testing.assert_allclose(s[~standing], s_m[~standing], atol=1e-5)
    assert ((p[standing] > 0.5) == np.isfinite(z["yield_stop_m"][:6][standing])).all()  # it sees the motion

    cp = CorridorPlanner(policy=pol)
    imgs = np.load(d / "ep_000003.npz")["image"][:6]
    for i in range(6):
        plan = cp.plan(imgs[i], "turn_left", speed=0.0, elapsed_s=0.1, context="intersection")
        want, _ = alone.predict_yield(imgs[i], "turn_left", 0.0, history=imgs[max(i - 3, 0)])
        assert plan.info["yield"]["prob"] == pytest.approx(float(want[0]), abs=1e-5), i

    assert pol.standing_head_decides(0.2) and not pol.standing_head_decides(0.5)
    assert not alone.standing_head_decides(0.0)

    # blend_below_mps: from below_mps up to it, the mean of both heads' probabilities, the yield
    # head's stop distance; the standing head alone below, the yield head alone above
    import shutil

    def with_blend(name, value):
        ck = tmp_path / name
        shutil.copytree(tmp_path / "run" / "checkpoint", ck)
        c = json.loads((ck / "config.json").read_text())
        c["yield_head_standing"]["blend_below_mps"] = value
        (ck / "config.json").write_text(json.dumps(c))
        return ck

    blend = ContourDiffPolicy.from_checkpoint(with_blend("blend", 3.0))
    speed = np.array([0.0, 0.3, 0.5, 1.5, 3.0, 8.0])
    p, s = blend.predict_yield(img, "turn_left", speed, history=prev)
    p_s, _ = alone.predict_yield(img, "turn_left", speed, history=prev)
    p_m, s_m = main.predict_yield(img, "turn_left", speed)
    band = (speed >= 0.5) & (speed < 3.0)
    np.testing.assert_allclose(p[band], 0.5 * (p_s[band] + p_m[band]), atol=1e-5)
    np.testing.assert_allclose(p[speed >= 3.0], p_m[speed >= 3.0], atol=1e-6)
    np.testing.assert_allclose(p[speed < 0.5], p_s[speed < 0.5], atol=1e-5)
    np.testing.assert_allclose(s[speed >= 0.5], s_m[speed >= 0.5], atol=1e-5)
    assert list(blend.standing_head_blends(speed)) == list(band) and not blend.standing_head_decides(1.5)
    assert not pol.standing_head_blends(1.5)  # no band in the checkpoint: none
    with pytest.raises(ValueError, match="blend_below_mps must be finite and above its below_mps"):
        ContourDiffPolicy.from_checkpoint(with_blend("blend_low", 0.4))
    with pytest.raises(ValueError, match="standing_blend_mps needs as_standing_head"):
        train_yield_head(str(DEFAULT_CHECKPOINT), [str(d)], str(tmp_path / "run3"),
                         YieldTrainConfig(standing_blend_mps=3.0), progress=False)
    with pytest.raises(ValueError, match="no yield head to keep"):
        train_yield_head(str(ck_plain), [str(d)], str(tmp_path / "run2"), cfg, progress=False)
