"""benchmarks/probe_standing_motion.py: on standing frames it finds where the motion is."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

from perception.commands import command_id
from perception.data import write_episode

_spec = importlib.util.spec_from_file_location(
    "probe_standing_motion", Path(__file__).resolve().parents[1] / "benchmarks" / "probe_standing_motion.py")
probe = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(probe)


def _episode(path, rng, T: int, moving: bool = False):
    """Noisy standing frames; a bright block moved 16 px since the earlier image, in the left
    half ("wait") or in the right half ("go"): the same amount of motion either way. The first
    frame's earlier image is itself (not standing evidence) and a moving frame (speed 5 m/s) is
    not a standing frame."""
    wait = rng.random(T) < 0.5
    img = rng.integers(40, 90, size=(T, 96, 384, 3)).astype(np.uint8)
    prev = rng.integers(40, 90, size=(T, 96, 384, 3)).astype(np.uint8)
    for j in range(T):
        x = int(rng.integers(20, 140)) + (0 if wait[j] else 192)
        img[j, 40:56, x:x + 24] = 250
        prev[j, 40:56, x - 16:x + 8] = 250
    step = np.arange(T) * 2
    prev_step = np.maximum(step - 3, 0)
    prev[0] = img[0]
    speed = np.where(np.arange(T) == T - 1, 5.0, 0.0) if moving else np.zeros(T)
    write_episode(path, {"image": img, "prev_image": prev, "step": step, "prev_step": prev_step,
                         "command": np.full(T, command_id("go_straight"), np.int64), "ego_speed": speed,
                         "yield_stop_m": np.where(wait, 6.0, np.nan)},
                  {"scenario_class": "intersection", "history_lag_steps": 3, "dt": 0.1})
    return wait


def test_the_probe_learns_where_the_motion_is(tmp_path):
    rng = np.random.default_rng(3)
    waits = [_episode(tmp_path / f"ep_{e:06d}.npz", rng, 12, moving=e % 2 == 0) for e in range(10)]
    x, y, c, g = probe.standing_frames([str(tmp_path)])
    # per episode: not the first frame (its earlier image is itself), not the moving last frame
    keep = np.concatenate([w[1:-1] if e % 2 == 0 else w[1:] for e, w in enumerate(waits)])
    assert len(y) == len(keep) and np.array_equal(y, keep)
    assert x.shape == (len(y), 12 * 48) and len(np.unique(g)) == 10
    assert x.max() <= 1.0 and 0.0 < x.mean() < 0.02  # the blocks, and almost none of the noise
    feats = np.concatenate([x, np.eye(6)[c]], 1)
    auc = probe.roc_auc(probe.cross_validated_probe(feats, y, g, folds=5, seed=0), y)
    assert auc >= 0.95
    assert probe.roc_auc(x.sum(1), y) == pytest.approx(0.5, abs=0.15)  # how much moves says nothing


def test_the_probe_needs_earlier_images(tmp_path):
    write_episode(tmp_path / "ep_000000.npz", {"image": np.zeros((2, 96, 384, 3), np.uint8),
                                               "ego_speed": np.zeros(2), "command": np.zeros(2, np.int64),
                                               "yield_stop_m": np.full(2, np.nan)},
                  {"scenario_class": "intersection"})
    with pytest.raises(ValueError, match="history-lag"):
        probe.standing_frames([str(tmp_path)])
