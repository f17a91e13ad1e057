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

Both labels use each episode's own stored label configuration (meta["label"]) with only the window
changed. The stored labels are checked too: relabelled with the window the episode was made with
(0 for the paper's label), every frame must give its stored label, so `stored_mismatches` must be 0.
"""
from __future__ import annotations

import argparse
import json
from collections import Counter
from dataclasses import replace
from pathlib import Path

import numpy as np

from perception.camera import CameraRig
from perception.data import relabel_frame
from perception.labels import LabelConfig


def _same(label, valid: bool, contour) -> bool:
    """label (perception.labels.Label) equals the label (valid, contour (N, 2)) to 1e-6."""
    return label.valid == valid and not (valid and np.abs(label.contour - contour).max() > 1e-6)


def count_changes(data: str | Path, window_s: float = 1.5) -> dict:
    """The figures printed by this benchmark for the dataset folder `data` (see the module docstring).
    Each episode is relabelled with its own stored label configuration (meta["label"]), the window
    set to 0 and to window_s. `stored_mismatches` counts the frames whose stored label the
    relabelling of their own window does not give (None when no episode's window is 0 or window_s)."""
    if window_s <= 0:
        raise ValueError("the conflict window must be > 0 s (0 is the paper's label itself)")
    files = sorted(Path(data).glob("ep_*.npz"))
    if not files:
        raise ValueError(f"{data}: no ep_*.npz episode files")
    frames = changed = invalid_by_cut = stored_mismatches = episodes_changed = checked = 0
    windows: set = set()
    by_cmd: Counter = Counter()
    for f in files:
        with np.load(f) as z:
            meta = json.loads(str(z["meta"]))
            rig = CameraRig.from_dict(meta["rig"])
            stored = LabelConfig(**meta["label"])
            windows.add(stored.conflict_window_s)
            plain = replace(stored, conflict_window_s=0.0)
            cut = replace(stored, conflict_window_s=float(window_s))
            n_changed = 0
            for j in range(len(z["valid"])):
                a = relabel_frame(z, j, rig, meta["dt"], plain)
                b = relabel_frame(z, j, rig, meta["dt"], cut)
                frames += 1
                ref = {plain: a, cut: b}.get(stored)
                if ref is not None:
                    checked += 1
                    stored_mismatches += not _same(ref, bool(z["valid"][j]), z["contour"][j])
                if not _same(a, b.valid, b.contour):
                    n_changed += 1
                    invalid_by_cut += int(a.valid and not b.valid)
            by_cmd[meta.get("command", "?")] += n_changed
            changed += n_changed
            episodes_changed += n_changed > 0
    return {
        "benchmark": "conflict_cut", "data": str(data), "conflict_window_s": window_s,
        "dataset_conflict_window_s": sorted(windows)[0] if len(windows) == 1 else sorted(windows),
        "episodes": len(files), "frames": frames,
        "changed": changed, "changed_share": changed / max(1, frames), "invalid_by_cut": invalid_by_cut,
        "episodes_changed": episodes_changed, "changed_by_command": dict(by_cmd),
        "stored_mismatches": stored_mismatches if checked else None,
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
