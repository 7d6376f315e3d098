"""NAVSIM / OpenScene logs: the pickled frame lists, navsim's scene windows and its scene filters.

    frames = load_log("navsim_logs/test/2021.05.12.22.00.38_veh-35_01008_01518.pkl")   # list of frame dicts
    scene_filter = load_scene_filter("navtest.yaml")       # or SceneFilter() (navsim's `all_scenes`)
    windows = scene_windows({log_name: frames}, scene_filter)   # {scene token: 14 frames}

The format is OpenScene's (`create_openscene_metadata.py`) as navsim reads it (navsim
`common/dataclasses.py`, `common/dataloader.py`, release v2.2); the devkit cannot be installed from
the registries (it needs nuplan-devkit from source, and PyPI's `navsim` is another package), so the
project reads the format itself. One pickle per nuPlan log: a list of frame dicts at 2 Hz in time
order. The keys read here (`REQUIRED_KEYS`; anything else is ignored):

    token                 str, the frame's nuPlan lidar_pc token (a scene is named by its current frame's)
    timestamp             int, microseconds
    log_name, scene_token, map_location   str
    roadblock_ids         list[str], the route (may be empty: navsim's `has_route` drops such scenes)
    ego2global_translation (3,) m; ego2global_rotation (4,) quaternion w, x, y, z: the ego pose, whose origin
                          is the rear axle (nuPlan's), x forward, y left, in the map's UTM frame
    ego_dynamic_state     [vx, vy, ax, ay] in the ego frame (m/s, m/s²; nuPlan's ego_pose, not rotated)
    driving_command       one-hot (4,): left, straight, right, unknown (from the route 20 m ahead, not the future)
    traffic_lights        [(lane_connector_id, is_red)]
    cams                  {CAM_F0 ... CAM_B0: {data_path, sensor2lidar_rotation (3, 3), sensor2lidar_translation
                          (3,), cam_intrinsic (3, 3), distortion}}
    lidar_path            str, relative to sensor_blobs/<split>/
    anns                  {gt_boxes (N, 7) x, y, z, l, w, h, yaw in the ego frame (z the box centre, yaw the box's
                          global yaw minus the ego's, not wrapped), gt_names (N,), gt_velocity_3d (N, 3) rotated into
                          the ego frame, instance_tokens, track_tokens}

Optional and used when present: lidar2ego_translation / lidar2ego_rotation (w, x, y, z; the camera extrinsics
are "sensor2lidar"), can_bus (18,) whose [15] is the yaw rate.

Scene windows (navsim's `filter_scenes`): the frames of a log are cut into windows of num_history_frames +
num_future_frames (4 + 10) frames starting every frame_interval frames (None: windows do not overlap); a
window shorter than that is dropped, and with has_route one whose current frame (index num_history_frames - 1)
has no roadblock ids; the scene is named by its current frame's token and kept only if it is in `tokens` (when
given) and its log in `log_names`; at most max_scenes. Unlike navsim, logs are visited in name order (navsim
takes the directory's order), so a reader's scene order does not depend on the file system.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..errors import DatasetError

__all__ = ["REQUIRED_KEYS", "SceneFilter", "load_log", "load_scene_filter", "scene_windows"]

REQUIRED_KEYS = ("token", "timestamp", "log_name", "scene_token", "map_location", "roadblock_ids",
                 "ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "driving_command",
                 "traffic_lights", "cams", "lidar_path", "anns")
ANNOTATION_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
CAMERA_KEYS = ("data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic")


@dataclass(frozen=True)
class SceneFilter:
    """navsim's SceneFilter fields that select scenes (module docstring); the defaults are its `all_scenes`."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: tuple[str, ...] | None = None
    tokens: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.num_history_frames < 1 or self.num_future_frames < 0:
            raise ValueError(f"SceneFilter: num_history_frames={self.num_history_frames}, num_future_frames="
                             f"{self.num_future_frames}; expected >= 1 and >= 0")
        if self.frame_interval is not None and self.frame_interval < 1:
            raise ValueError(f"SceneFilter: frame_interval={self.frame_interval}, expected >= 1 or None")

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames


# navsim's scene-filter yaml keys this reader does not implement (the synthetic two-stage scenes)
_UNSUPPORTED = {"include_synthetic_scenes", "synthetic_scene_tokens", "all_mapping",
                "reactive_synthetic_initial_tokens", "non_reactive_synthetic_initial_tokens"}


