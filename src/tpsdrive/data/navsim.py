"""The NAVSIM / OpenScene reader: navsim's scenes as the project's `(Sample, Targets)`, at each scene's current frame.

    reader = NavsimReader("/data/openscene", "test", scene_filter=load_scene_filter("navtest.yaml"))
    sample, targets = reader[0]          # reader.sample_tokens[0] is the scene token (its current frame's token)

Layout (the NAVSIM user's `$OPENSCENE_DATA_ROOT`; data/navsim_logs.py has the pickles' keys):

    navsim_logs/<split>/<log_name>.pkl                       one per log: its frames at 2 Hz
    sensor_blobs/<split>/<log_name>/CAM_F0/<hash>.jpg ...    the eight cameras (a frame's cams[ch].data_path)
    sensor_blobs/<split>/<log_name>/MergedPointCloud/<hash>.pcd

A scene is navsim's window of 4 history + 10 future frames (`SceneFilter`); the keyframe the reader returns is
its current frame, index num_history_frames - 1 = 3. What each field is, against navsim's own dataclasses:

- frames: the ego frame is nuPlan's, origin the rear axle, x forward, y left (the nuScenes ego frame's convention,
  whose origin is also the rear axle); `Sample.ego_pose` = ego2global in the map's UTM frame, planar as navsim's
  SE2 poses: (x, y, the w, x, y, z quaternion's yaw), z kept, pitch and roll dropped (`ego_pose`).
- `Sample.cameras`: the NAVSIM rig (constants.NAVSIM_CAMERA_CHANNELS, the eight in navsim's order), images read
  from sensor_blobs (`images=False`: empty images, for readers of annotations only); sensor_to_ego = the cams'
  sensor2lidar extrinsics as they are: nuPlan's camera -> vehicle extrinsics under another name, which navsim
  itself uses against the ego-frame merged point cloud (lidar2ego is not read, as navsim does not).
- `Sample.command`: the log's driving_command (left / straight / right from the route 20 m ahead, not from the
  future trajectory as for nuScenes); its fourth value, unknown, reads as straight (the model has three commands).
- `Sample.kinematics`: ego_dynamic_state's (vx, vy) and (ax, ay), already in the ego frame; the yaw rate from the
  CAN bus (can_bus[15]) when the frame has it, else the heading change from the previous frame (data up to t).
- `Targets.boxes`: anns at the current frame in its ego frame; navsim's classes map to the nuScenes detection
  classes as vehicle -> car, pedestrian, bicycle, traffic_cone, barrier; czone_sign and generic_object have no
  detection class and are dropped (`CLASS_MAP`); yaw wrapped to [-pi, pi); visibility and lidar counts 0
  (unknown); instance tokens are the track tokens (persistent across frames).
- `Targets.future_boxes` / future_token / future_ego_pose: the frame delta_keyframes later, in its own ego frame.
- `Targets.trajectory`: the next 8 frames' ego poses relative to the current one (navsim `get_future_trajectory`
  with 8 poses at 0.5 s; the current pose excluded).
- `Sample.bev` (`bev_source`, as NuScenesReader takes it): the raster of each frame from its map crop and its
  boxes with backward-difference velocities (the same track in the log's previous frame; the log's first frame
  keeps the annotated velocity), the perception noise seeded per frame token; a `TemporalBEVSource` stacks the
  window's history frames (t - 0.5 s and t - 1 s are frames 2 and 1 of the 4); a precomputed source is read by
  the scene token. The camera encoder (`SensorBEVSource`) is trained on the nuScenes rig and is refused. The
  ego-footprint history channels draw the nuScenes car's box (constants.py), not the Pacifica's.
- `Targets.vector_map`: with `maps_root` (nuPlan's maps, data/nuplan_map.py) the crop of the frame's map_location
  around the ego (map_radius_m), its traffic lights placed on their lane connectors with the frame's red / not-red
  states; without it empty.
"""

from __future__ import annotations

import hashlib
import re

import zlib
from pathlib import Path

import numpy as np

