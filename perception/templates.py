"""Noise templates (the paper's §III-C): per command, the mean of K canonical label contours.

The paper makes each command's template "by averaging K ground truth contours following a specific
high-level command", K a hyperparameter; sampling then starts from the template noised to t0
(perception.policy, `templates=`). Which K contours matters:

- **Canonical labels only.** A command's frames are not all its manoeuvre: a lane-change episode
  logs the wait for a gap and the new lane after the change (in our logs ~80 % of the
  change_lane_* frames show no lane change), a turn episode the approach to the junction. A label
  is canonical when the one manoeuvre classifier (perception.manoeuvre, the command's family) calls
  it the command.
- **The K nearest the medoid, not all of them.** Contours are canonical point sequences, so their
  point-wise mean is a contour; but the mean of every canonical lane change (their shifts start at
  different ranges, their lengths differ) is a short bend that the classifier calls follow_lane.
  The K canonical labels nearest the command's medoid (mean point distance, image-normalized
  coordinates) average to a typical one: on 40 episodes of session 17's training logs the templates
  of both lane changes are lane changes for K = 1 ... 32, and the mean of all ~50 canonical ones is
  not (its length falls to 14-17 m).

Before session 17 the templates were the mean of every training label of the command (`TemplateConfig(canonical=False,
k=None)` reproduces them). Frames: image-normalized contour coordinates (DESIGN.md), (N, 2) per
contour, N = 50.

    python -m perception.templates --checkpoint CKPT --data DIR [DIR ...] --out OUT [--k 16]

writes OUT = CKPT with its templates rebuilt from the datasets' valid frames (the network is not
touched) and `config.json["templates"]` recording how (config, per command counts, the datasets'
manifest hashes).
"""
from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from perception.commands import COMMANDS
from perception.manoeuvre import classify_contour, family_of


@dataclass(frozen=True)
class TemplateConfig:
    """canonical: only labels the manoeuvre classifier calls the command (else every label of it);
    k: the template averages the k labels nearest the medoid (None: all of them); max_medoid_labels:
    the medoid is searched among at most this many labels per command (a seeded subset; the
    search is quadratic)."""

    canonical: bool = True
    k: int | None = 16
    max_medoid_labels: int = 1500
    seed: int = 0

    def __post_init__(self):
        if self.k is not None and self.k < 1:
            raise ValueError(f"k must be >= 1 or None, got {self.k}")
        if self.max_medoid_labels < 1:
            raise ValueError(f"max_medoid_labels must be >= 1, got {self.max_medoid_labels}")

    def to_dict(self) -> dict:
        return asdict(self)


def _pairwise_mean_distance(x: np.ndarray, chunk: int = 128) -> np.ndarray:
    """x: (M, N, 2) contours -> (M, M) mean over the N points of the point-to-point distance."""
    M = len(x)
    d = np.empty((M, M), np.float64)
    for i in range(0, M, chunk):
        d[i:i + chunk] = np.sqrt(((x[i:i + chunk, None] - x[None]) ** 2).sum(-1)).mean(-1)
    return d


