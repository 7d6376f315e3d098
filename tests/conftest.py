"""Shared fixtures: one synthetic world per test session.

Tests that use `world` carry `@pytest.mark.xdist_group("world")` (see `pytestmark` in their
modules), so under `pytest -n 2 --dist loadgroup` the world is generated once, in one worker,
while the other worker runs everything else.
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass

import pytest

sys.path.insert(0, os.path.dirname(__file__))

from tpsdrive.data.world.capture import CaptureConfig  # noqa: E402
from tpsdrive.data.world.generate import SceneResult, WorldConfig, generate  # noqa: E402
from tpsdrive.data.world.sensors import CameraRigConfig, LidarConfig  # noqa: E402

WORLD_SCENES = 20
WORLD_SEED = 7
# Smaller sensors than the default keep the session fixture to about a minute on 2 cores.
TEST_WORLD_CONFIG = WorldConfig(capture=CaptureConfig(cameras=CameraRigConfig(image_width=160, image_height=90),
                                                      lidar=LidarConfig(num_azimuth=256)))


@dataclass
class World:
    dataroot: str
    results: list[SceneResult]
    config: WorldConfig
    seed: int


@pytest.fixture(scope="session")
def world(tmp_path_factory) -> World:
    root = str(tmp_path_factory.mktemp("world"))
    results = generate(root, WORLD_SCENES, seed=WORLD_SEED, cfg=TEST_WORLD_CONFIG, workers=2)
    return World(root, results, TEST_WORLD_CONFIG, WORLD_SEED)


@pytest.fixture(scope="session")
def world_nusc(world):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-synthetic", dataroot=world.dataroot, verbose=False)
