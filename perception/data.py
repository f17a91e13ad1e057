"""Driving-log datasets (DESIGN.md "Artefacts"): one compressed file per episode plus manifest.json.

Episode file `ep_XXXXXX.npz` (np.savez_compressed), T frames, arrays:
  image (T, H, W, 3) uint8 RGB; road_mask, obstacle_mask, label_mask (T, H, W) bool;
  contour (T, 50, 2) float32 normalized (NaN where invalid); valid (T,) bool; reason (T,) str;
  ego_pose (T, 3) ISO world x, y m, yaw rad; ego_speed (T,) m/s; action (T, 2) normalized
  ContinuousAction; future_pose (T, F, 3) world poses at t + dt .. t + F dt;
  obstacle_footprint (T, M, 4, 2) ego frame m (NaN padded); obstacle_box (T, M, 4) stitched
  pixels u0, v0, u1, v1 (NaN padded / hidden); obstacle_count (T,) int;
  command (T,) int; optional: expert_state (T,) str (the expert's decision at the frame's state:
  cruise, yield, go, committed, ...) and expert_stop_m (T,) m (where it means to stop the ego's
  centre along its route while yielding, NaN otherwise), other_future_pose / other_size (the other
  vehicles' futures); meta: a JSON string (scenario, scenario class, seed, dt, rig, configs).
Files are written atomically (temporary file + os.replace): a killed writer leaves none half-done.
"""
from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections import OrderedDict
from pathlib import Path

import numpy as np

MANIFEST = "manifest.json"
EPISODE_GLOB = "ep_*.npz"


def atomic_write_bytes(path: str | os.PathLike, write_fn) -> None:
    """Call write_fn(fileobj) on a temporary file beside `path`, fsync, then rename it onto `path`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        umask = os.umask(0)
        os.umask(umask)
        os.fchmod(fd, 0o666 & ~umask)  # mkstemp makes 0600 files; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            write_fn(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def atomic_write_json(path: str | os.PathLike, obj) -> None:
    atomic_write_bytes(path, lambda f: f.write((json.dumps(obj, indent=2, sort_keys=True) + "\n").encode()))


def write_episode(path: str | os.PathLike, arrays: dict[str, np.ndarray], meta: dict) -> None:
    """Write one episode file atomically (arrays as documented above, meta as JSON)."""
    payload = dict(arrays)
    payload["meta"] = np.array(json.dumps(meta, sort_keys=True))
    atomic_write_bytes(path, lambda f: np.savez_compressed(f, **payload))


def read_meta(path: str | os.PathLike) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["meta"]))


def relabel_frame(z, j: int, rig, dt: float, label_cfg):
    """Frame j of an opened episode file `z` labelled again from what the file stores (its future ego
    poses, obstacle footprints and mask and, when stored, the other vehicles' futures for the
    conflict cut) with `label_cfg` (perception.labels.LabelConfig) -> perception.labels.Label.
    rig: the episode's CameraRig; dt: its meta["dt"] (s). With the episode's own meta["label"]
    config it gives the stored label."""
    from perception.geometry import relative_poses
    from perception.labels import make_label

    others = None
    if "other_future_pose" in z.files:
        S = z["other_size"][j]
        ok = np.isfinite(S[:, 0])
        others = (z["other_future_pose"][j][:, ok].astype(float), S[ok].astype(float))
    n = int(z["obstacle_count"][j])
    fut = relative_poses(z["future_pose"][j], z["ego_pose"][j])
    return make_label(rig, fut, z["obstacle_footprint"][j, :n], z["obstacle_mask"][j], dt, label_cfg, others)


def validation_episodes(n_files: int, every: int) -> set[int]:
    """The episode indices (0..n_files-1, sorted file order) held out for validation: e with
    e % every == every - 1, or the last one when no index is (and there are at least two)."""
    return {e for e in range(n_files) if e % every == every - 1} or ({n_files - 1} if n_files >= 2 else set())


def validation_episodes_by_group(groups, every: int) -> set[int]:
    """validation_episodes within each group: `groups` gives each episode's group (e.g. its
    command; sorted file order), and episode e is held out when its rank among its group's episodes
    is r with r % every == every - 1, or it is the last of a group of at least two that has no such
    rank. Data collected round-robin over the commands (closed_loop.collect) puts every 12th
    episode in the same command whenever the schedule's length divides 12 (three junction
    commands: all go_straight), so the plain split validates on one command only."""
    by: dict = {}
    for e, g in enumerate(groups):
        by.setdefault(g, []).append(e)
    out: set[int] = set()
    for members in by.values():
        out |= {members[r] for r in validation_episodes(len(members), every)}
    return out


def manifest_hash(data_dir: str | os.PathLike) -> str:
    """SHA-256 of the dataset's manifest.json (checkpoints record it)."""
    return hashlib.sha256((Path(data_dir) / MANIFEST).read_bytes()).hexdigest()