def medoid_mean(contours: np.ndarray, k: int | None, max_labels: int = 1500, seed: int = 0) -> np.ndarray:
    """contours: (M, N, 2) -> (N, 2) the mean of the k contours nearest their medoid (the contour
    with the least summed mean point distance to the others); k None or >= M: the mean of all."""
    x = np.asarray(contours, np.float64)
    if x.ndim != 3 or x.shape[-1] != 2 or len(x) == 0:
        raise ValueError(f"contours must be a non-empty (M, N, 2) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError("contours contain NaN or inf (pass valid labels only)")
    if k is None or k >= len(x):
        return x.mean(0)
    if len(x) > max_labels:
        x = x[np.sort(np.random.default_rng(seed).choice(len(x), max_labels, replace=False))]
    d = _pairwise_mean_distance(x)
    med = int(np.argmin(d.sum(1)))
    return x[np.argsort(d[med], kind="stable")[:k]].mean(0)


def command_templates(contours, commands, rig=None, config: TemplateConfig = TemplateConfig()):
    """contours: (F, N, 2) valid label contours, image-normalized; commands: (F,) command ids; rig:
    the perception.camera.CameraRig they were made with (needed when config.canonical) ->
    (templates (6, N, 2) float32 tensor, info: per command name {labels, canonical, used, source,
    manoeuvre}). source says what the template averages: "canonical" labels, "all" of the
    command's labels (none canonical), or "overall" (no frame of the command: every label);
    manoeuvre is what the classifier calls the template itself."""
    x = torch.as_tensor(contours).detach().cpu().numpy().astype(np.float64)
    c = torch.as_tensor(commands).detach().cpu().numpy().astype(int)
    if x.ndim != 3 or x.shape[-1] != 2 or len(x) == 0 or c.shape != (len(x),):
        raise ValueError(f"need contours (F, N, 2) and commands (F,), got {x.shape} and {c.shape}")
    if config.canonical and rig is None:
        raise ValueError("canonical templates need the rig the labels were made with")
    out, info = [], {}
    for cid, name in enumerate(COMMANDS):
        own = x[c == cid]
        src, pool = ("all", own) if len(own) else ("overall", x)
        n_canon = 0
        if config.canonical and len(own):
            fam = family_of(name)
            keep = np.array([classify_contour(ct, rig, fam).command == name for ct in own], bool)
            n_canon = int(keep.sum())
            if n_canon:
                src, pool = "canonical", own[keep]
        t = medoid_mean(pool, config.k, config.max_medoid_labels, config.seed + cid)
        out.append(t)
        used = len(pool) if config.k is None else min(config.k, len(pool))
        info[name] = {"labels": int(len(own)), "canonical": n_canon, "used": int(used), "source": src,
                      "manoeuvre": classify_contour(t, rig, family_of(name)).command if rig is not None else None}
    return torch.tensor(np.stack(out), dtype=torch.float32), info


def dataset_labels(data_dirs) -> tuple[np.ndarray, np.ndarray, dict]:
    """The valid frames' label contours (F, N, 2) and command ids (F,) of one or more dataset
    folders, and the rig (as a dict) they were recorded with (all folders must share it)."""
    import json

    from perception.data import EPISODE_GLOB

    xs, cs, rig = [], [], None
    for d in data_dirs:
        files = sorted(Path(d).glob(EPISODE_GLOB))
        if not files:
            raise FileNotFoundError(f"no episode files ({EPISODE_GLOB}) in {d}")
        for f in files:  # only the labels: the images and masks are not decoded
            with np.load(f, allow_pickle=False) as z:
                r = json.loads(str(z["meta"]))["rig"]
                valid = z["valid"]
                xs.extend(z["contour"][valid].astype(np.float32))
                cs.extend(z["command"][valid].astype(int))
            if rig is not None and r != rig:
                raise ValueError(f"{d} was recorded with another camera rig than {data_dirs[0]}")
            rig = r
    if not xs:
        raise ValueError(f"no valid frames in {list(data_dirs)}")
    return np.stack(xs), np.asarray(cs), rig


def rebuild(checkpoint, data_dirs, out, config: TemplateConfig = TemplateConfig()) -> dict:
    """Write `out` = checkpoint with templates rebuilt from data_dirs' labels -> the record stored as
    config.json["templates"]."""
    from perception.camera import CameraRig
    from perception.checkpoint import save_checkpoint_with_head
    from perception.data import manifest_hash

    x, c, rig_dict = dataset_labels(data_dirs)
    tpl, info = command_templates(x, c, CameraRig.from_dict(rig_dict), config)
    record = {"config": config.to_dict(), "commands": info, "frames": int(len(x)),
              "data": {str(d): manifest_hash(d) for d in data_dirs}}
    save_checkpoint_with_head(checkpoint, out, "templates", "templates", {"": tpl}, record)
    return record


def main(argv: list[str] | None = None) -> int:
    import json

    ap = argparse.ArgumentParser(description="Rebuild a ContourDiff checkpoint's noise templates from labelled logs")
    ap.add_argument("--checkpoint", default=None, help="source checkpoint folder (default: the shipped one)")
    ap.add_argument("--data", nargs="+", required=True, help="dataset folders whose valid labels make the templates")
    ap.add_argument("--out", required=True, help="output checkpoint folder (may be the source)")
    ap.add_argument("--k", type=int, default=TemplateConfig.k, help="labels averaged per command (0: all)")
    ap.add_argument("--all-labels", action="store_true", help="every label of the command, not only canonical ones")
    args = ap.parse_args(argv)
    from perception.policy import DEFAULT_CHECKPOINT

    ckpt = Path(args.checkpoint) if args.checkpoint else DEFAULT_CHECKPOINT
    cfg = TemplateConfig(canonical=not args.all_labels, k=args.k or None)
    rec = rebuild(ckpt, args.data, args.out, cfg)
    print(json.dumps(rec, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
