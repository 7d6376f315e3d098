"""Self-describing checkpoints: safetensors weights + optimizer state + training state + config.

    <dir>/model.safetensors       the trainable module's state_dict
    <dir>/optimizer.safetensors   every tensor of the optimizer state ("state.<param>.<name>")
    <dir>/optimizer.json          the optimizer state's non-tensor parts (param groups, scalars)
    <dir>/trainer_state.json      step, seed, the loss log so far
    <dir>/config.json             the resolved config of the run
    <dir>/ema.safetensors         (runs with `ema_decay`) the moving average of each trainable parameter, by name

Tensors that share memory (tied weights, e.g. a VLM's embedding and LM head) are stored once;
the other names are listed as aliases in model.safetensors' metadata and restored on load.
Nothing is pickled. A checkpoint is written to `<dir>.tmp` and renamed into place, so an
interrupted save never leaves a half-written checkpoint where a resume would find it.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import torch

from ..fileio import read_json, read_safetensors, safetensors_metadata, write_safetensors


def _dedupe(state: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors with every shared one stored once, alias name -> stored name)."""
    unique: dict[str, torch.Tensor] = {}
    aliases: dict[str, str] = {}
    views: dict[tuple, str] = {}
    storages: set[int] = set()
    for name, t in state.items():
        t = t.detach().cpu()
        ptr = t.untyped_storage().data_ptr()
        view = (ptr, t.storage_offset(), tuple(t.shape), tuple(t.stride()), t.dtype)
        if view in views:
            aliases[name] = views[view]
            continue
        views[view] = name
        unique[name] = t.contiguous() if ptr not in storages else t.clone().contiguous()  # overlapping view: a copy
        storages.add(ptr)
    return unique, aliases


def _optimizer_to_flat(state: dict) -> tuple[dict[str, torch.Tensor], dict]:
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict] = {}
    for pid, entries in state["state"].items():
        for name, value in entries.items():
            if torch.is_tensor(value):
                tensors[f"state.{pid}.{name}"] = value.detach().clone().contiguous()
            else:
                scalars.setdefault(str(pid), {})[name] = value
    return tensors, {"param_groups": state["param_groups"], "scalars": scalars}


def _optimizer_from_flat(tensors: dict[str, torch.Tensor], meta: dict) -> dict:
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        _, pid, name = key.split(".", 2)
        state.setdefault(int(pid), {})[name] = value
    for pid, entries in meta["scalars"].items():
        state.setdefault(int(pid), {}).update(entries)
    return {"state": state, "param_groups": meta["param_groups"]}


EMA_FILE = "ema.safetensors"


def save_checkpoint(path: str | Path, model_state: dict[str, torch.Tensor], optimizer_state: dict | None,
                    trainer_state: dict, config: dict, ema_state: dict[str, torch.Tensor] | None = None) -> Path:
    """Write a checkpoint directory atomically; returns its path. `ema_state`: parameter name -> its average."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    tensors, aliases = _dedupe(model_state)
    write_safetensors(tensors, str(tmp / "model.safetensors"), metadata={"aliases": json.dumps(aliases)} if aliases else None)
    if optimizer_state is not None:
        tensors, meta = _optimizer_to_flat(optimizer_state)
        write_safetensors({k: v.cpu() for k, v in tensors.items()}, str(tmp / "optimizer.safetensors"))
        (tmp / "optimizer.json").write_text(json.dumps(meta))
    if ema_state is not None:
        write_safetensors({k: v.detach().cpu().contiguous() for k, v in ema_state.items()}, str(tmp / EMA_FILE))
    (tmp / "trainer_state.json").write_text(json.dumps(trainer_state))
    (tmp / "config.json").write_text(json.dumps(config, indent=1))
    if path.exists():
        old = path.with_name(path.name + ".old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(path, old)
        os.replace(tmp, path)
        shutil.rmtree(old)
    else:
        os.replace(tmp, path)
    return path


def load_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], dict | None, dict, dict]:
    """(model_state, optimizer_state or None, trainer_state, config) of a checkpoint directory."""
    path = Path(path)
    if not (path / "model.safetensors").is_file():
        raise FileNotFoundError(f"{path}: not a checkpoint (no model.safetensors)")
    model_state = read_safetensors(path / "model.safetensors")
    aliases = json.loads(safetensors_metadata(path / "model.safetensors").get("aliases", "{}"))
    model_state.update({alias: model_state[name] for alias, name in aliases.items()})
    optimizer_state = None
    if (path / "optimizer.safetensors").is_file():
        optimizer_state = _optimizer_from_flat(read_safetensors(path / "optimizer.safetensors"),
                                               read_json(path / "optimizer.json", dict))
    trainer_state = read_json(path / "trainer_state.json", dict)
    config = read_json(path / "config.json", dict)
    return model_state, optimizer_state, trainer_state, config


def load_ema(path: str | Path) -> dict[str, torch.Tensor] | None:
    """The moving averages a checkpoint directory keeps (parameter name -> tensor), or None when it keeps none."""
    path = Path(path) / EMA_FILE
    return read_safetensors(path) if path.is_file() else None
