"""Reading the project's files with errors that name the file: JSON, safetensors, npz.

Every loader of a saved artifact (checkpoints, `save_pretrained` directories, run configs, caches, plan
files) reads through these, so a truncated or foreign file is one line — ``<path>: not valid JSON
(Expecting value at line 1)`` — instead of a library traceback that does not say which file it was
(safetensors' "Error while deserializing header" names none). This module imports no project layer.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import zipfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np


class FileFormatError(ValueError):
    """A file exists but cannot be read as what it should be; the message names it (one line)."""


def _check_file(path: Path, what: str) -> None:
    if path.is_dir():
        raise FileFormatError(f"{path}: is a directory, expected a {what} file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file (a {what} file was expected)")


def read_json(path: str | Path, expect: type | None = None) -> Any:
    """The parsed JSON of ``path``; FileNotFoundError / FileFormatError naming it otherwise.

    expect: the type the top level must have (e.g. dict for a config / metadata file)."""
    path = Path(path)
    _check_file(path, "JSON")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))  # JSON is UTF-8 (RFC 8259), whatever the locale
        if expect is not None and not isinstance(data, expect):
            raise FileFormatError(f"{path}: a JSON {type(data).__name__}, expected a JSON "
                                  f"{'object' if expect is dict else expect.__name__}")
        return data
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{path}: not valid JSON ({e.msg} at line {e.lineno}, column {e.colno}; "
                              "truncated by an interrupted write?)") from None
    except UnicodeDecodeError as e:
        raise FileFormatError(f"{path}: not valid JSON (not UTF-8 text: {e.reason} at byte {e.start})") from None


def _safetensors_errors() -> tuple[type[BaseException], ...]:
    from safetensors import SafetensorError  # a truncated / foreign header or a bad offset

    return (SafetensorError, ValueError, EOFError)


_SAFETENSORS_ERRORS = _safetensors_errors()


def read_safetensors(path: str | Path, device: str = "cpu", framework: str = "pt") -> dict:
    """All tensors of a safetensors file ({name: tensor}, numpy arrays with ``framework="numpy"``)."""
    from safetensors import safe_open

    path = Path(path)
    _check_file(path, "safetensors")
    try:
        with safe_open(str(path), framework=framework, device=device) as f:
            return {k: f.get_tensor(k) for k in f.keys()}
    except _SAFETENSORS_ERRORS as e:  # (not out-of-memory or device errors: those are no file problem)
        raise FileFormatError(f"{path}: not a readable safetensors file ({_one_line(e)})") from None


def safetensors_metadata(path: str | Path) -> dict[str, str]:
    """The string metadata of a safetensors header ({} when it has none)."""
    from safetensors import safe_open

    path = Path(path)
    _check_file(path, "safetensors")
    try:
        with safe_open(str(path), framework="numpy") as f:
            return dict(f.metadata() or {})
    except _SAFETENSORS_ERRORS as e:
        raise FileFormatError(f"{path}: not a readable safetensors file ({_one_line(e)})") from None


def check_library_dir(directory: str | Path, required: tuple[str, ...] = ()) -> Path:
    """Check a directory a library loads itself (transformers' model / tokenizer, peft's adapter) before it does.

    Each name in ``required`` must be a file in ``directory``; every ``*.json`` file directly in it must parse
    and every ``*.safetensors`` file's header must read (headers only: cheap for multi-GB shards). Their
    loaders' own errors name no file ("Expecting value: line 1 column 1", "Error while deserializing
    header"), or try the Hub for a missing one; these name it: FileNotFoundError / FileFormatError.
    Returns ``directory`` as a Path.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: no such directory")
    for name in required:
        _check_file(directory / name, Path(name).suffix.lstrip(".") or name)
    for path in sorted(directory.iterdir()):
        if path.suffix == ".json":
            read_json(path)
        elif path.suffix == ".safetensors":
            safetensors_metadata(path)
    return directory


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """All arrays of an ``.npz`` file, loaded (no pickles)."""
    path = Path(path)
    _check_file(path, "npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (zipfile.BadZipFile, EOFError, ValueError) as e:
        raise FileFormatError(f"{path}: not a readable .npz file ({_one_line(e)})") from None


def default_modes(path: str | Path) -> Path:
    """Give ``path`` (a file, or a directory and everything in it) the modes a plain ``open`` would: 0666 / 0777
    minus the umask. safetensors and ``tempfile.mkstemp`` write 0600, which hides a shared run's weights and
    pictures from the rest of a lab's group."""
    path = Path(path)
    mask = os.umask(0)
    os.umask(mask)
    for p in [path, *path.rglob("*")] if path.is_dir() else [path]:
        os.chmod(p, (0o777 if p.is_dir() else 0o666) & ~mask)
    return path


def atomic_text(path: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically: `atomic_bytes`."""
    return atomic_bytes(path, text.encode("utf-8"))


def atomic_bytes(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (a temp file beside it, then a rename): a reader never sees half a
    file, a killed writer leaves the previous version. Parents are created; modes as `default_modes`."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        default_modes(tmp)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def atomic_json(path: str | Path, obj: Any, **dumps_kwargs) -> Path:
    """`atomic_text` of ``json.dumps(obj, **dumps_kwargs)``."""
    return atomic_text(path, json.dumps(obj, **dumps_kwargs))


@contextlib.contextmanager
def atomic_dir(path: str | Path) -> Iterator[Path]:
    """Build a directory in ``<path>.tmp`` (yielded), then put it in place of ``path`` in one rename: the export
    is complete or absent. A failure inside removes the temp directory and leaves ``path`` as it was.

        with atomic_dir(out / "model") as tmp:
            write_safetensors(weights, tmp / "model.safetensors")
    """
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        yield tmp
        default_modes(tmp)
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_safetensors(tensors: dict, path: str | Path, metadata: dict[str, str] | None = None) -> Path:
    """safetensors' ``save_file`` (torch tensors, or numpy arrays when the first value is one) with `default_modes`."""
    path = Path(path)
    first = next(iter(tensors.values()), None)
    if isinstance(first, np.ndarray):
        from safetensors.numpy import save_file
    else:
        from safetensors.torch import save_file
    save_file(tensors, str(path), metadata=metadata)
    return default_modes(path)


def tree_stamp(path: str | Path) -> str:
    """SHA-256 of a file tree's (relative path, size, mtime_ns) rows: changes whenever an export is rewritten (its
    files are new), cheap for multi-GB weights. What a cached result derived from an export is keyed by."""
    import hashlib

    path = Path(path)
    h = hashlib.sha256()
    for p in sorted(path.rglob("*")) if path.is_dir() else [path]:
        if p.is_file():
            st = p.stat()
            h.update(f"{p.relative_to(path) if path.is_dir() else p.name}|{st.st_size}|{st.st_mtime_ns};".encode())
    return h.hexdigest()


def unfinished_hint(export_dir: str | Path) -> str:
    """" (the run in <run dir> is unfinished: ...)" when the run directory holding ``export_dir`` has a
    checkpoint but no export yet (exports are written only when a run finishes, `training.loop.train`), else ""."""
    run_dir = Path(export_dir).parent
    state = run_dir / "checkpoint-last" / "trainer_state.json"
    if not state.is_file():
        return ""
    try:
        step = json.loads(state.read_text()).get("step", "?")
    except (OSError, ValueError, AttributeError):
        step = "?"
    return (f" (the run in {run_dir} is unfinished: its checkpoint-last is at step {step}; run the same command again "
            "to finish it)")


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text[:200] or type(error).__name__


__all__ = ["FileFormatError", "atomic_dir", "check_library_dir", "atomic_json", "atomic_text", "default_modes", "tree_stamp",
           "unfinished_hint", "read_json", "read_npz", "read_safetensors", "safetensors_metadata",
           "write_safetensors"]
