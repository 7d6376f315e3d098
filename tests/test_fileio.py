"""tpsdrive.fileio: every loader's bad file is one line naming it (truncated, foreign, a directory, missing)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from tpsdrive.fileio import FileFormatError, read_json, read_npz, read_safetensors, safetensors_metadata


@pytest.fixture()
def files(tmp_path):
    save_file({"w": torch.arange(6.0).reshape(2, 3)}, str(tmp_path / "m.safetensors"), metadata={"k": "v"})
    (tmp_path / "c.json").write_text(json.dumps({"a": [1, 2]}))
    np.savez_compressed(tmp_path / "p.npz", pred=np.ones((4, 6, 2)), gt=np.zeros(3))
    return tmp_path


def test_good_files_read_back(files):
    assert torch.equal(read_safetensors(files / "m.safetensors")["w"], torch.arange(6.0).reshape(2, 3))
    assert read_safetensors(files / "m.safetensors", framework="numpy")["w"].shape == (2, 3)
    assert safetensors_metadata(files / "m.safetensors") == {"k": "v"}
    assert read_json(files / "c.json") == {"a": [1, 2]}
    z = read_npz(files / "p.npz")
    assert set(z) == {"pred", "gt"} and z["pred"].shape == (4, 6, 2)


READERS = {"m.safetensors": read_safetensors, "c.json": read_json, "p.npz": read_npz}


@pytest.mark.parametrize("name", sorted(READERS))
@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_a_damaged_file_is_one_line_naming_it(files, name, damage):
    path = files / name
    data = path.read_bytes()
    path.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"\x00\xffnot it" * 10, "empty": b""}[damage])
    with pytest.raises(FileFormatError) as e:
        READERS[name](path)
    assert str(path) in str(e.value) and "\n" not in str(e.value)


def test_a_json_of_the_wrong_type_is_one_line():
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "config.json"
        path.write_text("[1, 2]")
        assert read_json(path) == [1, 2]
        with pytest.raises(FileFormatError, match="a JSON list, expected a JSON object") as e:
            read_json(path, dict)
        assert str(path) in str(e.value)


@pytest.mark.parametrize("name", sorted(READERS))
def test_missing_and_directory(files, name):
    with pytest.raises(FileNotFoundError, match="no such file"):
        READERS[name](files / "absent" / name)
    (files / "dir").mkdir()
    with pytest.raises(FileFormatError, match="is a directory"):
        READERS[name](files / "dir")


def test_written_weights_and_directories_get_the_umask_modes(tmp_path):
    """safetensors (and mkstemp) write 0600; the project's writers leave what a plain open would (0666 - umask)."""
    import os

    from tpsdrive.fileio import default_modes, write_safetensors

    mask = os.umask(0o022)
    try:
        path = write_safetensors({"w": torch.ones(2)}, tmp_path / "w.safetensors")
        assert path.stat().st_mode & 0o777 == 0o644
        write_safetensors({"a": np.ones(3)}, tmp_path / "a.safetensors")
        assert (tmp_path / "a.safetensors").stat().st_mode & 0o777 == 0o644
        (tmp_path / "d").mkdir(mode=0o700)
        (tmp_path / "d" / "f").write_text("x")
        os.chmod(tmp_path / "d" / "f", 0o600)
        default_modes(tmp_path / "d")
        assert (tmp_path / "d").stat().st_mode & 0o777 == 0o755 and (tmp_path / "d" / "f").stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(mask)


def test_atomic_dir_is_complete_or_leaves_the_previous_version(tmp_path):
    from tpsdrive.fileio import atomic_dir, atomic_json, atomic_text

    out = tmp_path / "export"
    with atomic_dir(out) as tmp:
        (tmp / "a.txt").write_text("one")
    assert (out / "a.txt").read_text() == "one" and not (tmp_path / "export.tmp").exists()
    with pytest.raises(RuntimeError):
        with atomic_dir(out) as tmp:
            (tmp / "a.txt").write_text("half")
            raise RuntimeError("killed mid-export")
    assert (out / "a.txt").read_text() == "one" and not (tmp_path / "export.tmp").exists()
    with atomic_dir(out) as tmp:  # a second export replaces the whole directory (no stale files)
        (tmp / "b.txt").write_text("two")
    assert sorted(p.name for p in out.iterdir()) == ["b.txt"]
    atomic_json(tmp_path / "sub" / "x.json", {"k": 1})
    assert read_json(tmp_path / "sub" / "x.json") == {"k": 1}
    atomic_text(tmp_path / "sub" / "x.json", "[2]")
    assert read_json(tmp_path / "sub" / "x.json") == [2] and sorted(p.name for p in (tmp_path / "sub").iterdir()) == ["x.json"]