def load_scene_filter(path: str | Path) -> SceneFilter:
    """A navsim scene-filter yaml (`config/common/train_test_split/scene_filter/<name>.yaml`: navtest, navtrain,
    ...) as a SceneFilter; hydra's `_target_` / `_convert_` are ignored, the synthetic-scene keys must be off."""
    import yaml

    path = Path(path)
    try:
        text = path.read_text()
        doc = yaml.safe_load(text)
        # the token and log lists as written: YAML 1.1 reads an unquoted hex token of digits only as an int (with a
        # leading 0 as octal: 0000000000000003 -> 3), 0x1f or 1_234 too; BaseLoader keeps every scalar a string
        raw = yaml.load(text, Loader=yaml.BaseLoader)
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such scene-filter file") from None
    except yaml.YAMLError as e:
        raise DatasetError(f"{path}: not a YAML scene filter ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise DatasetError(f"{path}: a scene filter is a mapping of SceneFilter fields, got {type(doc).__name__}")
    known = {f.name for f in fields(SceneFilter)}
    kwargs = {}
    for key, value in doc.items():
        if key.startswith("_"):
            continue
        if key in _UNSUPPORTED:
            if value:
                raise DatasetError(f"{path}: {key}={value!r} (navsim's synthetic scenes) is not supported")
            continue
        if key not in known:
            raise DatasetError(f"{path}: unknown scene-filter key {key!r}, expected one of {sorted(known)}")
        kwargs[key] = tuple(raw[key]) if key in ("log_names", "tokens") and value is not None else value
    try:
        return SceneFilter(**kwargs)
    except (TypeError, ValueError) as e:
        raise DatasetError(f"{path}: {e}") from None


def load_log(path: str | Path) -> list[dict]:
    """One log's frames (module docstring), each checked for the keys and finite poses the reader needs; a
    missing or truncated file, a missing key or a NaN pose is a one-line DatasetError naming the file and frame."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            frames = pickle.load(f)
    except FileNotFoundError:
        raise DatasetError(f"{path}: no such NAVSIM log") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ValueError, IndexError) as e:
        raise DatasetError(f"{path}: not a readable NAVSIM log pickle ({type(e).__name__}: {e})") from None
    if not isinstance(frames, list) or not all(isinstance(fr, dict) for fr in frames):
        raise DatasetError(f"{path}: a NAVSIM log is a list of frame dicts, got {type(frames).__name__}")
    for i, fr in enumerate(frames):
        _check_frame(path, i, fr)
    return frames


def _check_frame(path: Path, i: int, fr: dict) -> None:
    where = f"{path}: frame {i} ({fr.get('token', '?')})"
    missing = [k for k in REQUIRED_KEYS if k not in fr]
    if missing:
        raise DatasetError(f"{where}: missing key(s) {missing}")
    for key, size in (("ego2global_translation", 3), ("ego2global_rotation", 4), ("ego_dynamic_state", 4),
                      ("driving_command", 4)):
        v = np.asarray(fr[key], dtype=np.float64).reshape(-1)
        if v.size < size or not np.all(np.isfinite(v[:size])):
            raise DatasetError(f"{where}: {key}={fr[key]!r}, expected {size} finite numbers")
    if abs(np.linalg.norm(np.asarray(fr["ego2global_rotation"], dtype=np.float64)) - 1.0) > 1e-3:
        raise DatasetError(f"{where}: ego2global_rotation={fr['ego2global_rotation']!r} is not a unit quaternion")
    anns = fr["anns"]
    missing = [k for k in ANNOTATION_KEYS if k not in anns]
    if missing:
        raise DatasetError(f"{where}: anns lacks {missing}")
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7) if len(anns["gt_boxes"]) else np.zeros((0, 7))
    n = len(boxes)
    if any(len(anns[k]) != n for k in ANNOTATION_KEYS):
        raise DatasetError(f"{where}: anns fields have lengths {[len(anns[k]) for k in ANNOTATION_KEYS]}, expected "
                           f"{n} each ({ANNOTATION_KEYS})")
    if not np.all(np.isfinite(boxes)):
        raise DatasetError(f"{where}: anns.gt_boxes has NaN / inf values")
    for ch, cam in fr["cams"].items():
        missing = [k for k in CAMERA_KEYS if k not in cam]
        if missing:
            raise DatasetError(f"{where}: cams[{ch}] lacks {missing}")


def scene_windows(logs: dict[str, list[dict]], scene_filter: SceneFilter) -> dict[str, list[dict]]:
    """{scene token: its num_frames frames} over the logs (name -> frames), by navsim's rules (module docstring)."""
    f = scene_filter
    step = f.frame_interval or f.num_frames
    tokens = None if f.tokens is None else set(f.tokens)
    out: dict[str, list[dict]] = {}
    for name in sorted(logs):
        if f.log_names is not None and name not in f.log_names:
            continue
        frames = logs[name]
        for start in range(0, len(frames), step):
            window = frames[start:start + f.num_frames]
            if len(window) < f.num_frames:
                continue
            current = window[f.num_history_frames - 1]
            if f.has_route and len(current["roadblock_ids"]) == 0:
                continue
            if tokens is not None and current["token"] not in tokens:
                continue
            out[current["token"]] = window
            if f.max_scenes is not None and len(out) >= f.max_scenes:
                return out
    return out

