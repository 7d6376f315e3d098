"""`tpsdrive generate`: simulate N scenes and write them as a nuScenes-format dataroot.

Deterministic from the seed: scene i is simulated from default_rng([seed, i, attempt]) and its
sensors from default_rng([seed, i, attempt, keyframe]), whatever the number of worker
processes. Scenes are split into synthetic_train / synthetic_val (every `val_every`-th scene
is val) plus synthetic_all.

Nothing already written is lost: a dataroot that already holds `v1.0-synthetic/` is refused
unless `overwrite=True`, which first removes exactly the files of the previous synthetic
dataset (its scenes' images, lidar files, maps and CAN files, listed by its own tables);
a CAN-bus file this run would write but that is not from a previous synthetic dataset
(e.g. real nuScenes CAN data) is always refused.

Interrupted runs: `<dataroot>/GENERATING.json` (the scene names this run writes) is written before the
first file and removed after the last. A run that finds it knows the previous one was stopped (Ctrl-C,
SIGKILL, a full disk) and removes exactly that run's files before generating again — the world is
deterministic, so this is a resume. Pool workers die with the generating process (Linux:
PR_SET_PDEATHSIG), so a killed run leaves no process writing behind it.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import json
import multiprocessing
import os
import shutil
import signal
import socket
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field

from ...constants import KEYFRAME_HZ
from ...fileio import atomic_json
from .capture import CaptureConfig, KeyframeCapture, capture_keyframe, ground_raster
from .layout import LayoutConfig
from .scenario import Scenario, ScenarioConfig, build_scenario
from .sensors import camera_rig
from .writer import (TABLES, VERSION, light_state_changes, scene_start_us, scene_tables, static_tables, token,
                     write_dataset_files)


class DatarootExistsError(FileExistsError):
    """The target dataroot already holds data this run would overwrite."""


@dataclass(frozen=True)
class WorldConfig:
    """Everything that defines a generated dataset (besides the seed and the scene count)."""

    layout: LayoutConfig = field(default_factory=LayoutConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    capture: CaptureConfig = field(default_factory=CaptureConfig)
    val_every: int = 5  # scene i is in synthetic_val when i % val_every == val_every - 1
    jpeg_quality: int = 92

    def __post_init__(self) -> None:
        if self.val_every < 2:
            raise ValueError(f"{self.val_every=} must be >= 2 (else synthetic_train is empty)")
        if not 50 <= self.jpeg_quality <= 100:
            raise ValueError(f"{self.jpeg_quality=} outside [50, 100]")


@dataclass
class SceneResult:
    """One generated scene: the simulation, its captures (the generator's own ground truth) and its rows."""

    index: int
    scenario: Scenario
    captures: list[KeyframeCapture]
    tables: dict[str, list[dict]]
    seconds: float


def scene_name(index: int) -> str:
    return f"scene-{index + 1:04d}"


def generate_scene(dataroot: str, index: int, seed: int, cfg: WorldConfig, keep_images: bool = False) -> SceneResult:
    """Simulate, capture and write scene `index`. Captures keep images only if asked (memory)."""
    t = time.perf_counter()
    scenario = build_scenario(scene_name(index), (seed, index), cfg.layout, cfg.scenario,
                              turn=("left", "straight", "right")[index % 3])
    rig = camera_rig(cfg.capture.cameras)
    ground = ground_raster(scenario, cfg.capture.ground_resolution_m)
    n_keyframes = int(round(cfg.scenario.duration_s * KEYFRAME_HZ))
    captures = [capture_keyframe(scenario, k, cfg.capture, ground, rig) for k in range(n_keyframes)]
    tables = scene_tables(scenario, index, captures, rig, cfg.capture.lidar, dataroot, cfg.jpeg_quality)
    if not keep_images:
        for cap in captures:
            cap.images, cap.instance_masks, cap.lidar_points = {}, {}, cap.lidar_points[:0]
    return SceneResult(index, scenario, captures, tables, time.perf_counter() - t)


def _worker(args) -> SceneResult:
    return generate_scene(*args)


MARKER = "GENERATING.json"  # <dataroot>/GENERATING.json: a generate run in progress (or interrupted), its scenes


def _die_with_parent(parent_pid: int) -> None:
    """Pool-worker initializer: SIGKILL this worker when the generating process dies (a killed parent would
    otherwise leave workers writing images, then blocking for good on their result pipe). Linux only."""
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG = 1
        except (OSError, AttributeError):
            pass
    if multiprocessing.get_start_method() == "fork" and os.getppid() != parent_pid:  # it died before prctl
        os._exit(1)


def generate(dataroot: str, n_scenes: int, seed: int = 0, cfg: WorldConfig | None = None, workers: int | None = None,
             progress: bool = False, overwrite: bool = False) -> list[SceneResult]:
    """Generate a dataset; returns the per-scene results (simulations and ground truth kept in memory)."""
    if n_scenes < 1:
        raise ValueError(f"{n_scenes=} must be >= 1")
    if seed < 0:
        raise ValueError(f"{seed=} must be >= 0")
    cfg = cfg or WorldConfig()
    workers = workers or min(n_scenes, os.cpu_count() or 1, 4)
    os.makedirs(dataroot, exist_ok=True)
    names = [scene_name(i) for i in range(n_scenes)]
    _clear_interrupted(dataroot)
    _clear_previous(dataroot, names, overwrite)
    marker = os.path.join(dataroot, MARKER)
    atomic_json(marker, {"version": VERSION, "scenes": names, "seed": seed, "pid": os.getpid(),
                         "host": socket.gethostname()})
    jobs = [(dataroot, i, seed, cfg) for i in range(n_scenes)]
    if workers > 1:
        with ProcessPoolExecutor(workers, initializer=_die_with_parent, initargs=(os.getpid(),)) as pool:
            results = []
            for res in pool.map(_worker, jobs):
                results.append(res)
                if progress:
                    print(f"  {res.scenario.name}: {res.scenario.description()} ({res.seconds:.1f} s)", flush=True)
    else:
        results = []
        for job in jobs:
            results.append(_worker(job))
            if progress:
                print(f"  {results[-1].scenario.name}: {results[-1].scenario.description()} ({results[-1].seconds:.1f} s)", flush=True)
    tables = static_tables()
    for name in TABLES:
        tables.setdefault(name, [])
    for res in results:
        for name, rows in res.tables.items():
            tables[name].extend(rows)
    names = [scene_name(i) for i in range(n_scenes)]
    val = [n for i, n in enumerate(names) if i % cfg.val_every == cfg.val_every - 1]
    splits = {"synthetic_train": [n for n in names if n not in val], "synthetic_val": val, "synthetic_all": names}
    lights = {res.scenario.name: light_state_changes(res.scenario, scene_start_us(res.index)) for res in results}
    write_dataset_files(dataroot, tables, splits, lights)
    with contextlib.suppress(FileNotFoundError):
        os.remove(marker)  # last: the dataset is complete
    return results


def _alive(pid) -> bool:
    """Whether process ``pid`` (this host) exists and is not a zombie."""
    if not isinstance(pid, int) or pid <= 0 or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


def _scene_files(dataroot: str, name: str) -> list[str]:
    """Every file `scene_tables` writes for scene ``name`` (and their .tmp partials)."""
    patterns = (f"samples/*/{name}__*", f"maps/expansion/synthetic-{name}.json*", f"can_bus/{name}_pose.json*",
                f"maps/{token(name, 'map')}.png*", f"{VERSION}/world_states/{name}.npz*",
                f"maps/expansion/.synthetic-{name}.json.tmp", f"can_bus/.{name}_pose.json.tmp")  # atomic_json's temps
    return [p for pattern in patterns for p in glob.glob(os.path.join(dataroot, pattern))]


def _clear_interrupted(dataroot: str) -> None:
    """If a previous generate run into ``dataroot`` was interrupted (its marker is still there), remove exactly the
    files it wrote (its scenes' files and its version folder, which it alone created), then the marker."""
    marker = os.path.join(dataroot, MARKER)
    if not os.path.isfile(marker):
        return
    try:
        with open(marker) as f:
            doc = json.load(f)
        names = list(doc["scenes"])
    except (OSError, ValueError, KeyError, TypeError):
        raise DatarootExistsError(f"{marker} is unreadable: cannot tell which files the interrupted run wrote; "
                                  "remove the partial dataset by hand") from None
    if doc.get("host") == socket.gethostname() and _alive(doc.get("pid")):
        raise DatarootExistsError(f"{dataroot}: another tpsdrive generate (pid {doc['pid']}) is writing into it; wait "
                                  f"for it, or stop it and run again")
    print(f"{dataroot}: a previous generate run was interrupted ({len(names)} scenes); removing its files and "
          "generating again", flush=True)
    for name in names:
        for path in _scene_files(dataroot, name):
            os.remove(path)
    vdir = os.path.join(dataroot, VERSION)
    if os.path.isdir(vdir):
        shutil.rmtree(vdir)
    os.remove(marker)


def _clear_previous(dataroot: str, new_scenes: list[str], overwrite: bool) -> None:
    """Refuse to overwrite, or (overwrite=True) remove exactly the previous synthetic dataset's files."""
    vdir = os.path.join(dataroot, VERSION)
    old_scenes: list[str] = []
    if os.path.isdir(vdir):
        if not overwrite:
            raise DatarootExistsError(f"{vdir} already exists; pass --overwrite to replace that synthetic dataset")
        scene_table = os.path.join(vdir, "scene.json")
        try:
            with open(scene_table) as f:
                old_scenes = [rec["name"] for rec in json.load(f)]
        except (OSError, ValueError, KeyError, TypeError):
            raise DatarootExistsError(f"{scene_table} is missing or unreadable: cannot tell which files are synthetic; "
                                      "remove the old dataset by hand") from None
    for name in new_scenes:
        can = os.path.join(dataroot, "can_bus", f"{name}_pose.json")
        if os.path.exists(can) and name not in old_scenes:
            raise DatarootExistsError(f"{can} exists and is not from a synthetic dataset; refusing to overwrite it")
    for name in old_scenes:
        for pattern in (f"samples/*/{name}__*", f"maps/expansion/synthetic-{name}.json", f"can_bus/{name}_pose.json"):
            for path in glob.glob(os.path.join(dataroot, pattern)):
                os.remove(path)
    if old_scenes:
        with open(os.path.join(vdir, "map.json")) as f:
            for rec in json.load(f):
                path = os.path.join(dataroot, rec["filename"])
                if os.path.exists(path):
                    os.remove(path)
        shutil.rmtree(vdir)
