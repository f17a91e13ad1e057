"""How many labels of a dataset the conflict cut changed, recomputed from the files.

    python benchmarks/bench_conflict_cut.py --data DIR [--conflict-window S]

DIR was made by `closed_loop.collect` or `closed_loop.dagger`. Each frame stores the other vehicles'
future poses (perception.data), so its label can be made again. Every frame is relabelled with
`perception.labels.make_label` twice, from the stored future ego poses (the expert's, or its
branch's). One label uses `LabelConfig()`, the paper's label without the cut; the other uses
`LabelConfig(conflict_window_s=S)`. Prints one JSON object:
- frames, and the frames whose labels differ (validity or contour, > 1e-6);
- `invalid_by_cut`: frames that the cut made invalid;
- the episodes with a change, and the changed frames per command.

The stored labels are checked too: with the window the dataset was made with (its
`dagger_config.json` / `collect_config.json`; 0 for the paper's label), the relabelling must give the
stored label of every frame, so `stored_mismatches` must be 0.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from pathlib import Path

import numpy as np

from perception.camera import CameraRig
from perception.geometry import relative_poses
from perception.labels import LabelConfig, make_label


def _differ(a, b) -> bool:
    if a.valid != b.valid:
        return True
    return bool(a.valid and np.abs(a.contour - b.contour).max() > 1e-6)


def count_changes(data: str | Path, window_s: float = 1.5) -> dict:
    """The figures printed by this benchmark for the dataset folder `data` (see the module docstring).
    `stored_mismatches` compares the stored labels with the relabelling of the window the dataset
    was made with (0: the paper's label); None when that window is neither 0 nor window_s."""
    if window_s <= 0:
        raise ValueError("the conflict window must be > 0 s (0 is the paper's label itself)")
    files = sorted(Path(data).glob("ep_*.npz"))
    if not files:
        raise ValueError(f"{data}: no ep_*.npz episode files")
    made_with = None
    for name in ("dagger_config.json", "collect_config.json"):
        cfg_file = Path(data) / name
        if cfg_file.exists():
            cfg = json.loads(cfg_file.read_text())
            made_with = cfg.get("collect", cfg).get("label", {}).get("conflict_window_s")  # dagger nests collect's
            break
    plain, cut = LabelConfig(), LabelConfig(conflict_window_s=window_s)
    reference = {0.0: "plain", float(window_s): "cut"}.get(None if made_with is None else float(made_with))
    frames = changed = invalid_by_cut = stored_mismatches = episodes_changed = 0
    by_cmd: Counter = Counter()
    for f in files:
        with np.load(f) as z:
            meta = json.loads(str(z["meta"]))
            rig = CameraRig.from_dict(meta["rig"])
            P, S = z["other_future_pose"], z["other_size"]
            n_changed = 0
            for j in range(len(z["valid"])):
                n = int(z["obstacle_count"][j])
                ok = np.isfinite(S[j, :, 0])
                others = (P[j][:, ok].astype(float), S[j][ok].astype(float))
                fut = relative_poses(z["future_pose"][j], z["ego_pose"][j])
                args_ = (rig, fut, z["obstacle_footprint"][j, :n], z["obstacle_mask"][j], meta["dt"])
                a = make_label(*args_, plain, others)
                b = make_label(*args_, cut, others)
                frames += 1
                ref = a if reference == "plain" else b
                stored_valid = bool(z["valid"][j])
                stored_mismatches += ref.valid != stored_valid or bool(
                    ref.valid and np.abs(ref.contour - z["contour"][j]).max() > 1e-6)
                if _differ(a, b):
                    n_changed += 1
                    invalid_by_cut += int(a.valid and not b.valid)
            by_cmd[meta.get("command", "?")] += n_changed
            changed += n_changed
            episodes_changed += n_changed > 0
    return {
        "benchmark": "conflict_cut", "data": str(data), "conflict_window_s": window_s,
        "dataset_conflict_window_s": made_with, "episodes": len(files), "frames": frames,
        "changed": changed, "changed_share": changed / max(1, frames), "invalid_by_cut": invalid_by_cut,
        "episodes_changed": episodes_changed, "changed_by_command": dict(by_cmd),
        "stored_mismatches": stored_mismatches if reference is not None else None,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--conflict-window", type=float, default=1.5, help="seconds (default 1.5)")
    args = ap.parse_args()
    try:
        out = count_changes(args.data, args.conflict_window)
    except ValueError as e:
        raise SystemExit(str(e))
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
