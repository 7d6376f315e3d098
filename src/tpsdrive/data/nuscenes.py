"""The ONE nuScenes reader: real nuScenes and our synthetic world (nuScenes format) alike.

Built on the devkit's ``NuScenes`` tables. ``reader[i]`` returns ``(Sample, Targets)`` for the
i-th keyframe; order = scene order (the ``scene`` table's order, filtered by the split), then
keyframes in time order.

Rules (each stated once, here):

- Reference frame of a keyframe: the ego pose of its LIDAR_TOP sample_data (what the devkit's
  evaluation uses). Everything returned is in that ego frame (x forward, y left) unless stated.
- Cameras: intrinsics from calibrated_sensor; ``sensor_to_ego`` is the calibrated_sensor pose
  composed with the camera's own ego pose and expressed in the keyframe (LIDAR_TOP) ego frame,
  i.e. ``inv(ego_lidar) ∘ ego_cam ∘ calibrated_sensor``. When the camera and lidar ego poses
  coincide (synthetic data) this is exactly the calibrated_sensor pose.
- Kinematics (current ego frame): from the CAN bus when ``<dataroot>/can_bus/`` exists — the
  'pose' message nearest in time to the keyframe (``vel[:2]``, ``accel[:2]``,
  ``rotation_rate[2]``), source 'can_bus'; if the scene has no CAN data (devkit blacklist,
  missing file, name not ``scene-NNNN``) or the nearest message is more than
  ``CAN_MAX_GAP_S`` away, the ego-pose rule is used. The devkit's CAN blacklist lists real
  nuScenes scene numbers; it is honoured only for the real versions (v1.0-mini/-trainval/-test),
  so synthetic scenes with those numbers keep their CAN data.
  Ego-pose rule (source 'ego_pose'), from keyframe ego poses p_k at times t_k: velocity =
  (p_{k+1} - p_{k-1}) / (t_{k+1} - t_{k-1}) (central), one-sided at the scene ends; yaw rate the
  same on the wrapped yaw; acceleration = (v_{k+1/2} - v_{k-1/2}) / ((t_{k+1} - t_{k-1}) / 2) with
  v_{k+1/2} = (p_{k+1} - p_k) / (t_{k+1} - t_k), at the ends the value of the nearest interior
  keyframe; a scene of one keyframe has zeros (acceleration zero below three keyframes).
  Global vectors are rotated into the current ego frame.
- Future trajectory: the next ``NAVSIM_FUTURE_STEPS`` (8) keyframes' ego poses (x, y, heading)
  in the current ego frame; past the scene end ``valid`` is False and the last valid pose
  repeats (the current pose (0, 0, 0) if there is none).
- Command (ST-P3 / UniAD / VAD rule): y of the 6th waypoint (3 s; the last valid one if the scene
  ends earlier) in the current ego frame: y >= COMMAND_LATERAL_THRESHOLD_M -> 'left',
  y <= -COMMAND_LATERAL_THRESHOLD_M -> 'right', else 'straight' (also when no waypoint is valid).
- GT boxes: every sample_annotation whose category has a detection name
  (``category_to_detection_name``; others are skipped; no lidar-point filtering here — the
  devkit eval filters). Size (w, l, h) -> (l, w, h). Velocity: ``nusc.box_velocity`` (global,
  absolute, not relative to the ego) rotated into the ego frame; NaN (single-frame instance or
  too large time gap) -> 0. Visibility: the visibility record's level ('v0-40' .. 'v80-100') ->
  1..4, 0 when unknown. Attribute: the first attribute's name, '' if none.
- Map: ``<dataroot>/maps/expansion/<log location>.json`` via ``map_expansion`` (not NuScenesMap),
  cropped around the ego (square of half-side ``map_radius_m``, global frame), then moved into
  the ego frame. Missing file -> empty VectorMap and one warning per location.
- Traffic-light states: sidecar ``<dataroot>/<version>/traffic_light_states.json`` (format
  'tpsdrive.traffic_light_states/1'): state at t = the last change with t_us <= t, 'unknown'
  before the first change, for lights not listed, and when there is no sidecar (real nuScenes).
- Scene labels: 'lighting' = 'night' if the word 'night' is in the scene description else 'day';
  'weather' = 'rain' if a word starting with 'rain' is in it else 'clear'; 'location' = the log's.
- BEV: ``bev_source.render(vector_map_ego, boxes_t, rng)`` with
  ``rng = np.random.default_rng([seed, zlib.crc32(sample_token)])``; None without a source.

Bad input raises ``DatasetError`` (a ValueError) with a one-line message naming the file (or
token) and what was expected.
"""

