"""save_pretrained / from_pretrained for the project's own modules: safetensors weights + config JSON.

    <dir>/model.safetensors   the state_dict
    <dir>/config.json         {"class": "<module class>", "config": <the config dataclass as plain data>}

Written to `<dir>.tmp` and renamed into place (atomic).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from torch import nn

from .fileio import atomic_dir, read_json, read_safetensors, unfinished_hint, write_safetensors


def save_pretrained(module: nn.Module, config, directory: str | Path) -> Path:
    from .configio import to_dict

    directory = Path(directory)
    with atomic_dir(directory) as tmp:
        write_safetensors({k: v.detach().cpu().contiguous() for k, v in module.state_dict().items()},
                          tmp / "model.safetensors")
        (tmp / "config.json").write_text(json.dumps({"class": type(module).__name__, "config": to_dict(config)},
                                                    indent=1))
    return directory


def load_pretrained(module_cls, config_cls, directory: str | Path):
    """Rebuild `module_cls(config)` from a save_pretrained directory and load its weights."""
    from .configio import build

    directory = Path(directory)
    meta_path = directory / "config.json"
    if not meta_path.is_file() or not (directory / "model.safetensors").is_file():
        raise FileNotFoundError(f"{directory}: not a save_pretrained directory (expected config.json and "
                                f"model.safetensors){unfinished_hint(directory)}")
    meta = read_json(meta_path, dict)
    if meta.get("class") != module_cls.__name__:
        raise ValueError(f"{meta_path}: holds a {meta.get('class')!r}, expected a {module_cls.__name__!r}")
    module = module_cls(build(config_cls, meta["config"]))
    module.load_state_dict(read_safetensors(directory / "model.safetensors"))
    return module


def state_sha256(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of a state_dict's names and tensor bytes (any dtype): which exact weights a run started from or
    read, so that a resume or a cache is refused when they changed."""
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
