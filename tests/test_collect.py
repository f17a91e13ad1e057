import json

import numpy as np
import pytest

from closed_loop.collect import CollectConfig, collect, main
from perception.contour import canonical_contour, contour_to_mask
from perception.data import CorridorDataset
from perception.metrics import iou


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    cfg = CollectConfig(seed=100, commands=("change_lane_right", "turn_right"))
    m = collect(out, 2, cfg, workers=1, progress=False)
    return out, cfg, m


def test_manifest_and_files(small_dataset):
    out, cfg, m = small_dataset
    assert m["episodes"] + m["episodes_dropped_collision"] == 2
    files = sorted(out.glob("ep_*.npz"))
    assert len(files) == m["episodes"]
    assert not list(out.rglob("*.tmp"))  # atomic writes leave no temporary file
    assert m["frames"] == sum(v["frames"] for v in m["per_command"].values())
    assert json.loads((out / "manifest.json").read_text())["frames"] == m["frames"]
    assert m["config"]["seed"] == 100 and m["versions"]["highway-env"] == "1.12.1" and m["versions"]["numpy"] != "missing"


def test_dataset_items(small_dataset):
    out, cfg, m = small_dataset
    ds = CorridorDataset(out)
    assert len(ds) == m["frames"]
    d = ds[0]
    H, W = 96, 384
    assert d["image"].shape == (H, W, 3) and d["image"].dtype == np.uint8
    assert d["contour"].shape == (50, 2) and d["contour"].dtype == np.float32
    for k in ("mask", "road_mask", "obstacle_mask"):
        assert d[k].shape == (H, W) and d[k].dtype == bool
    assert isinstance(d["command"], int) and isinstance(d["scenario"], str) and isinstance(d["valid"], bool)
    valid = [ds[i] for i in range(len(ds)) if ds[i]["valid"]]
    assert len(valid) >= 0.9 * len(ds)
    for v in valid[::5]:
        # the stored contour is the canonical contour of the stored label mask's rasterisation
        assert iou(contour_to_mask(v["contour"], H, W), v["mask"]) == 1.0
        assert (v["mask"] & v["obstacle_mask"]).sum() <= 0.005 * v["mask"].sum()
        assert np.abs(v["contour"]).max() <= 1.0
    with pytest.raises(IndexError):
        ds[len(ds)]


def test_rerun_resumes(small_dataset, capsys):
    out, cfg, m = small_dataset
    before = {p.name: p.stat().st_mtime_ns for p in out.glob("ep_*.npz")}
    m2 = collect(out, 2, cfg, workers=1, progress=False)
    assert m2["frames"] == m["frames"]
    assert {p.name: p.stat().st_mtime_ns for p in out.glob("ep_*.npz")} == before
    # another configuration on the same folder is refused, not mixed in
    with pytest.raises(ValueError, match="another configuration"):
        collect(out, 2, CollectConfig(seed=5, commands=cfg.commands), progress=False)


def test_bad_input_is_refused(tmp_path, capsys):
    assert main(["--out", str(tmp_path / "a"), "--episodes", "0"]) == 2
    assert "--episodes must be a positive number" in capsys.readouterr().err
    assert main(["--out", str(tmp_path / "b"), "--episodes", "1", "--commands", "fly"]) == 2
    assert "unknown command 'fly'" in capsys.readouterr().err
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["--out", str(f), "--episodes", "1"]) == 2
    assert "is not a folder" in capsys.readouterr().err


def test_stored_other_vehicles_reproduce_the_labels(small_dataset):
    """Each frame stores the other vehicles from its time on (ego frame at the frame, every policy
    step, the label horizon plus the conflict window): relabelling a frame from the file gives the
    stored contour, and at t they are the vehicles whose footprints the label was cut at."""
    import json as _json

    from perception.camera import CameraRig
    from perception.data import relabel_frame
    from perception.geometry import box_corners
    from perception.labels import LabelConfig

    out, cfg, m = small_dataset
    f = sorted(out.glob("ep_*.npz"))[0]
    with np.load(f) as z:
        meta = _json.loads(str(z["meta"]))
        rig = CameraRig.from_dict(meta["rig"])
        P, S = z["other_future_pose"], z["other_size"]
        assert P.shape[:2] == (len(z["valid"]), 41) and P.shape[-1] == 3 and S.shape[-1] == 2
        for j in range(0, len(z["valid"]), 7):
            n = int(z["obstacle_count"][j])
            ok = np.isfinite(S[j, :, 0])
            # the footprints at t of the stored vehicles (render range) are the ones the cut used
            fp = np.stack([box_corners(P[j, 0, i][None].astype(float), *S[j, i])[0] for i in np.nonzero(ok)[0]]) \
                if ok.any() else np.zeros((0, 4, 2))
            assert len(fp) == n and np.allclose(fp, z["obstacle_footprint"][j, :n], atol=1e-4)
            lab = relabel_frame(z, j, rig, meta["dt"], LabelConfig())
            assert lab.valid == bool(z["valid"][j])
            if lab.valid:
                assert np.abs(lab.contour - z["contour"][j]).max() == 0.0


def test_conflict_cut_benchmark_reproduces_the_stored_labels(small_dataset):
    """benchmarks/bench_conflict_cut.py relabels every stored frame: with the paper's label (the
    window this dataset was made with) it gives the stored label of every frame, and the cut can
    only change or invalidate some of them."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
    from bench_conflict_cut import count_changes

    out, cfg, m = small_dataset
    r = count_changes(out, 1.5)
    assert r["dataset_conflict_window_s"] == 0.0 and r["stored_mismatches"] == 0
    assert r["frames"] == m["frames"] and r["episodes"] == m["episodes"]
    assert 0 <= r["invalid_by_cut"] <= r["changed"] <= r["frames"]
    assert sum(r["changed_by_command"].values()) == r["changed"]
    with pytest.raises(ValueError, match="must be > 0"):
        count_changes(out, 0.0)


def test_frames_carry_the_yield_decisions(small_dataset):
    """Every frame stores the expert's decision (state, where it means to stop while it yields) and,
    at a junction, the oracle gap check's stop line (NaN: go): the yield head's labels."""
    out, _, _ = small_dataset
    seen = set()
    for f in sorted(out.glob("ep_*.npz")):
        with np.load(f) as z:
            meta = json.loads(str(z["meta"]))
            st, es, ys = z["expert_state"], z["expert_stop_m"], z["yield_stop_m"]
            assert len(st) == len(es) == len(ys) == len(z["step"])
            assert (np.isfinite(es) == (st == "yield")).all()
            assert (ys[np.isfinite(ys)] >= 0).all()
            if meta["scenario_class"] != "intersection":
                assert np.isnan(ys).all() and not np.isin(st, ["yield", "go", "committed"]).any()
            else:
                assert np.isin(st, ["go", "yield", "committed"]).all()
                assert st[-1] == "committed"  # it ended past the line
            seen.add(meta["scenario_class"])
    assert seen == {"intersection", "multi_lane"}
