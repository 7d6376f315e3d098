"""Shared fixtures: one synthetic world per test session, whatever the number of xdist workers.

The first worker to ask generates the world under a file lock into the session's shared base
directory and pickles the in-memory results (the generator's own ground truth) beside it;
the other workers load them. (pytest-xdist's `--dist loadgroup` would do this more simply, but
it does not group with pytest 9.2, pytest-xdist#1386.)
"""

from __future__ import annotations

import os
import pickle
import sys
from dataclasses import dataclass

from filelock import FileLock
import pytest

sys.path.insert(0, os.path.dirname(__file__))

from tpsdrive.data.world.capture import CaptureConfig  # noqa: E402
from tpsdrive.data.world.generate import SceneResult, WorldConfig, generate  # noqa: E402
from tpsdrive.data.world.sensors import CameraRigConfig, LidarConfig  # noqa: E402

@pytest.fixture(scope="module")
def one_torch_thread():
    """For modules of tiny models (`pytestmark = pytest.mark.usefixtures("one_torch_thread")`): their ops
    are per-op overhead bound, so one intra-op thread is as fast, and on a busy 2-core machine it
    avoids OpenMP barrier stalls (measured 40 ms vs 1-2 s per SFT step)."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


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
def world(tmp_path_factory, worker_id) -> World:
    shared = tmp_path_factory.getbasetemp() if worker_id == "master" else tmp_path_factory.getbasetemp().parent
    root = shared / "world"
    done = shared / "world_results.pkl"
    with FileLock(str(shared / "world.lock")):
        if done.is_file():
            with open(done, "rb") as f:
                results = pickle.load(f)
        else:
            results = generate(str(root), WORLD_SCENES, seed=WORLD_SEED, cfg=TEST_WORLD_CONFIG, workers=2)
            with open(done.with_suffix(".tmp"), "wb") as f:
                pickle.dump(results, f)
            os.replace(done.with_suffix(".tmp"), done)
    return World(str(root), results, TEST_WORLD_CONFIG, WORLD_SEED)


@pytest.fixture(scope="session")
def world_nusc(world):
    from nuscenes.nuscenes import NuScenes

    return NuScenes(version="v1.0-synthetic", dataroot=world.dataroot, verbose=False)