from __future__ import annotations

import bisect
import json
import os
import re
import warnings
import zlib
from dataclasses import dataclass

import numpy as np
from PIL import Image

from ..constants import (
    CAMERA_CHANNELS,
    COMMAND_LATERAL_THRESHOLD_M,
    COMMANDS,
    DETECTION_CLASSES,
    KEYFRAME_DT_S,
    LIDAR_CHANNEL,
    NAVSIM_FUTURE_STEPS,
    NUSCENES_FUTURE_STEPS,
    VISIBILITY_LEVELS,
)
from ..frames import Pose, global_to_ego, quaternion_yaw, wrap_angle
from ..types import Boxes, CameraImage, EgoKinematics, Sample, Targets, Trajectory, VectorMap
from .map_expansion import ExpansionMap, MapFormatError, load_expansion_map

TABLE_NAMES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
REAL_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
LIGHT_STATES_FILE = "traffic_light_states.json"
LIGHT_STATES_FORMAT = "tpsdrive.traffic_light_states/1"
CAN_MAX_GAP_S = 0.5
_VIS_LEVEL_TO_INT = {level: int(tok) for tok, (level, _, _) in VISIBILITY_LEVELS.items()}


class DatasetError(ValueError):
    """A dataset file is missing or malformed; the message is one line naming the file and what was expected."""


def _one_line(text: str) -> str:
    return " ".join(str(text).split())


def check_tables(dataroot: str, version: str) -> dict[str, list]:
    """Parse the 13 nuScenes tables of ``<dataroot>/<version>/``; raise DatasetError on a missing / bad one.

    Returns table name -> parsed list (handed to the devkit so nothing is parsed twice).
    """
    if not os.path.isdir(dataroot):
        raise DatasetError(f"{dataroot}: dataroot folder not found (expected a nuScenes dataroot)")
    table_root = os.path.join(dataroot, version)
    if not os.path.isdir(table_root):
        raise DatasetError(f"{table_root}: version folder not found (expected <dataroot>/{version}/ holding the 13 nuScenes tables)")
    tables = {}
    for name in TABLE_NAMES:
        path = os.path.join(table_root, f"{name}.json")
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: missing nuScenes table (expected a JSON list of {name} records)")
        try:
            with open(path) as f:
                table = json.load(f)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(
                _one_line(f"{path}: not valid JSON ({e}); expected a JSON list of {name} records (truncated file?)")
            ) from None
        if not isinstance(table, list):
            raise DatasetError(f"{path}: expected a JSON list of {name} records, got a JSON {type(table).__name__}")
        tables[name] = table
    if not tables["map"]:
        raise DatasetError(f"{os.path.join(table_root, 'map.json')}: expected at least one map record (with log_tokens)")
    return tables


def _make_nuscenes(dataroot: str, version: str, tables: dict[str, list]):
    """A devkit NuScenes over already-parsed tables (the devkit's own loader, fed from memory)."""
    from nuscenes.nuscenes import NuScenes

    class _Preloaded(NuScenes):
        def __load_table__(self, table_name):  # noqa: N802 - devkit hook name (not name-mangled: ends with __)
            if table_name in tables:
                return tables.pop(table_name)
            return super().__load_table__(table_name)

    try:
        return _Preloaded(version=version, dataroot=dataroot, verbose=False)
    except Exception as e:  # the devkit raises bare asserts / KeyErrors on broken links
        raise DatasetError(_one_line(f"{os.path.join(dataroot, version)}: the devkit could not index the tables ({type(e).__name__}: {e})")) from None


