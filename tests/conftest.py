import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


def shipped_checkpoint_without(out: Path, key: str) -> Path:
    """A copy of the shipped ContourDiff checkpoint at `out` without the head stored under
    config.json[key] and the extra tensors `key.*` (the training tests of the heads start from it);
    without the yield head, without the standing yield head too."""
    from perception.checkpoint import load_checkpoint, save_checkpoint
    from perception.policy import DEFAULT_CHECKPOINT

    w, cfg, extra = load_checkpoint(DEFAULT_CHECKPOINT)
    # a standing yield head needs the yield head beside it: without the one, neither
    keys = [key] + (["yield_head_standing"] if key == "yield_head" else [])
    for k in keys:
        cfg.pop(k, None)
    save_checkpoint(out, w, cfg, {k: v for k, v in extra.items() if not any(k.startswith(x + ".") for x in keys)})
    return out


@pytest.fixture(scope="session")
def shared_dir() -> Path:
    if not SHARED.exists():
        pytest.fail(f"../shared not found at {SHARED}: the reference data must sit beside the checkout")
    return SHARED


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Two short expert episodes (a lane change and a right turn), collected once per session."""
    from closed_loop.collect import CollectConfig, collect

    out = tmp_path_factory.mktemp("tiny_ds")
    collect(out, 2, CollectConfig(seed=100, commands=("change_lane_right", "turn_right")), workers=1, progress=False)
    return out
