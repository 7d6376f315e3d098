"""The precomputed BEV source: `tpsdrive bev export` of the raster, read back by sample token, is the same
input (maps bit-identical, a Stage-0 head trained on it bit-identical); bad directories are one line."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from tiny_tpsdrive import TINY, sets, tiny_config
from tpsdrive.cli import main
from tpsdrive.data.bev_precomputed import FEATURES, MANIFEST, BEVManifest, PrecomputedBEVSource, feature_path
from tpsdrive.data.datasets import make_reader
from tpsdrive.fileio import read_safetensors, write_safetensors

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SPLIT = "synthetic_val"
HISTORY = ["bev.history.enabled=true", "bev.history.offsets_keyframes=[1, 2]", "bev.history.ego_motion=true"]


@pytest.fixture(scope="module")
def exported(world, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("bev_features")
    assert main(["bev", "export", "--dataroot", world.dataroot, "--split", SPLIT, "--out", str(out),
                 *sets(TINY + HISTORY)]) == 0
    return out


def _readers(world, features: Path):
    raster = make_reader(tiny_config(HISTORY), world.dataroot, SPLIT)
    keyed = make_reader(tiny_config(HISTORY + ["bev.source=precomputed", f"bev.features_dir={features}"]),
                        world.dataroot, SPLIT)
    return raster, keyed


def test_the_exported_raster_reads_back_bit_identical(world, exported):
    raster, keyed = _readers(world, exported)
    manifest = BEVManifest.read(exported)
    assert len(keyed) == len(raster) == len(manifest.tokens) and set(manifest.tokens) == set(raster.sample_tokens)
    assert keyed.bev_source.channel_names == raster.bev_source.channel_names
    assert tiny_config(HISTORY + ["bev.source=precomputed", f"bev.features_dir={exported}"]).tokenizer.in_channels \
        == tiny_config(HISTORY).tokenizer.in_channels
    for i in (0, 1, 17, len(raster) - 1):
        (a, ta), (b, tb) = raster[i], keyed[i]
        assert a.token == b.token and a.bev.dtype == b.bev.dtype == np.float32
        assert np.array_equal(a.bev, b.bev)  # bit-identical, history channels included
        assert np.array_equal(ta.trajectory.poses, tb.trajectory.poses)  # the rest of the sample still from the dataroot
    assert json.loads((exported / MANIFEST).read_text())["frame"].startswith("ego frame at t")


def test_a_stage0_head_trained_on_the_export_is_bit_identical(world, exported, tmp_path):
    budget = ["stage0.steps=2", "stage0.batch_size=4"]
    for name, extra in (("raster", []), ("keyed", ["bev.source=precomputed", f"bev.features_dir={exported}"])):
        assert main(["train", "detector", "--dataroot", world.dataroot, "--out", str(tmp_path / name),
                     *sets(TINY + HISTORY + budget + [f"data.train_split={SPLIT}", *extra])]) == 0
    a = read_safetensors(tmp_path / "raster" / "detector" / "model.safetensors")
    b = read_safetensors(tmp_path / "keyed" / "detector" / "model.safetensors")
    assert a.keys() == b.keys() and all(a[k].equal(b[k]) for k in a)


def test_a_second_split_is_added_and_another_shape_is_refused(world, tmp_path, capsys):
    out = tmp_path / "f"
    args = ["bev", "export", "--dataroot", world.dataroot, "--out", str(out), *sets(TINY)]
    assert main([*args, "--split", "synthetic_val"]) == 0
    n_val = len(BEVManifest.read(out).tokens)
    assert main([*args, "--split", "synthetic_train"]) == 0
    tokens = BEVManifest.read(out).tokens
    assert len(tokens) > n_val and len(set(tokens)) == len(tokens)
    capsys.readouterr()
    assert main([*args, "--split", "synthetic_val", "--set", "bev.history.enabled=true"]) == 2
    err = _error_lines(capsys.readouterr().err)
    assert len(err) == 1 and "another shape" in err[0], err
    assert len(BEVManifest.read(out).tokens) == len(tokens)  # the complete export is untouched


def _error_lines(err: str) -> list[str]:
    """stderr's lines but tqdm's progress bars ("n/N [" lines) of the work done before the error."""
    return [ln for ln in err.replace("\r", "\n").split("\n") if ln.strip() and not re.search(r"\d+/\d+ \[", ln)]


def _copy(src: Path, dst: Path) -> Path:
    dst.mkdir()
    for p in src.iterdir():
        (dst / p.name).write_bytes(p.read_bytes())
    return dst


def test_bad_feature_directories_are_one_line(world, exported, tmp_path, capsys):
    grid = tiny_config().bev.grid
    token = BEVManifest.read(exported).tokens[0]

    def fails(features: Path, fragment: str, config_extra: tuple[str, ...] = ()) -> None:
        capsys.readouterr()
        over = TINY + HISTORY + ["stage0.steps=1", f"data.train_split={SPLIT}", "bev.source=precomputed",
                                 f"bev.features_dir={features}", *config_extra]
        assert main(["train", "detector", "--dataroot", world.dataroot, "--out", str(tmp_path / "o"),
                     *sets(over)]) == 2
        err = _error_lines(capsys.readouterr().err)
        assert len(err) == 1 and err[0].startswith("tpsdrive: error: ") and fragment in err[0], err

    fails(tmp_path / "absent", "manifest")
    empty = tmp_path / "unfinished"
    empty.mkdir()
    fails(empty, "did not finish")
    fails(exported, "differs from the config's bev.grid", ("bev.grid.resolution_m=6.4",))

    truncated = _copy(exported, tmp_path / "truncated")
    path = feature_path(truncated, token)
    path.write_bytes(path.read_bytes()[:40])
    fails(truncated, str(path))

    wrong = _copy(exported, tmp_path / "wrong_shape")
    write_safetensors({FEATURES: np.zeros((3, 32, 32), np.float32)}, feature_path(wrong, token))
    fails(wrong, "the manifest says float32")

    missing = _copy(exported, tmp_path / "missing")
    manifest = json.loads((missing / MANIFEST).read_text())
    manifest["tokens"] = manifest["tokens"][1:]
    (missing / MANIFEST).write_text(json.dumps(manifest))
    fails(missing, f"no precomputed BEV for sample token '{token}'")

    foreign = _copy(exported, tmp_path / "foreign")
    (foreign / MANIFEST).write_text(json.dumps({"format": "bevformer/0"}))
    fails(foreign, "expected 'tpsdrive.bev_features/1'")

    with pytest.raises(ValueError, match="needs bev.features_dir"):
        tiny_config(["bev.source=precomputed"])
    with pytest.raises(ValueError, match="bev.source='lidar'"):
        tiny_config(["bev.source=lidar"])
    with pytest.raises(ValueError, match="grid"):
        PrecomputedBEVSource(exported, type(grid)(resolution_m=6.4))