@dataclass
class _Scene:
    token: str
    name: str
    location: str
    description: str
    sample_tokens: list[str]  # keyframes, time order
    timestamps: np.ndarray  # (K,) int µs
    ego_poses: list[Pose]  # LIDAR_TOP ego poses, ego -> global


class NuScenesReader:
    """Keyframes of a nuScenes-format dataset as ``(Sample, Targets)``.

    dataroot / version: the dataset (``<dataroot>/<version>/*.json``).
    split: None (all scenes), a devkit split name (``create_splits_scenes``), or a key of
        ``<dataroot>/<version>/splits.json``.
    bev_source: object with ``render(vector_map_ego, boxes_t, rng) -> (C, H, W)``, or None.
    delta_keyframes: Δt of the world model, in keyframes.
    map_radius_m: half-side of the map crop square (m).
    seed: base seed of the per-sample BEV rng.
    """

    def __init__(
        self,
        dataroot: str,
        version: str,
        split: str | None = None,
        bev_source=None,
        delta_keyframes: int = 1,
        map_radius_m: float = 75.0,
        seed: int = 0,
    ) -> None:
        if delta_keyframes < 1:
            raise ValueError(f"{delta_keyframes=}, expected >= 1")
        self.dataroot = str(dataroot)
        self.version = version
        self.split = split
        self.bev_source = bev_source
        self.delta_keyframes = int(delta_keyframes)
        self.map_radius_m = float(map_radius_m)
        self.seed = int(seed)

        tables = check_tables(self.dataroot, version)
        self.nusc = _make_nuscenes(self.dataroot, version, tables)
        self._vis_level = {v["token"]: _VIS_LEVEL_TO_INT.get(v.get("level", ""), 0) for v in self.nusc.visibility}

        scene_names = self._split_scene_names(split)
        self._scenes: list[_Scene] = []
        self._index: list[tuple[int, int]] = []  # reader index -> (scene index, keyframe index)
        for rec in self.nusc.scene:
            if scene_names is not None and rec["name"] not in scene_names:
                continue
            scene = self._build_scene(rec)
            si = len(self._scenes)
            self._scenes.append(scene)
            self._index.extend((si, k) for k in range(len(scene.sample_tokens)))
        if not self._index:
            raise DatasetError(f"{os.path.join(self.dataroot, version)}: no keyframes in split {split!r}")
        self.sample_tokens = [self._scenes[s].sample_tokens[k] for s, k in self._index]
        self._token_to_index = {t: i for i, t in enumerate(self.sample_tokens)}

        self._light_states = self._load_light_states()
        self._can = None
        self._can_cache: dict[str, dict | None] = {}
        if os.path.isdir(os.path.join(self.dataroot, "can_bus")):
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus

            self._can = NuScenesCanBus(dataroot=self.dataroot)
            if version not in REAL_VERSIONS:
                self._can.can_blacklist = []  # the blacklist names real nuScenes scenes only
        self._maps: dict[str, ExpansionMap | None] = {}

    # --- construction ---
    def _split_scene_names(self, split: str | None) -> set[str] | None:
        if split is None:
            return None
        from nuscenes.utils.splits import create_splits_scenes

        predefined = create_splits_scenes()
        if split in predefined:
            return set(predefined[split])
        path = os.path.join(self.dataroot, self.version, "splits.json")
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: not found; split {split!r} is not a devkit split, so a custom splits.json is expected")
        try:
            with open(path) as f:
                splits = json.load(f)
        except json.JSONDecodeError as e:
            raise DatasetError(_one_line(f"{path}: not valid JSON ({e}); expected {{split name: [scene names]}}")) from None
        if not isinstance(splits, dict) or split not in splits or not isinstance(splits[split], list):
            keys = sorted(splits) if isinstance(splits, dict) else []
            raise DatasetError(f"{path}: expected a list of scene names under {split!r} (splits found: {keys})")
        known = {s["name"] for s in self.nusc.scene}
        missing = [n for n in splits[split] if n not in known]
        if missing:
            raise DatasetError(f"{path}: split {split!r} names scenes not in the scene table: {missing[:5]}")
        return set(splits[split])

    def _build_scene(self, rec: dict) -> _Scene:
        nusc = self.nusc
        log = nusc.get("log", rec["log_token"])
        tokens = []
        tok = rec["first_sample_token"]
        while tok:
            tokens.append(tok)
            tok = nusc.get("sample", tok)["next"]
        tokens.sort(key=lambda t: nusc.get("sample", t)["timestamp"])
        poses = []
        for t in tokens:
            sample = nusc.get("sample", t)
            if LIDAR_CHANNEL not in sample["data"]:
                raise DatasetError(f"{os.path.join(self.dataroot, self.version, 'sample_data.json')}: sample {t} has no {LIDAR_CHANNEL} keyframe sample_data (needed for its ego pose)")
            poses.append(self._ego_pose_of(sample["data"][LIDAR_CHANNEL]))
        times = np.array([nusc.get("sample", t)["timestamp"] for t in tokens], dtype=np.int64)
        return _Scene(rec["token"], rec["name"], log["location"], rec.get("description", ""), tokens, times, poses)

    def _ego_pose_of(self, sample_data_token: str) -> Pose:
        sd = self.nusc.get("sample_data", sample_data_token)
        rec = self.nusc.get("ego_pose", sd["ego_pose_token"])
        values = np.asarray(list(rec["translation"]) + list(rec["rotation"]), dtype=np.float64)
        if values.shape != (7,) or not np.all(np.isfinite(values)):
            raise DatasetError(
                f"{os.path.join(self.dataroot, self.version, 'ego_pose.json')}: ego pose {rec['token']} of sample_data "
                f"{sample_data_token} has NaN/inf or malformed values (expected finite translation[3], rotation[4])"
            )
        return Pose.from_record(rec)

    def _load_light_states(self) -> dict:
        path = os.path.join(self.dataroot, self.version, LIGHT_STATES_FILE)
        if not os.path.isfile(path):
            return {}
        try:
            with open(path) as f:
                data = json.load(f)
        except json.JSONDecodeError as e:
            raise DatasetError(_one_line(f"{path}: not valid JSON ({e}); expected format {LIGHT_STATES_FORMAT!r}")) from None
        if not isinstance(data, dict) or data.get("format") != LIGHT_STATES_FORMAT or not isinstance(data.get("scenes"), dict):
            raise DatasetError(f"{path}: expected {{'format': {LIGHT_STATES_FORMAT!r}, 'scenes': {{scene: {{light: [[t_us, state], ...]}}}}}}")
        out = {}
        for scene_name, lights in data["scenes"].items():
            out[scene_name] = {}
            for light, changes in lights.items():
                changes = sorted((int(t), str(s)) for t, s in changes)
                bad = [s for _, s in changes if s not in ("red", "yellow", "green")]
                if bad:
                    raise DatasetError(f"{path}: light {light} of {scene_name} has state {bad[0]!r}, expected red/yellow/green")
                out[scene_name][light] = ([t for t, _ in changes], [s for _, s in changes])
        return out

    # --- indexing ---
    def __len__(self) -> int:
        return len(self._index)

    def index_of(self, token: str) -> int:
        """Reader index of a sample token (KeyError if the token is not in this reader's split)."""
        try:
            return self._token_to_index[token]
        except KeyError:
            raise KeyError(f"sample token {token!r} is not in this reader (split {self.split!r})") from None

    def __getitem__(self, i: int) -> tuple[Sample, Targets]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} keyframes")
        si, k = self._index[i]
        scene = self._scenes[si]
        token = scene.sample_tokens[k]
        sample = self.nusc.get("sample", token)
        ego = scene.ego_poses[k]

        cameras = {ch: self._camera(sample, ch, ego) for ch in CAMERA_CHANNELS}
        trajectory = self._trajectory(scene, k)
        boxes = self._boxes(sample, ego)

        kf = k + self.delta_keyframes
        if kf < len(scene.sample_tokens):
            future_token = scene.sample_tokens[kf]
            future_pose = scene.ego_poses[kf]
            future_boxes = self._boxes(self.nusc.get("sample", future_token), future_pose)
        else:
            future_token = future_pose = future_boxes = None

        vmap = self._vector_map(scene, int(sample["timestamp"]), ego)
        bev = None
        if self.bev_source is not None:
            rng = np.random.default_rng([self.seed, zlib.crc32(token.encode("utf-8"))])
            bev = np.asarray(self.bev_source.render(vmap, boxes, rng), dtype=np.float32)

        return (
            Sample(
                token=token, scene_token=scene.token, timestamp_us=int(sample["timestamp"]), cameras=cameras, bev=bev,
                command=navigation_command(trajectory), kinematics=self._kinematics(scene, k), ego_pose=ego,
            ),
            Targets(
                boxes=boxes, future_boxes=future_boxes, future_token=future_token, future_ego_pose=future_pose,
                trajectory=trajectory, scene_labels=scene_labels(scene.description, scene.location), vector_map=vmap,
            ),
        )

    # --- per-keyframe pieces ---
    def _camera(self, sample: dict, channel: str, ego: Pose) -> CameraImage:
        sd_token = sample["data"].get(channel)
        if sd_token is None:
            raise DatasetError(f"{os.path.join(self.dataroot, self.version, 'sample_data.json')}: sample {sample['token']} has no {channel} keyframe sample_data")
        sd = self.nusc.get("sample_data", sd_token)
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        intrinsic = np.asarray(cs.get("camera_intrinsic", []), dtype=np.float64)
        if intrinsic.shape != (3, 3):
            raise DatasetError(f"{os.path.join(self.dataroot, self.version, 'calibrated_sensor.json')}: calibrated_sensor {cs['token']} ({channel}) has camera_intrinsic of shape {intrinsic.shape}, expected (3, 3)")
        cam_ego = self._ego_pose_of(sd_token)
        sensor_to_ego = ego.inverse().compose(cam_ego).compose(Pose.from_record(cs))
        path = os.path.join(self.dataroot, sd["filename"])
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: image file missing ({channel} of sample {sample['token']}; expected an image file)")
        try:
            with Image.open(path) as im:
                image = np.array(im.convert("RGB"), dtype=np.uint8)
        except OSError as e:
            raise DatasetError(_one_line(f"{path}: cannot read image ({e}); expected an RGB image file")) from None
        return CameraImage(channel, image, intrinsic, sensor_to_ego)

    def _boxes(self, sample: dict, ego: Pose) -> Boxes:
        from nuscenes.eval.detection.utils import category_to_detection_name

        nusc = self.nusc
        inv = ego.inverse()
        rows = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            vel = np.nan_to_num(np.asarray(nusc.box_velocity(ann_token), dtype=np.float64), nan=0.0)  # (3,) global
            w, l, h = (float(v) for v in ann["size"])
            attrs = ann.get("attribute_tokens") or []
            rows.append((
                ann["translation"], (l, w, h), quaternion_yaw(ann["rotation"]), vel, DETECTION_CLASSES.index(name),
                self._vis_level.get(ann.get("visibility_token", ""), 0), int(ann.get("num_lidar_pts", 0)),
                ann["instance_token"], nusc.get("attribute", attrs[0])["name"] if attrs else "",
            ))
        if not rows:
            return Boxes.empty()
        centers = global_to_ego(np.array([r[0] for r in rows], dtype=np.float64), ego)  # (M, 3)
        yaw = np.asarray(inv.apply_yaw(np.array([r[2] for r in rows])), dtype=np.float64)
        vel = (np.array([r[3] for r in rows]) @ inv.rotation.T)[:, :2]  # (M, 2) rotated only
        return Boxes(
            center=centers, size=np.array([r[1] for r in rows], dtype=np.float64), yaw=yaw, velocity=vel,
            class_index=np.array([r[4] for r in rows], dtype=np.int64), visibility=np.array([r[5] for r in rows], dtype=np.int64),
            num_lidar_pts=np.array([r[6] for r in rows], dtype=np.int64),
            instance_tokens=[r[7] for r in rows], attributes=[r[8] for r in rows],
        )

    def _trajectory(self, scene: _Scene, k: int) -> Trajectory:
        ego = scene.ego_poses[k]
        poses = np.zeros((NAVSIM_FUTURE_STEPS, 3))
        valid = np.zeros(NAVSIM_FUTURE_STEPS, dtype=bool)
        last = np.zeros(3)
        for j in range(NAVSIM_FUTURE_STEPS):
            kk = k + 1 + j
            if kk < len(scene.ego_poses):
                p = scene.ego_poses[kk]
                xy = global_to_ego(p.translation[None], ego)[0, :2]
                last = np.array([xy[0], xy[1], float(wrap_angle(p.yaw - ego.yaw))])
                valid[j] = True
            poses[j] = last
        return Trajectory(poses, valid, dt=KEYFRAME_DT_S)

    def _kinematics(self, scene: _Scene, k: int) -> EgoKinematics:
        can = self._can_at(scene, k)
        if can is not None:
            return can
        return ego_pose_kinematics(scene.ego_poses, scene.timestamps, k)

    def _can_pose_messages(self, scene_name: str) -> dict | None:
        if scene_name not in self._can_cache:
            msgs = None
            try:
                raw = self._can.get_messages(scene_name, "pose", print_warnings=False)
                if isinstance(raw, list) and raw:
                    raw = sorted(raw, key=lambda m: m["utime"])
                    msgs = {
                        "utime": np.array([m["utime"] for m in raw], dtype=np.int64),
                        "vel": np.array([m["vel"] for m in raw], dtype=np.float64).reshape(-1, 3),
                        "accel": np.array([m["accel"] for m in raw], dtype=np.float64).reshape(-1, 3),
                        "rotation_rate": np.array([m["rotation_rate"] for m in raw], dtype=np.float64).reshape(-1, 3),
                    }
            except Exception:  # blacklisted / missing / unparsable: no CAN data for this scene
                msgs = None
            self._can_cache[scene_name] = msgs
        return self._can_cache[scene_name]

    def _can_at(self, scene: _Scene, k: int) -> EgoKinematics | None:
        if self._can is None:
            return None
        msgs = self._can_pose_messages(scene.name)
        if msgs is None:
            return None
        t = int(scene.timestamps[k])
        ut = msgs["utime"]
        j = int(np.searchsorted(ut, t))
        cands = [c for c in (j - 1, j) if 0 <= c < len(ut)]
        best = min(cands, key=lambda c: abs(int(ut[c]) - t))
        if abs(int(ut[best]) - t) > CAN_MAX_GAP_S * 1e6:
            return None
        vel, acc, rr = msgs["vel"][best], msgs["accel"][best], msgs["rotation_rate"][best]
        if not (np.all(np.isfinite(vel)) and np.all(np.isfinite(acc)) and np.isfinite(rr[2])):
            return None
        return EgoKinematics(vel[:2].copy(), acc[:2].copy(), float(rr[2]), "can_bus")

    def _vector_map(self, scene: _Scene, t_us: int, ego: Pose) -> VectorMap:
        emap = self._map(scene.location)
        if emap is None:
            return VectorMap()
        center = ego.translation[:2]
        states = {}
        scene_lights = self._light_states.get(scene.name, {})
        for tok in emap.crop_light_tokens(center, self.map_radius_m):
            if tok in scene_lights:
                times, values = scene_lights[tok]
                idx = bisect.bisect_right(times, t_us)
                if idx > 0:
                    states[tok] = values[idx - 1]
        return emap.crop(center, self.map_radius_m, states).transformed(ego.inverse())

    def _map(self, location: str) -> ExpansionMap | None:
        if location not in self._maps:
            path = os.path.join(self.dataroot, "maps", "expansion", f"{location}.json")
            if not os.path.isfile(path):
                warnings.warn(f"{path}: map-expansion file not found; vector maps for location {location!r} are empty", stacklevel=3)
                self._maps[location] = None
            else:
                try:
                    self._maps[location] = load_expansion_map(path)
                except MapFormatError as e:
                    raise DatasetError(str(e)) from None
        return self._maps[location]


