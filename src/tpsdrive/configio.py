"""Config I/O on the floor of the package: dataclasses from plain data and back, YAML presets with `base:` chains.

    cfg = load_config(TPSDriveConfig, "configs/demo.yaml", overrides=["data.n_scenes=4"])
    values = to_dict(cfg)            # plain data (tuples become lists): saved next to every output
    cfg2 = build(TPSDriveConfig, values)

It imports no layer of the package (errors.py aside), so every module may turn its config to and from
JSON without importing the composition root (`config.TPSDriveConfig`), which imports them all. Unknown
keys, wrong types and bad values fail with one line naming the dotted key, the bad value and what was
expected. Tuples are written as YAML lists.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from pathlib import Path

import yaml

from .errors import ConfigError


def _convert(tp, value, key: str):
    """Build a value of type `tp` from plain YAML data, recursing into dataclasses."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{key or '<root>'}: expected a mapping for {tp.__name__}, got {value!r}")
        return build(tp, value, key)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _convert(args[0], value, key)
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]") for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key}: expected {len(args)} values, got {value!r}")
        return tuple(_convert(a, v, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {value!r}")
        return value
    return value


def build(cls, values: dict, prefix: str = ""):
    """Instantiate dataclass `cls` from a (nested) dict; unknown keys are errors."""
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(values) - names)
    if unknown:
        where = f"{prefix}." if prefix else ""
        raise ConfigError(f"unknown config key {where}{unknown[0]!s}; expected one of: {', '.join(sorted(names))}")
    kwargs = {k: _convert(hints[k], v, f"{prefix}.{k}" if prefix else k) for k, v in values.items()}
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        raise ConfigError(f"{prefix or cls.__name__}: {e}") from None


def to_dict(cfg) -> dict:
    """The resolved config as plain data (tuples become lists)."""

    def plain(v):
        if isinstance(v, (list, tuple)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(dataclasses.asdict(cfg))


def _set_dotted(tree: dict, dotted: str, raw: str) -> None:
    keys = dotted.split(".")
    node = tree
    for k in keys[:-1]:
        node = node.setdefault(k, {})
        if not isinstance(node, dict):
            raise ConfigError(f"override {dotted}: {k} is not a section")
    node[keys[-1]] = yaml.safe_load(raw)


BASE_KEY = "base"  # a preset may start from another: `base: demo.yaml` (path relative to the preset)


def deep_merge(base: dict, top: dict) -> dict:
    """`top` over `base`, recursively for nested mappings (lists and scalars are replaced)."""
    out = dict(base)
    for k, v in top.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _read_tree(p: Path, seen: tuple[Path, ...] = ()) -> dict:
    """The mapping of a YAML preset, its `base:` chain merged underneath."""
    if not p.is_file():
        raise ConfigError(f"config file {p} does not exist")
    if p.resolve() in seen:
        raise ConfigError(f"config file {p}: its {BASE_KEY}: chain loops back to itself")
    try:
        tree = yaml.safe_load(p.read_text()) or {}
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {str(e).splitlines()[0]}") from None
    if not isinstance(tree, dict):
        raise ConfigError(f"config file {p}: expected a mapping at the top level, got {type(tree).__name__}")
    base = tree.pop(BASE_KEY, None)
    if base is None:
        return tree
    if not isinstance(base, str):
        raise ConfigError(f"config file {p}: {BASE_KEY}: {base!r} must be a file name")
    return deep_merge(_read_tree(p.parent / base, (*seen, p.resolve())), tree)


def load_config(cls, path: str | Path | None = None, overrides: list[str] | None = None):
    """Defaults <- YAML file (after the presets its `base:` names) <- `key.sub=value` overrides (YAML values)."""
    tree: dict = _read_tree(Path(path)) if path is not None else {}
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override {item!r}: expected key.sub=value")
        key, raw = item.split("=", 1)
        _set_dotted(tree, key.strip(), raw)
    return build(cls, tree)