from ..constants import COMMANDS, DETECTION_CLASSES, KEYFRAME_DT_S, NAVSIM_CAMERA_CHANNELS, NAVSIM_FUTURE_STEPS
from ..errors import DatasetError
from ..frames import Pose, wrap_angle
from ..types import Boxes, CameraImage, EgoKinematics, Sample, Targets, Trajectory, VectorMap
from .bev import KeyedBEVSource, SensorBEVSource, TemporalBEVSource
from .scene.template import LIGHTING_KEY, WEATHER_KEY
from .navsim_logs import SceneFilter, load_log, scene_windows
from .nuplan_map import NuPlanMaps

__all__ = ["CLASS_MAP", "NAVSIM_COMMANDS", "NavsimReader"]

CLASS_MAP = {"vehicle": "car", "pedestrian": "pedestrian", "bicycle": "bicycle", "traffic_cone": "traffic_cone",
             "barrier": "barrier"}  # navsim's czone_sign, generic_object (and ego) have no detection class
NAVSIM_COMMANDS = ("left", "straight", "right", "unknown")  # the one-hot driving_command's order
_COMMAND_ID = {"left": COMMANDS.index("left"), "straight": COMMANDS.index("straight"),
               "right": COMMANDS.index("right"), "unknown": COMMANDS.index("straight")}


def _pose(translation, rotation) -> Pose:
    return Pose.from_record({"translation": np.asarray(translation, dtype=np.float64).reshape(-1)[:3],
                             "rotation": np.asarray(rotation, dtype=np.float64).reshape(-1)[:4]})


def ego_pose(frame: dict) -> Pose:
    """ego -> global of one frame (its rear axle), planar as navsim takes it: (x, y, heading) with the heading the
    yaw of the w, x, y, z quaternion (navsim's SE2 poses; z kept, pitch and roll dropped, so that a 2D point moved
    between frames never picks up z x pitch)."""
    full = _pose(frame["ego2global_translation"], frame["ego2global_rotation"])
    x, y, z = full.translation
    return Pose.from_xy_yaw(float(x), float(y), full.yaw, float(z))


