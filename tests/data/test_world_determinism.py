"""`generate` is a pure function of (seed, scene count, config): same seed -> the same bytes."""

from __future__ import annotations

import dataclasses
import json
import os

import numpy as np
import pytest
from tiny_tpsdrive import tiny_config

from tpsdrive.data.world.generate import generate
from tpsdrive.data.world.writer import VERSION


# One short scene with small sensors (configs/tiny.yaml's world, 8 lidar beams, a coarser ground raster): a
# couple of seconds per generation.
_world = tiny_config().world
TINY = dataclasses.replace(_world, capture=dataclasses.replace(
    _world.capture, lidar=dataclasses.replace(_world.capture.lidar, num_beams=8), ground_resolution_m=0.25))


def _files(root: str) -> dict[str, str]:
    """Relative path -> absolute path of every file under root."""
    out = {}
    for d, _, names in os.walk(root):
        for n in names:
            out[os.path.relpath(os.path.join(d, n), root)] = os.path.join(d, n)
    return out


def _read(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


@pytest.fixture(scope="module")
def roots(tmp_path_factory) -> dict[str, str]:
    out = {}
    for key, seed in (("a", 11), ("b", 11), ("other", 12)):
        out[key] = str(tmp_path_factory.mktemp(f"det_{key}"))
        generate(out[key], 1, seed=seed, cfg=TINY, workers=1)
    return out


def test_same_seed_gives_identical_files(roots):
    a, b = _files(roots["a"]), _files(roots["b"])
    assert sorted(a) == sorted(b)
    tables = [p for p in a if p.startswith(VERSION + os.sep) and p.endswith(".json")]
    images = [p for p in a if p.endswith(".jpg")]
    assert len(tables) >= 15 and len(images) == 6 * 10, (len(tables), len(images))  # 13 tables + 2 sidecars; 10 keyframes
    for rel in sorted(a):  # every file, tables, images, lidar, maps, CAN bus and sidecars alike
        assert _read(a[rel]) == _read(b[rel]), f"{rel} differs between two runs with the same seed"


def test_other_seed_gives_another_scene(roots):
    def scene_and_poses(root):
        with open(os.path.join(root, VERSION, "scene.json")) as f:
            scene = json.load(f)[0]
        with open(os.path.join(root, VERSION, "ego_pose.json")) as f:
            poses = np.array([p["translation"] + p["rotation"] for p in json.load(f)])
        return scene["description"], poses

    desc_a, poses_a = scene_and_poses(roots["a"])
    desc_o, poses_o = scene_and_poses(roots["other"])
    assert desc_a != desc_o or poses_a.shape != poses_o.shape or not np.allclose(poses_a, poses_o)
