"""DAgger-style logs: expert branches leave the episode untouched, and with the expert driving
(beta = 1) they give exactly collect's labels."""
import json

import numpy as np
import pytest

from closed_loop.collect import CollectConfig, collect
from closed_loop.dagger import DaggerConfig, cut_before_crash, dagger, expert_branch
from closed_loop.expert import Expert
from closed_loop.frames import vehicle_world_pose
from closed_loop.scenarios import get_scenario, make_env
from perception.labels import LabelConfig


def _drive(seed: int, steps: int, branch_at: int | None):
    sc = get_scenario("intersection")
    env = make_env(sc, "turn_left", seed)
    ex = Expert(env, "turn_left", sc)
    poses, fut = [], None
    for k in range(steps):
        if k == branch_at:
            fut, _, _ = expert_branch(env, ex, 20)
        env.step(ex.act())
        poses.append(vehicle_world_pose(env.unwrapped.vehicle))
    env.close()
    return np.asarray(poses), fut


def test_expert_branch_is_the_future_and_leaves_the_episode_alone():
    plain, _ = _drive(31, 30, None)
    branched, fut = _drive(31, 30, 5)
    # the episode after a branch is the one without it, to the last bit
    np.testing.assert_array_equal(plain, branched)
    # and the branch (the expert, same state, same generators) is that episode's own future
    np.testing.assert_allclose(fut, plain[5:25], atol=1e-9)


def test_cut_before_crash_holds_the_pose():
    fut = np.stack([np.arange(10.0), np.zeros(10), np.zeros(10)], axis=1)
    start = np.array([-1.0, 0.0, 0.0])
    np.testing.assert_array_equal(cut_before_crash(fut, None, 3, start), fut)
    out = cut_before_crash(fut, 6, 2, start)
    np.testing.assert_array_equal(out[:4, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(out[4:, 0], np.full(6, 4.0))
    # a crash sooner than the margin: the ego holds where it is
    np.testing.assert_array_equal(cut_before_crash(fut, 1, 3, start)[:, 0], np.full(10, -1.0))


def test_expert_driven_dagger_gives_collects_labels(tmp_path):
    # with the conflict cut on, so that the other vehicles' futures the branches record are checked too
    cc = CollectConfig(seed=200, commands=("turn_right",), label=LabelConfig(conflict_window_s=1.5))
    ref = collect(tmp_path / "collect", 1, cc, workers=1, progress=False)
    assert ref["episodes"] == 1
    m = dagger(tmp_path / "dagger", 1, DaggerConfig(collect=cc, beta=1.0, max_steps=9), workers=1, progress=False)
    assert m["episodes"] == 1 and m["dagger"]["beta"] == 1.0
    with np.load(tmp_path / "collect" / "ep_000000.npz") as a, np.load(tmp_path / "dagger" / "ep_000000.npz") as b:
        n = len(b["step"])
        assert n == 5 and list(b["step"]) == list(a["step"][:n])  # stride 2 over 9 steps
        for key in ("image", "ego_pose", "action", "valid", "label_mask", "expert_state"):
            np.testing.assert_array_equal(a[key][:n], b[key])
        for key in ("expert_stop_m", "yield_stop_m"):  # the decisions at the same states are the same
            np.testing.assert_allclose(a[key][:n], b[key], atol=1e-9)
        np.testing.assert_allclose(a["future_pose"][:n], b["future_pose"], atol=1e-9)
        np.testing.assert_allclose(a["contour"][:n], b["contour"], atol=1e-6)
        oa, ob = a["other_future_pose"][:n], b["other_future_pose"]  # padded to each file's most vehicles
        mo = ob.shape[2]
        assert np.isnan(oa[:, :, mo:]).all()
        np.testing.assert_allclose(oa[:, :, :mo], ob, atol=1e-6)  # NaN == NaN
        meta = json.loads(str(b["meta"]))
    assert meta["driver"] == "contourdiff" and meta["expert_steps"] == 9 and meta["dagger"]["beta"] == 1.0
    # resuming does nothing; another configuration is refused
    m2 = dagger(tmp_path / "dagger", 1, DaggerConfig(collect=cc, beta=1.0, max_steps=9), workers=1, progress=False)
    assert m2["frames"] == m["frames"]
    with pytest.raises(ValueError, match="another configuration"):
        dagger(tmp_path / "dagger", 1, DaggerConfig(collect=cc, beta=0.5, max_steps=9), workers=1, progress=False)
    with pytest.raises(ValueError, match="beta"):
        dagger(tmp_path / "x", 1, DaggerConfig(collect=cc, beta=1.5), workers=1, progress=False)


def test_braking_branch_stops_without_reversing():
    sc = get_scenario("intersection")
    env = make_env(sc, "go_straight", 32)
    ex = Expert(env, "go_straight", sc)
    for _ in range(5):
        env.step(ex.act())
    before = vehicle_world_pose(env.unwrapped.vehicle)
    v0 = float(env.unwrapped.vehicle.speed)
    fut, crash, _ = expert_branch(env, ex, 30, brake=True)
    np.testing.assert_array_equal(vehicle_world_pose(env.unwrapped.vehicle), before)  # original untouched
    assert crash is None and v0 > 3.0
    step = np.linalg.norm(np.diff(np.vstack([before, fut])[:, :2], axis=0), axis=1)
    # full braking (5 m/s^2 at 10 Hz): each step covers at most what the last one did; stops for good
    assert np.all(np.diff(step) <= 1e-9)
    assert step[-1] < 1e-9
    travelled = step.sum()
    assert travelled <= v0 ** 2 / (2 * 5.0) + v0 * 0.1 + 1e-6  # no farther than the braking distance
    # never backwards: every step goes the way the car faces
    d = np.diff(np.vstack([before, fut])[:, :2], axis=0)
    heading = np.vstack([before, fut])[:-1, 2]
    assert np.all(d[:, 0] * np.cos(heading) + d[:, 1] * np.sin(heading) >= -1e-9)
    env.close()