class NavsimReader:
    """navsim's scenes of one split as `(Sample, Targets)` (module docstring).

    root: the OpenScene data root (navsim_logs/ and sensor_blobs/ beneath it). split: the folder name under both
    (mini, trainval, test, ...). scene_filter: navsim's selection (default: its `all_scenes`). images: read the
    camera images. delta_keyframes: Δt of the world model in frames (0.5 s each). maps_root: nuPlan's maps directory
    (`<maps_root>/nuplan-maps-v1.0.json`), or None for empty vector maps. map_radius_m: half-side of the crop.
    bev_source / seed: the BEV (module docstring) and the base seed of its per-frame rng.
    """

    def __init__(self, root: str | Path, split: str, scene_filter: SceneFilter | None = None, images: bool = True,
                 delta_keyframes: int = 1, maps_root: str | Path | None = None, map_radius_m: float = 75.0,
                 bev_source=None, seed: int = 0) -> None:
        self.dataroot, self.split, self.version = str(root), split, "navsim"
        self.scene_filter = scene_filter or SceneFilter()
        if not 1 <= delta_keyframes <= self.scene_filter.num_future_frames:
            raise ValueError(f"NavsimReader: delta_keyframes={delta_keyframes}, expected 1.."
                             f"{self.scene_filter.num_future_frames} (the scene's future frames)")
        self.images, self.delta_keyframes = bool(images), int(delta_keyframes)
        self.maps_root, self.map_radius_m = maps_root, float(map_radius_m)
        if isinstance(bev_source, SensorBEVSource):
            raise ValueError("NavsimReader: the camera BEV encoder is trained on the nuScenes rig's six cameras; "
                             "use the raster or a precomputed source")
        self.bev_source, self.seed = bev_source, int(seed)
        self._maps = None if maps_root is None else NuPlanMaps(maps_root)
        logs_dir = Path(root) / "navsim_logs" / split
        if not logs_dir.is_dir():
            raise DatasetError(f"{logs_dir}: no such directory (expected <root>/navsim_logs/<split>/*.pkl)")
        paths = sorted(logs_dir.glob("*.pkl"))
        if not paths:
            raise DatasetError(f"{logs_dir}: no NAVSIM log pickles (*.pkl)")
        self.sensor_root = Path(root) / "sensor_blobs" / split
        logs = {p.stem: load_log(p) for p in paths}
        self._previous = {fr["token"]: frames[i - 1] for frames in logs.values() for i, fr in enumerate(frames) if i}
        self.scenes = scene_windows(logs, self.scene_filter)
        self.sample_tokens = list(self.scenes)
        self._index = {t: i for i, t in enumerate(self.sample_tokens)}

    def __len__(self) -> int:
        return len(self.sample_tokens)

    @property
    def fingerprint(self) -> str:
        """SHA-256 of what this reader's scenes are, wherever the logs lie (as NuScenesReader's): per scene, every
        frame of its window with its token, timestamp, ego pose (mm / 1e-6) and annotation track tokens."""
        if getattr(self, "_fingerprint", None) is None:
            digest = hashlib.sha256(f"{self.version}|{self.split}|{self.delta_keyframes}".encode())
            for token, window in self.scenes.items():
                digest.update(f"scene {token}:".encode())
                for fr in window:
                    t = np.round(np.asarray(fr["ego2global_translation"], dtype=np.float64) * 1e3).astype(np.int64)
                    r = np.round(np.asarray(fr["ego2global_rotation"], dtype=np.float64) * 1e6).astype(np.int64)
                    tracks = ",".join(map(str, fr["anns"]["track_tokens"]))
                    digest.update(f"{fr['token']}|{int(fr['timestamp'])}|{t.tolist()}|{r.tolist()}|{tracks};".encode())
            self._fingerprint = digest.hexdigest()
        return self._fingerprint

    @property
    def dataset_id(self) -> dict:
        """What a training run records about its data (NuScenesReader.dataset_id): version, split, count, sha256."""
        return {"version": self.version, "split": self.split, "keyframes": len(self), "sha256": self.fingerprint}

    def index_of(self, token: str) -> int:
        try:
            return self._index[token]
        except KeyError:
            raise KeyError(f"scene token {token!r} is not in this reader (split {self.split!r})") from None

    def __getitem__(self, i: int) -> tuple[Sample, Targets]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"index {i} out of range for {len(self)} scenes")
        token = self.sample_tokens[i]
        window = self.scenes[token]
        h = self.scene_filter.num_history_frames
        cur = window[h - 1]
        pose = ego_pose(cur)
        vmap = self._vector_map(cur, pose)
        sample = Sample(token=token, scene_token=cur["scene_token"], timestamp_us=int(cur["timestamp"]),
                        cameras={ch: self._camera(cur, ch) for ch in NAVSIM_CAMERA_CHANNELS},
                        bev=self._bev(token, window, h - 1, vmap),
                        command=_command(cur), kinematics=_kinematics(window[h - 2] if h > 1 else None, cur),
                        ego_pose=pose)
        later = window[h - 1 + self.delta_keyframes]
        future = window[h:h + NAVSIM_FUTURE_STEPS]
        rel = [pose.inverse().compose(ego_pose(fr)) for fr in future]
        poses = np.array([[p.translation[0], p.translation[1], p.yaw] for p in rel], dtype=np.float64)
        valid = np.ones(len(poses), bool)
        if len(poses) < NAVSIM_FUTURE_STEPS:  # a filter with fewer future frames: the rest repeats the last pose
            pad = NAVSIM_FUTURE_STEPS - len(poses)
            poses = np.concatenate([poses, np.repeat(poses[-1:] if len(poses) else np.zeros((1, 3)), pad, 0)])
            valid = np.concatenate([valid, np.zeros(pad, bool)])
        targets = Targets(boxes=_boxes(cur, self._where(cur)), future_boxes=_boxes(later, self._where(later)),
                          future_token=str(later["token"]), future_ego_pose=ego_pose(later),
                          trajectory=Trajectory(poses, valid, KEYFRAME_DT_S),
                          scene_labels=_scene_labels(cur),
                          vector_map=vmap)
        return sample, targets

    has_visibility = False  # NAVSIM's annotations carry no visibility level (the planning metrics count every box)

    def future_frames(self, i: int, steps: int) -> list[tuple[Pose, Boxes]]:
        """(ego pose, boxes in its ego frame) of the `steps` frames after scene i's current one, from its window
        (the planning metrics' GT boxes at t + k); fewer when the window ends."""
        window = self.scenes[self.sample_tokens[i]]
        h = self.scene_filter.num_history_frames
        return [(ego_pose(fr), _boxes(fr, self._where(fr))) for fr in window[h:h + steps]]

    def future_bev(self, i: int) -> np.ndarray:
        """(C, H, W) BEV of scene i's frame delta_keyframes after its current one, in that frame's ego frame, from
        the window (history channels from the window's frames before it): the world model's target when that frame
        is not itself a scene of the reader (navsim's scenes are sparse, e.g. navtrain's; `encode_split`)."""
        if self.bev_source is None:
            raise ValueError("NavsimReader.future_bev needs a bev_source")
        window = self.scenes[self.sample_tokens[i]]
        j = self.scene_filter.num_history_frames - 1 + self.delta_keyframes
        frame = window[j]
        return self._bev(str(frame["token"]), window, j, self._vector_map(frame, ego_pose(frame)))

    def _bev(self, token: str, window: list[dict], j: int, vmap: VectorMap) -> np.ndarray | None:
        source = self.bev_source
        if source is None:
            return None
        if isinstance(source, KeyedBEVSource):
            return source.load(token)
        if isinstance(source, TemporalBEVSource):
            pose = ego_pose(window[j])
            past = [(self._render(source.base, window[j - o]), pose.inverse().compose(ego_pose(window[j - o])))
                    if j - o >= 0 else None for o in source.offsets_keyframes]  # frames of the window up to t only
            return source.stack(self._render(source.base, window[j], vmap), past)
        return self._render(source, window[j], vmap)

    def _render(self, source, frame: dict, vmap: VectorMap | None = None) -> np.ndarray:
        """(C, H, W) float32 render of one frame in its own ego frame (module docstring)."""
        if vmap is None:
            vmap = self._vector_map(frame, ego_pose(frame))
        rng = np.random.default_rng([self.seed, zlib.crc32(str(frame["token"]).encode("utf-8"))])
        perceived = _boxes(frame, self._where(frame), previous=self._previous.get(frame["token"]))
        return np.asarray(source.render(vmap, perceived, rng), dtype=np.float32)

    def _vector_map(self, frame: dict, pose: Pose) -> VectorMap:
        if self._maps is None:
            return VectorMap()
        return self._maps[str(frame["map_location"])].crop(pose, self.map_radius_m, frame["traffic_lights"])

    def _where(self, frame: dict) -> str:
        return f"{self.dataroot}: log {frame['log_name']}, frame {frame['token']}"

    def _camera(self, frame: dict, channel: str) -> CameraImage:
        cam = frame["cams"].get(channel)
        if cam is None:
            raise DatasetError(f"{self._where(frame)}: no camera {channel} (cams has {sorted(frame['cams'])})")
        sensor_to_ego = Pose(np.asarray(cam["sensor2lidar_rotation"], dtype=np.float64).reshape(3, 3),
                               np.asarray(cam["sensor2lidar_translation"], dtype=np.float64).reshape(3))
        image = self._image(frame, cam["data_path"]) if self.images else np.zeros((0, 0, 3), np.uint8)
        return CameraImage(channel, image, np.asarray(cam["cam_intrinsic"], dtype=np.float64).reshape(3, 3),
                           sensor_to_ego)

    def _image(self, frame: dict, data_path: str) -> np.ndarray:
        from PIL import Image, UnidentifiedImageError

        path = self.sensor_root / data_path
        try:
            with Image.open(path) as im:
                return np.asarray(im.convert("RGB"), dtype=np.uint8)
        except FileNotFoundError:
            raise DatasetError(f"{path}: missing camera image of frame {frame['token']} (log {frame['log_name']})") \
                from None
        except (UnidentifiedImageError, OSError) as e:
            raise DatasetError(f"{path}: unreadable camera image ({e})") from None


