"""One checkpoint format for the project's own modules: `PreTrained`, the save / load mixin.

    class CenterPointHead(PreTrained, nn.Module):
        config_class = CenterPointConfig
    head.save_pretrained(d);  head = CenterPointHead.from_pretrained(d)

    <dir>/<meta_name>         {"format": "tpsdrive.pretrained/1", "class": "<class>", "config": <config as plain
                              data>, ...extra keys of the class (`pretrained_extra`)}; meta_name is config.json
                              but for the backbone (backbone.json) and the world model (world_model.json)
    <dir>/model.safetensors   the state_dict (`pretrained_state`; absent for a class whose parts hold everything)
    <dir>/...                 a class's extra parts (`save_parts` / `load_parts`: the backbone's adapter,
                              processor and tiny base, the world model's residual heads, prior and planner)

Written to `<dir>.tmp` and renamed into place (`fileio.atomic_dir`: complete or absent). A checkpoint of
a class's older format (`legacy_formats`: written before this format existed) still loads; any other
format, or another class's checkpoint, is refused in one line naming the file and what was expected.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch

from .fileio import atomic_dir, read_json, read_safetensors, unfinished_hint, write_safetensors

PRETRAINED_FORMAT = "tpsdrive.pretrained/1"
CONFIG_NAME, WEIGHTS_NAME = "config.json", "model.safetensors"


class PreTrained:
    """save_pretrained / from_pretrained for a module with a typed config (module docstring).

    config_class: the config dataclass (`self.config` is one). meta_name: the metadata file.
    legacy_formats: older "format" values of this class's metadata that load as they are (None: no format key).
    Hooks: `pretrained_state` (the weights file; None = none), `pretrained_extra` (extra metadata keys),
    `save_parts` / `load_parts` (extra files), `from_config` (the instance to load into).
    """

    config_class: type
    meta_name: str = CONFIG_NAME
    legacy_formats: tuple = ()

    # -- hooks ----------------------------------------------------------------------------------------
    def pretrained_state(self) -> dict[str, torch.Tensor] | None:
        return self.state_dict()

    def pretrained_extra(self) -> dict:
        return {}

    def save_parts(self, directory: Path) -> None:
        pass

    @classmethod
    def from_config(cls, config, meta: dict, directory: Path, **kwargs):
        return cls(config)

    def load_parts(self, directory: Path, meta: dict, **kwargs) -> None:
        pass

    # -- the format -----------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | Path) -> Path:
        """Write the checkpoint atomically (module docstring); returns its directory."""
        from .configio import to_dict

        directory = Path(directory)
        with atomic_dir(directory) as tmp:
            state = self.pretrained_state()
            if state is not None:
                write_safetensors({k: v.detach().cpu().contiguous() for k, v in state.items()}, tmp / WEIGHTS_NAME)
            self.save_parts(tmp)
            meta = {"format": PRETRAINED_FORMAT, "class": type(self).__name__, "config": to_dict(self.config),
                    **self.pretrained_extra()}
            (tmp / self.meta_name).write_text(json.dumps(meta, indent=1))
        return directory

    @classmethod
    def read_meta(cls, directory: str | Path) -> dict:
        """The checkpoint's metadata, checked: this format (or one of the class's legacy ones) and this class."""
        directory = Path(directory)
        path = directory / cls.meta_name
        if not path.is_file():
            raise FileNotFoundError(f"{directory}: not a saved {cls.__name__} (no {cls.meta_name})"
                                    f"{unfinished_hint(directory)}")
        meta = read_json(path, dict)
        fmt = meta.get("format")
        if fmt != PRETRAINED_FORMAT and fmt not in cls.legacy_formats:
            older = f" or an older {cls.__name__} format {list(cls.legacy_formats)}" if cls.legacy_formats else ""
            raise ValueError(f"{path}: format {fmt!r} is not {PRETRAINED_FORMAT!r}{older}: written by another "
                             "version of tpsdrive or another program")
        if meta.get("class", cls.__name__) != cls.__name__:
            raise ValueError(f"{path}: holds a {meta.get('class')!r}, expected a {cls.__name__!r}")
        if not isinstance(meta.get("config"), dict):
            raise ValueError(f"{path}: no \"config\" mapping (a {cls.__name__} checkpoint has one)")
        return meta

    @classmethod
    def from_pretrained(cls, directory: str | Path, **kwargs):
        """Rebuild the saved module and load its weights and parts; `kwargs` go to `from_config` / `load_parts`."""
        from .configio import build

        directory = Path(directory)
        meta = cls.read_meta(directory)
        module = cls.from_config(build(cls.config_class, meta["config"]), meta, directory, **kwargs)
        if module.pretrained_state() is not None:
            weights = directory / WEIGHTS_NAME
            if not weights.is_file():
                raise FileNotFoundError(f"{directory}: no {WEIGHTS_NAME} beside {cls.meta_name}"
                                        f"{unfinished_hint(directory)}")
            module.load_state_dict(read_safetensors(weights))
        module.load_parts(directory, meta, **kwargs)
        return module


def state_sha256(state: dict[str, torch.Tensor]) -> str:
    """SHA-256 of a state_dict's names and tensor bytes (any dtype): which exact weights a run started from or
    read, so that a resume or a cache is refused when they changed."""
    h = hashlib.sha256()
    for k in sorted(state):
        h.update(k.encode())
        h.update(state[k].detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()
