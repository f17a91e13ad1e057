import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "2")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"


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
