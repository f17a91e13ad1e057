"""Fault injection (closed_loop.faults) changes what the planner receives as specified."""
import numpy as np
import pytest

from closed_loop.faults import FaultConfig, FaultInjector, fault_label, parse_faults
from closed_loop.front_camera import FrontCamera, FrontCameraConfig, CameraFrame
from closed_loop.scenarios import SCENARIOS, make_env


def _frame(value=100):
    img = np.full((96, 384, 3), value, np.uint8)
    z = np.zeros((96, 384), bool)
    return CameraFrame(img, z, z, np.zeros(0, np.int64), np.zeros((0, 4, 2)), np.zeros((0, 4)), np.zeros(0, np.int64))


def test_parse_and_label():
    c = parse_faults("blank:0.1, noise:8,pitch:-2,deadline:100,solver:0.05,drop:0.2")
    assert c == FaultConfig(blank=0.1, drop=0.2, noise=8, pitch_deg=-2, deadline_ms=100, solver=0.05)
    assert fault_label(c) == "blank:0.1,drop:0.2,noise:8,pitch:-2,deadline:100,solver:0.05"
    assert parse_faults("none") == FaultConfig() and fault_label("") == "none"
    for bad, msg in [("blank", "needs a value"), ("fog:1", "unknown fault"), ("blank:2", "probability"),
                     ("noise:-1", ">= 0"), ("pitch:x", "not a number"), ("blank:0.1,blank:0.2", "twice")]:
        with pytest.raises(ValueError, match=msg):
            parse_faults(bad)


def test_blank_frames_are_black_at_the_given_rate():
    inj = FaultInjector("blank:0.3", seed=4)
    out = [inj.frame(_frame()) for _ in range(400)]
    black = [not o.image.any() for o in out]
    assert 0.22 < np.mean(black) < 0.38 and inj.counts["blank"] == sum(black)
    assert all((o.image == 100).all() for o, b in zip(out, black) if not b)
    # reproducible from the seed
    inj2 = FaultInjector("blank:0.3", seed=4)
    assert [not inj2.frame(_frame()).image.any() for _ in range(400)] == black


def test_dropped_frames_repeat_the_previous_one_or_none():
    inj = FaultInjector("drop:1", seed=0)
    assert inj.frame(_frame(10)) is None  # nothing delivered yet
    inj = FaultInjector("drop:0.5", seed=1)
    prev, seen_repeat = None, 0
    for k in range(60):
        f = _frame(k)
        out = inj.frame(f)
        if out is f:
            prev = f
        else:
            assert out is prev  # the previous delivered frame (None before the first)
            seen_repeat += 1
    assert 15 < seen_repeat < 45


def test_noise_has_the_given_sigma_and_stays_uint8():
    inj = FaultInjector("noise:8", seed=2)
    out = inj.frame(_frame(128))
    d = out.image.astype(float) - 128
    assert out.image.dtype == np.uint8 and out.image.shape == (96, 384, 3)
    assert abs(d.std() - 8.0) < 0.3 and abs(d.mean()) < 0.3
    sat = FaultInjector("noise:50", seed=2).frame(_frame(250)).image
    assert sat.max() == 255  # clipped, no wrap-around
    assert FaultInjector("none").frame(f := _frame()) is f


def test_pitch_error_renders_a_mis_mounted_camera():
    base = FrontCameraConfig()
    inj = FaultInjector("pitch:2")
    cfg = inj.camera_config(base)
    assert cfg.rig.pitch_deg == pytest.approx(base.rig.pitch_deg + 2.0)
    assert FaultInjector("none").camera_config(base) is base
    env = make_env(SCENARIOS["highway"], "follow_lane", 0, traffic=0.0)
    road, ego = env.unwrapped.road, env.unwrapped.vehicle
    nominal, tilted = FrontCamera(base), FrontCamera(cfg)
    nominal.reset(road, 0)
    tilted.reset(road, 0)
    a, b = nominal.render(road, ego), tilted.render(road, ego)
    # pitched down: the horizon moves up, so more rows see the ground
    sky = np.array([160, 200, 235])
    rows_sky = lambda im: int((np.abs(im[:, 192].astype(int) - sky).sum(1) < 60).sum())  # noqa: E731
    assert rows_sky(b.image) < rows_sky(a.image)
    assert (a.image != b.image).any()
    env.close()


def test_forced_solver_failures_at_the_given_rate():
    inj = FaultInjector("solver:0.25", seed=9)
    hits = [inj.force_failure() for _ in range(400)]
    assert 0.18 < np.mean(hits) < 0.32
    assert not any(FaultInjector("none").force_failure() for _ in range(10))
    assert FaultInjector("deadline:50").deadline_ms == 50
