"""Checkpoints: weights in safetensors plus a JSON file (DESIGN.md "Artefacts"). Never pickle.

A checkpoint is a folder (or a path prefix) holding
  model.safetensors  - the (EMA) weights used for inference, and named extra tensors
  config.json        - model/scheduler/training configs, the camera rig, image normalisation,
                       the dataset manifest's hash, and anything else JSON-serialisable
A training state (for resume) is a second pair, state.safetensors + state.json: raw weights,
EMA weights, optimizer moments, RNG states and the step. Every file is written atomically.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save

from perception.data import atomic_write_bytes, atomic_write_json


def save_tensors(path: str | os.PathLike, tensors: dict[str, torch.Tensor], metadata: dict | None = None) -> None:
    data = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    blob = save(data, metadata={"json": json.dumps(metadata or {})})
    atomic_write_bytes(path, lambda f: f.write(blob))


def load_tensors(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    return load_file(str(path))


def save_checkpoint(folder: str | os.PathLike, weights: dict[str, torch.Tensor], config: dict,
                    extra: dict[str, torch.Tensor] | None = None) -> None:
    """Write folder/model.safetensors (weights + `extra.*` tensors) and folder/config.json.

    The JSON is written last, so a folder with a config.json always has the weights it names."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    tensors = dict(weights)
    for k, v in (extra or {}).items():
        tensors[f"extra.{k}"] = v
    save_tensors(folder / "model.safetensors", tensors)
    atomic_write_json(folder / "config.json", config)


def save_checkpoint_with_head(src: str | os.PathLike, out: str | os.PathLike, prefix: str, key: str,
                              head_state: dict[str, torch.Tensor], record: dict) -> None:
    """Write `out` = checkpoint `src` with a head added: its tensors as extra `prefix + name` (those of
    an earlier head under that prefix replaced), `record` as config.json[key]; any other file of
    `src` (a README) is copied along. The trained heads on frozen features (perception.obstacles,
    perception.yield_head) are stored this way."""
    import shutil

    src, out = Path(src), Path(out)
    weights, config, extra = load_checkpoint(src)
    extra = {k: v for k, v in extra.items() if not k.startswith(prefix)}
    extra.update({prefix + k: v for k, v in head_state.items()})
    config = dict(config)
    config[key] = record
    save_checkpoint(out, weights, config, extra)
    for f in src.iterdir():
        if f.is_file() and f.name not in ("config.json", "model.safetensors") and not (out / f.name).exists():
            shutil.copy2(f, out / f.name)


def load_checkpoint(folder: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict, dict[str, torch.Tensor]]:
    """-> (weights, config, extra tensors)."""
    folder = Path(folder)
    cfg_file, w_file = folder / "config.json", folder / "model.safetensors"
    if not cfg_file.exists() or not w_file.exists():
        raise FileNotFoundError(f"{folder} is not a checkpoint (needs config.json and model.safetensors)")
    config = json.loads(cfg_file.read_text())
    tensors = load_tensors(w_file)
    extra = {k[6:]: v for k, v in tensors.items() if k.startswith("extra.")}
    weights = {k: v for k, v in tensors.items() if not k.startswith("extra.")}
    return weights, config, extra


def optimizer_to_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict]:
    """Flatten an optimizer's state into named tensors plus JSON metadata."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"opt.{pid}.{k}"] = v
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def optimizer_from_tensors(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        if name.startswith("opt."):
            _, pid, k = name.split(".", 2)
            state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": meta["param_groups"]})