def navigation_command(trajectory: Trajectory) -> int:
    """ST-P3 / UniAD / VAD command id from the future path (current ego frame, y left).

    y of waypoint NUSCENES_FUTURE_STEPS (3 s), or of the last valid one before it:
    y >= COMMAND_LATERAL_THRESHOLD_M -> 'left', y <= -threshold -> 'right', else 'straight'.
    """
    valid = np.flatnonzero(trajectory.valid[:NUSCENES_FUTURE_STEPS])
    if len(valid) == 0:
        return COMMANDS.index("straight")
    y = float(trajectory.poses[valid[-1], 1])
    if y >= COMMAND_LATERAL_THRESHOLD_M:
        return COMMANDS.index("left")
    if y <= -COMMAND_LATERAL_THRESHOLD_M:
        return COMMANDS.index("right")
    return COMMANDS.index("straight")


def ego_pose_kinematics(ego_poses: list[Pose], timestamps_us: np.ndarray, k: int) -> EgoKinematics:
    """Kinematics at keyframe k from keyframe ego poses (finite differences; rule in the module docstring).

    ego_poses: K poses ego -> global; timestamps_us: (K,). Returns vectors in the ego frame at k.
    """
    n = len(ego_poses)
    t = np.asarray(timestamps_us, dtype=np.float64) * 1e-6
    xy = np.array([p.translation[:2] for p in ego_poses])  # (K, 2) global
    yaw = np.array([p.yaw for p in ego_poses])
    rot = ego_poses[k].rotation[:2, :2]  # ego -> global (2D part)
    if n < 2:
        return EgoKinematics(np.zeros(2), np.zeros(2), 0.0, "ego_pose")
    a, b = max(k - 1, 0), min(k + 1, n - 1)
    dt = t[b] - t[a]
    vel = (xy[b] - xy[a]) / dt
    yaw_rate = float(wrap_angle(yaw[b] - yaw[a]) / dt)
    acc = np.zeros(2)
    if n >= 3:
        c = min(max(k, 1), n - 2)  # nearest interior keyframe
        v_next = (xy[c + 1] - xy[c]) / (t[c + 1] - t[c])
        v_prev = (xy[c] - xy[c - 1]) / (t[c] - t[c - 1])
        acc = (v_next - v_prev) / ((t[c + 1] - t[c - 1]) / 2.0)
    return EgoKinematics(rot.T @ vel, rot.T @ acc, yaw_rate, "ego_pose")


_NIGHT = re.compile(r"\bnight\b", re.IGNORECASE)
_RAIN = re.compile(r"\brain\w*", re.IGNORECASE)


def scene_labels(description: str, location: str) -> dict[str, str]:
    """'lighting' ('day'|'night'), 'weather' ('clear'|'rain') from a scene description, plus 'location'."""
    return {
        "lighting": "night" if _NIGHT.search(description or "") else "day",
        "weather": "rain" if _RAIN.search(description or "") else "clear",
        "location": location,
    }