_LOG_HOUR = re.compile(r"^\d{4}\.\d{2}\.\d{2}\.(\d{2})\.")  # nuPlan log names: YYYY.MM.DD.HH.MM.SS_vehicle_...


def _scene_labels(frame: dict) -> dict:
    """Targets.scene_labels of a frame: location and log name, and the lighting / weather s_t reads.

    NAVSIM's logs have no scene description, so: lighting = "night" when the log name's hour (nuPlan's log names
    start with the local date and time) is before 07 or from 19 on, else "day" (also when the name has no time);
    weather = "clear" always (the logs say nothing about rain). Both are approximations, stated in the README.
    """
    m = _LOG_HOUR.match(str(frame["log_name"]))
    night = m is not None and not 7 <= int(m.group(1)) < 19
    return {"location": str(frame["map_location"]), "log_name": str(frame["log_name"]),
            LIGHTING_KEY: "night" if night else "day", WEATHER_KEY: "clear"}


def _command(frame: dict) -> int:
    one_hot = np.asarray(frame["driving_command"], dtype=np.float64).reshape(-1)[:4]
    return _COMMAND_ID[NAVSIM_COMMANDS[int(np.argmax(one_hot))]]


def _kinematics(previous: dict | None, frame: dict) -> EgoKinematics:
    state = np.asarray(frame["ego_dynamic_state"], dtype=np.float64).reshape(-1)
    can = np.asarray(frame.get("can_bus", []), dtype=np.float64).reshape(-1)
    if len(can) > 15 and np.isfinite(can[15]):
        yaw_rate = float(can[15])
    elif previous is not None:
        dt = (int(frame["timestamp"]) - int(previous["timestamp"])) * 1e-6
        yaw_rate = float(wrap_angle(ego_pose(frame).yaw - ego_pose(previous).yaw)) / dt if dt > 0 else 0.0
    else:
        yaw_rate = 0.0
    return EgoKinematics(state[:2].copy(), state[2:4].copy(), yaw_rate, "can_bus")