FRAME_KEYS = ("image", "road_mask", "obstacle_mask", "label_mask", "raw_label_mask", "contour", "valid", "reason",
              "command")


class CorridorDataset:
    """A torch-style Dataset over the frames of a driving-log folder, read lazily.

    Each item is a dict: image (H, W, 3) uint8, contour (50, 2) float32 normalized (NaN if invalid),
    mask (the label: the rasterised contour, H x W bool), raw_mask (the projected, cut footprints the
    contour was taken from), road_mask, obstacle_mask (H, W bool), command (int),
    scenario (str: the scenario class), valid (bool), reason (str), episode (int), frame (int).
    Episodes are decoded on first use and kept in a small LRU cache (`cache_episodes`);
    `episodes` selects a split by episode index (never by frame).
    """

    def __init__(self, data_dir: str | os.PathLike, episodes: list[int] | None = None,
                 only_valid: bool = False, cache_episodes: int = 4):
        self.root = Path(data_dir)
        if not self.root.is_dir():
            raise FileNotFoundError(f"dataset folder {self.root} does not exist")
        files = sorted(self.root.glob(EPISODE_GLOB))
        if not files:
            raise FileNotFoundError(f"no episode files ({EPISODE_GLOB}) in {self.root}")
        self.files = files if episodes is None else [files[i] for i in episodes]
        self.cache_episodes = max(1, cache_episodes)
        self._cache: OrderedDict[int, dict] = OrderedDict()
        self.index: list[tuple[int, int]] = []
        self.meta: list[dict] = []
        for e, f in enumerate(self.files):
            with np.load(f, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"]))
                valid = z["valid"]
            self.meta.append(meta)
            frames = np.nonzero(valid)[0] if only_valid else np.arange(len(valid))
            self.index.extend((e, int(t)) for t in frames)

    def __len__(self) -> int:
        return len(self.index)

    def _episode(self, e: int) -> dict:
        if e in self._cache:
            self._cache.move_to_end(e)
            return self._cache[e]
        with np.load(self.files[e], allow_pickle=False) as z:
            ep = {k: z[k] for k in FRAME_KEYS}
        self._cache[e] = ep
        while len(self._cache) > self.cache_episodes:
            self._cache.popitem(last=False)
        return ep

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} frames")
        e, t = self.index[i]
        ep = self._episode(e)
        return {
            "image": ep["image"][t],
            "contour": ep["contour"][t].astype(np.float32),
            "mask": ep["label_mask"][t],
            "raw_mask": ep["raw_label_mask"][t],
            "road_mask": ep["road_mask"][t],
            "obstacle_mask": ep["obstacle_mask"][t],
            "command": int(ep["command"][t]),
            "scenario": self.meta[e]["scenario_class"],
            "valid": bool(ep["valid"][t]),
            "reason": str(ep["reason"][t]),
            "episode": e,
            "frame": t,
        }
