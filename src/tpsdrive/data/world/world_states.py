"""The reader of the generator's 10 Hz world-state sidecar (`writer.write_world_states`, beside it here).

    ws = load_world_states(world_states_path(reader, scene_name))   # <dataroot>/<version>/world_states/<scene>.npz
    series = ego_series(ws)                                         # (S, 7) the ego's 10 Hz states

Real nuScenes has no sidecar: there the PDM scenes (eval/pdm/export.py) and the reward's scene terms
read states built from the 2 Hz annotations instead (`data.annotation_states`).
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass

import numpy as np

from ...constants import DETECTION_CLASSES, SIM_DT_S
from ...errors import DatasetError
from ..nuscenes import NuScenesReader

_WORLD_ARRAYS = ("timestamp_us", "x", "y", "yaw", "speed", "present", "size", "class_name", "instance_token")
_TIME_TOL_US = 1000




@dataclass
class WorldStates:
    """One scene's 10 Hz sidecar: timestamp_us (T,); x, y, yaw, speed, present (T, A) global; size (A, 3) l, w, h."""

    path: str
    timestamp_us: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    size: np.ndarray
    class_name: np.ndarray
    instance_token: np.ndarray

    def step_of(self, t_us: int) -> int:
        """Index of the step at timestamp ``t_us`` (DatasetError if no step lies within 1 ms)."""
        i = int(np.clip(np.searchsorted(self.timestamp_us, t_us), 0, len(self.timestamp_us) - 1))
        i = min((j for j in (i - 1, i) if j >= 0), key=lambda j: abs(int(self.timestamp_us[j]) - t_us))
        if abs(int(self.timestamp_us[i]) - t_us) > _TIME_TOL_US:
            raise DatasetError(f"{self.path}: no 10 Hz state at keyframe timestamp {t_us} (nearest {int(self.timestamp_us[i])})")
        return i


def load_world_states(path: str) -> WorldStates:
    """Read and check a world-state sidecar (``write_world_states``); DatasetError naming the file otherwise."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: world-state sidecar not found (the synthetic generator `tpsdrive generate` writes "
                           f"it; datasets without it, e.g. real nuScenes, cannot be exported to PDM scenes)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in _WORLD_ARRAYS if k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(" ".join(f"{path}: cannot read the world-state sidecar ({e}); expected an .npz file".split())) from None
    missing = [k for k in _WORLD_ARRAYS if k not in arrays]
    if missing:
        raise DatasetError(f"{path}: world-state sidecar lacks arrays {missing} (expected {list(_WORLD_ARRAYS)})")
    ws = WorldStates(path, arrays["timestamp_us"].astype(np.int64), *(arrays[k].astype(np.float64) for k in ("x", "y", "yaw", "speed")),
                     arrays["present"].astype(bool), arrays["size"].astype(np.float64), arrays["class_name"].astype(str),
                     arrays["instance_token"].astype(str))
    n_t, n_a = len(ws.timestamp_us), len(ws.class_name)
    bad = [k for k in ("x", "y", "yaw", "speed", "present") if getattr(ws, k).shape != (n_t, n_a)]
    if bad or ws.size.shape != (n_a, 3) or ws.instance_token.shape != (n_a,) or n_t < 2 or n_a < 1:
        raise DatasetError(f"{path}: inconsistent world-state shapes (expected x/y/yaw/speed/present (T, A), size (A, 3), "
                           f"class_name / instance_token (A,) with T = {n_t}, A = {n_a}; bad: {bad or 'size/instance_token/T'})")
    if np.any(np.abs(np.diff(ws.timestamp_us) - SIM_DT_S * 1e6) > _TIME_TOL_US):
        raise DatasetError(f"{path}: timestamp_us is not a uniform {SIM_DT_S} s grid")
    if not ws.present[:, 0].all() or not np.isfinite(np.stack([ws.x[:, 0], ws.y[:, 0], ws.yaw[:, 0], ws.speed[:, 0]])).all():
        raise DatasetError(f"{path}: object 0 (the ego) must be present with finite x/y/yaw/speed at every step")
    unknown = sorted(set(ws.class_name[1:]) - set(DETECTION_CLASSES))
    if unknown:
        raise DatasetError(f"{path}: class names {unknown} are not detection classes (expected one of "
                           f"{sorted(DETECTION_CLASSES)})")
    return ws


def ego_series(ws: WorldStates) -> np.ndarray:
    """(T, 6) global ego states: x, y, yaw, v, a (backward difference of v), yaw rate (backward difference of yaw)."""
    v = ws.speed[:, 0]
    yaw = np.unwrap(ws.yaw[:, 0])
    a = np.concatenate([[0.0], np.diff(v) / SIM_DT_S])
    w = np.concatenate([[0.0], np.diff(yaw) / SIM_DT_S])
    return np.stack([ws.x[:, 0], ws.y[:, 0], ws.yaw[:, 0], v, a, w], axis=1)


def world_states_path(reader: NuScenesReader, scene_name: str) -> str:
    """``<dataroot>/<version>/world_states/<scene>.npz``: the sidecar the export reads a scene's agents from."""
    return os.path.join(reader.dataroot, reader.version, "world_states", f"{scene_name}.npz")