def _boxes(frame: dict, where: str, previous: dict | None = None) -> Boxes:
    """The frame's boxes in its ego frame; with `previous` (the log's frame before) each velocity is the backward
    difference of the same track's global position (a perception stack's estimate: nothing after the frame), the
    annotated one where the track is new."""
    anns = frame["anns"]
    names = [str(n) for n in anns["gt_names"]]
    keep = [i for i, n in enumerate(names) if n in CLASS_MAP]
    if not keep:
        return Boxes.empty()
    raw = np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7)[keep]
    vel = np.asarray(anns["gt_velocity_3d"], dtype=np.float64).reshape(-1, 3)[keep]
    if not np.all(np.isfinite(vel)):
        raise DatasetError(f"{where}: anns.gt_velocity_3d has NaN / inf values")
    tracks = [str(anns["track_tokens"][i]) for i in keep]
    n = len(keep)
    if previous is not None:
        vel = vel.copy()
        pose, before = ego_pose(frame), ego_pose(previous)
        dt = (int(frame["timestamp"]) - int(previous["timestamp"])) * 1e-6
        prev_tracks = [str(t) for t in previous["anns"]["track_tokens"]]
        prev_xyz = np.asarray(previous["anns"]["gt_boxes"], dtype=np.float64).reshape(-1, 7)[:, :3]
        now_global = pose.apply(raw[:, :3])
        for r, t in enumerate(tracks):
            if t in prev_tracks and dt > 0:
                moved = now_global[r] - before.apply(prev_xyz[prev_tracks.index(t)][None])[0]
                vel[r] = pose.rotation.T @ (moved / dt)
    return Boxes(center=raw[:, :3].copy(), size=raw[:, 3:6].copy(), yaw=np.asarray(wrap_angle(raw[:, 6]), np.float64),
                 velocity=vel[:, :2].copy(),
                 class_index=np.array([DETECTION_CLASSES.index(CLASS_MAP[names[i]]) for i in keep], dtype=np.int64),
                 visibility=np.zeros(n, np.int64), num_lidar_pts=np.zeros(n, np.int64), instance_tokens=tracks,
                 attributes=[""] * n)
