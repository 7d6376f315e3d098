"""The CLI, run in-process: generate, viz sample, and its one-line errors."""

import json
import os

import pytest
from PIL import Image

from tpsdrive.cli import main

TINY = ["--set", "world.scenario.duration_s=5", "--set", "world.capture.cameras.image_width=64",
        "--set", "world.capture.cameras.image_height=36", "--set", "world.capture.lidar.num_azimuth=64"]


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("tiny"))
    assert main(["generate", "--out", root, "--scenes", "2", "--seed", "3", "--workers", "1", *TINY]) == 0
    return root


def test_generate_writes_a_loadable_dataset(tiny_root):
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-synthetic", dataroot=tiny_root, verbose=False)
    assert len(nusc.scene) == 2 and len(nusc.sample) == 20  # 5 s at 2 Hz per scene
    splits = json.load(open(os.path.join(tiny_root, "v1.0-synthetic", "splits.json")))
    assert set(splits) == {"synthetic_train", "synthetic_val", "synthetic_all"}
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["CAM_FRONT"])
    assert Image.open(os.path.join(tiny_root, sd["filename"])).size == (64, 36)


def test_viz_sample_writes_a_png(tiny_root, tmp_path):
    out = tmp_path / "s.png"
    assert main(["viz", "sample", "--dataroot", tiny_root, "--index", "3", "--out", str(out)]) == 0
    img = Image.open(out)
    assert img.size[0] > 800 and img.size[1] > 300


def test_errors_are_one_line(tiny_root, tmp_path, capsys):
    assert main(["viz", "sample", "--dataroot", tiny_root, "--index", "999", "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--index 999 out of range" in err and "\n" not in err
    assert main(["generate", "--out", str(tmp_path / "g"), "--set", "world.scenario.duration=5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown config key world.scenario.duration" in err and "\n" not in err
    assert main(["viz", "sample", "--dataroot", str(tmp_path / "missing"), "--out", str(tmp_path / "y.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert str(tmp_path / "missing") in err and "\n" not in err


def test_generate_refuses_to_overwrite_and_overwrite_replaces(tiny_root, tmp_path, capsys):
    assert main(["generate", "--out", tiny_root, "--scenes", "1", *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert "already exists; pass --overwrite" in err and "\n" not in err
    # real CAN data in the target is never overwritten
    real = tmp_path / "real"
    (real / "can_bus").mkdir(parents=True)
    (real / "can_bus" / "scene-0001_pose.json").write_text("[]")
    assert main(["generate", "--out", str(real), "--scenes", "1", "--overwrite", *TINY]) == 2
    assert "is not from a synthetic dataset" in capsys.readouterr().err
    assert (real / "can_bus" / "scene-0001_pose.json").read_text() == "[]"


def test_overwrite_removes_the_old_dataset_files(tmp_path):
    root = str(tmp_path / "w")
    assert main(["generate", "--out", root, "--scenes", "2", "--workers", "1", *TINY]) == 0
    assert main(["generate", "--out", root, "--scenes", "1", "--workers", "1", "--overwrite", *TINY]) == 0
    assert not any("scene-0002" in f for f in os.listdir(os.path.join(root, "samples", "CAM_FRONT")))
    assert not os.path.exists(os.path.join(root, "can_bus", "scene-0002_pose.json"))
    assert len(json.load(open(os.path.join(root, "v1.0-synthetic", "scene.json")))) == 1


def test_generate_takes_scene_count_and_seed_from_the_config(tmp_path):
    root = str(tmp_path / "c")
    assert main(["generate", "--out", root, "--workers", "1", "--set", "data.n_scenes=1", "--set", "data.seed=5", *TINY]) == 0
    assert len(json.load(open(os.path.join(root, "v1.0-synthetic", "scene.json")))) == 1
