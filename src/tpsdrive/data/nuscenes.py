"""The ONE nuScenes reader: real nuScenes and our synthetic world (nuScenes format) alike.

One concept over ~640 lines: `NuScenesReader` and the per-keyframe fields it assembles (the table checks are in
nuscenes_tables.py, the map in map_expansion.py).

Built on the devkit's ``NuScenes`` tables. ``reader[i]`` returns ``(Sample, Targets)`` for the
i-th keyframe; order = scene order (the ``scene`` table's order, filtered by the split), then
keyframes in time order.

Rules (each stated once, here):

- Reference frame of a keyframe: the ego pose of its LIDAR_TOP sample_data (what the devkit's
  evaluation uses). Everything returned is in that ego frame (x forward, y left) unless stated.
- Splits: None = all scenes. Otherwise a key of ``<dataroot>/<version>/splits.json`` wins over a
  devkit predefined split (``create_splits_scenes``) of the same name (synthetic scenes are named
  scene-NNNN like real ones); the devkit's split is used only when splits.json lacks the name.
- Keyframes of a scene: the ``sample`` chain from ``first_sample_token`` along ``next``. Every
  link must name a sample of the same scene, the chain must not repeat a token and must hold
  exactly ``nbr_samples`` keyframes, and timestamps must strictly increase along it.
- Cameras: intrinsics from calibrated_sensor; ``sensor_to_ego`` is the calibrated_sensor pose
  composed with the camera's own ego pose and expressed in the keyframe (LIDAR_TOP) ego frame,
  i.e. ``inv(ego_lidar) ∘ ego_cam ∘ calibrated_sensor`` (on real nuScenes the camera fires
  some tens of ms away from the lidar, so ego_cam != ego_lidar). When the camera and lidar ego
  poses coincide (synthetic data) this is exactly the calibrated_sensor pose.
- Kinematics (current ego frame), never using data after the keyframe: from the CAN bus when
  ``<dataroot>/can_bus/`` exists — the last 'pose' message with ``utime <= t`` (``vel[:2]``,
  ``accel[:2]``, ``rotation_rate[2]``), source 'can_bus'. The ego-pose rule is used instead when
  the scene has no CAN data (name not ``scene-NNNN``, devkit blacklist, no
  ``can_bus/<scene>_pose.json``) or there is no message in ``[t - CAN_MAX_GAP_S, t]``. A CAN file
  that exists but is corrupt (bad JSON, a message missing a field or holding NaN/inf) raises
  DatasetError. The devkit's CAN blacklist lists real nuScenes scene numbers; it is honoured only
  for the real versions (v1.0-mini/-trainval/-test), so synthetic scenes with those numbers keep
  their CAN data.
  Ego-pose rule (source 'ego_pose'), backward differences of the keyframe LIDAR_TOP ego poses
  p_k (3-vectors, global) at times t_k: v_k = (p_k - p_{k-1}) / (t_k - t_{k-1});
  a_k = (v_k - v_{k-1}) / ((t_k - t_{k-2}) / 2) (the spacing of the two velocity estimates, the
  keyframe interval when uniform); yaw rate = wrap(yaw_k - yaw_{k-1}) / (t_k - t_{k-1}). At k = 0
  velocity, acceleration and yaw rate are 0 (a forward difference would read the future); at
  k = 1 acceleration is 0. Global 3-vectors are rotated into the current ego frame with the full
  inverse rotation of the ego pose at k, then (x, y) is kept.
- Future trajectory: the next ``NAVSIM_FUTURE_STEPS`` (8) keyframes' ego poses (x, y, heading)
  in the current ego frame; past the scene end ``valid`` is False and the last valid pose
  repeats (the current pose (0, 0, 0) if there is none).
- Command (ST-P3 / UniAD / VAD rule): y of the 6th waypoint (3 s; the last valid one if the scene
  ends earlier) in the current ego frame: y >= COMMAND_LATERAL_THRESHOLD_M -> 'left',
  y <= -COMMAND_LATERAL_THRESHOLD_M -> 'right', else 'straight' (also when no waypoint is valid).
  It is derived from the future GT trajectory on purpose, as that literature does.
- GT boxes (``Targets.boxes`` / ``future_boxes``): every sample_annotation whose category has a
  detection name (``category_to_detection_name``; others are skipped; no lidar-point filtering
  here — the devkit eval filters). Size (w, l, h) -> (l, w, h). Built in the global frame and
  moved with ``Boxes.transformed(ego.inverse())``. Velocity: ``nusc.box_velocity`` (global,
  absolute, central difference prev <-> next annotation: the GT the devkit evaluates against),
  its (x, y) rotated into the ego frame; NaN (single-frame instance or too large time gap) -> 0.
  Visibility: the visibility record's level ('v0-40' .. 'v80-100') -> 1..4, 0 when unknown.
  Attribute: the first attribute's name, '' if none.
- Perception boxes (the copy handed to the BEV source only): the GT boxes at t except the
  velocity, which is a BACKWARD difference (p_t - p_prev) / (t - t_prev) from the instance's
  previous annotation, rotated into the ego frame at t; 0 when there is no previous annotation
  or the gap is not in (0, BEV_VELOCITY_MAX_GAP_S] (1.5 s). So the BEV input never encodes
  p_{t+1} (the central difference would: p_{t-1} + v·Δt = p_{t+1}).
- Map: ``<dataroot>/maps/expansion/<log location>.json`` via ``map_expansion`` (not NuScenesMap),
  cropped around the ego (square of half-side ``map_radius_m``, global frame), then moved into
  the ego frame. Missing file -> empty VectorMap and one warning per location.
- Traffic-light states: sidecar ``<dataroot>/<version>/traffic_light_states.json`` (format
  'tpsdrive.traffic_light_states/1'): state at t = the last change with t_us <= t, 'unknown'
  before the first change, for lights not listed, and when there is no sidecar (real nuScenes).
- Scene labels: 'lighting' = 'night' if the word 'night' is in the scene description else 'day';
  'weather' = 'rain' if a word starting with 'rain' is in it else 'clear'; 'location' = the log's.
- BEV: ``bev_source.render(vector_map_ego, perception_boxes_t, rng)`` with
  ``rng = np.random.default_rng([seed, zlib.crc32(sample_token)])``; None without a source. It is
  privileged (rendered from GT map and boxes at t), but sees nothing after t.
  A ``TemporalBEVSource`` (BEV history, ``bev.history``): its base source renders keyframe t as above
  and each past keyframe t - h (h in ``offsets_keyframes``) the same way from ITS vector map, ITS
  perception boxes (backward differences) and ITS rng, in ITS ego frame; ``stack`` warps those into
  the ego frame at t with ``inv(ego_t) ∘ ego_{t-h}`` (LIDAR_TOP ego poses). So the history of
  keyframe t is exactly the base BEV the reader returns for keyframe t - h, moved; no data after t.
  Past keyframes are of the same scene only: for k < h the offset is missing (``history.missing``).

Bad input raises ``DatasetError`` (a ValueError) with a one-line message naming the file (or
token) and what was expected. At construction every calibrated_sensor (translation, rotation;
camera_intrinsic (3, 3) for camera sensors), ego_pose (translation, rotation) and
sample_annotation (translation, size, rotation) record is checked by ``check_finite``: field present,
numeric of the right shape, finite, quaternions of non-zero norm; the message names the table
file, the record token, the field and the bad value.
"""

from __future__ import annotations

import bisect
import collections
import hashlib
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
    LIGHT_STATES_FILE,
    LIGHT_STATES_FORMAT,
    NUSCENES_TABLES,
    NAVSIM_FUTURE_STEPS,
    NUSCENES_FUTURE_STEPS,
    VISIBILITY_LEVELS,
)
from ..errors import DatasetError
from ..frames import Pose, global_to_ego, quaternion_yaw, wrap_angle
from ..types import Boxes, CameraImage, EgoKinematics, Sample, Targets, Trajectory, VectorMap
from .bev import KeyedBEVSource, SensorBEVSource, TemporalBEVSource
from .map_expansion import ExpansionMap, MapFormatError, load_expansion_map
from .nuscenes_tables import (
    check_finite,
    check_finite_table,
    check_tables,
    make_nuscenes,
    one_line,
    read_table,
    record_field,
    short_repr,
)

TABLE_NAMES = NUSCENES_TABLES
REAL_VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
CAN_MAX_GAP_S = 0.5
BEV_VELOCITY_MAX_GAP_S = 1.5  # the devkit's box_velocity max_time_diff
_VIS_LEVEL_TO_INT = {level: int(tok) for tok, (level, _, _) in VISIBILITY_LEVELS.items()}
_SCENE_NAME = re.compile(r"scene-\d{4}")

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
    split: None (all scenes), a key of ``<dataroot>/<version>/splits.json``, or else a devkit
        split name (``create_splits_scenes``); splits.json wins when both have the name.
    bev_source: object with ``render(vector_map_ego, boxes_t, rng) -> (C, H, W)``, or None. It
        receives the perception copy of the boxes (backward-difference velocities). A
        `TemporalBEVSource` adds the aligned past keyframes' channels (module docstring, "BEV"); a
        `KeyedBEVSource` (precomputed maps) is asked by sample token instead, a `SensorBEVSource` (the camera
        encoder) is handed the keyframe's and the previous keyframe's cameras.
    delta_keyframes: Δt of the world model, in keyframes.
    map_radius_m: half-side of the map crop square (m).
    seed: base seed of the per-sample BEV rng.
    require_maps: every scene's ``maps/expansion/<location>.json`` must exist (checked when the reader is made:
        a BEV without map layers would otherwise train silently); False = the data has no maps (empty vector
        maps, one warning per location).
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
        require_maps: bool = True,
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
        self.require_maps = bool(require_maps)

        tables = check_tables(self.dataroot, version)
        self.nusc = make_nuscenes(self.dataroot, version, tables)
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
        self._can_dir = os.path.join(self.dataroot, "can_bus")
        self._has_can = os.path.isdir(self._can_dir)
        self._can_blacklist: frozenset[int] = frozenset()
        if self._has_can and version in REAL_VERSIONS:  # the blacklist names real nuScenes scenes only
            from nuscenes.can_bus.can_bus_api import NuScenesCanBus

            self._can_blacklist = frozenset(NuScenesCanBus(dataroot=self.dataroot).can_blacklist)
        self._can_cache: dict[str, dict | None] = {}
        self._maps: dict[str, ExpansionMap | None] = {}
        if self.require_maps:
            for scene in self._scenes:
                path = self._map_path(scene.location)
                if not os.path.isfile(path):
                    raise DatasetError(f"{path}: map-expansion file not found (location {scene.location!r} of scene "
                                       f"{scene.name}); the BEV's map layers and the vector map are read from it: put "
                                       "the nuScenes map expansion there, or set data.require_maps=false if this data "
                                       "has no maps")
        self._bev_cache: collections.OrderedDict = collections.OrderedDict()  # (source id, token) -> base render

    def _table_path(self, name: str) -> str:
        return os.path.join(self.dataroot, self.version, f"{name}.json")

    def _linked(self, table: str, record: dict, field: str, target: str) -> dict:
        """The ``target`` record that ``record[field]`` names; DatasetError (file, token, field, value) if none."""
        tok = record_field(self._table_path(table), record, field)
        try:
            return self.nusc.get(target, tok)
        except (KeyError, TypeError):
            raise DatasetError(
                f"{self._table_path(table)}: record {record.get('token')!r}: field {field!r} = {short_repr(tok)} is not a token of {target}.json"
            ) from None

    # --- construction ---
    def _split_scene_names(self, split: str | None) -> set[str] | None:
        if split is None:
            return None
        path = os.path.join(self.dataroot, self.version, "splits.json")
        splits = None
        if os.path.isfile(path):
            splits = read_table(path, dict, "a JSON object {split name: [scene names]}")
        if splits is not None and split in splits:
            names = splits[split]
            if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
                raise DatasetError(f"{path}: expected a list of scene names under {split!r}, got {short_repr(names)}")
            known = {s["name"] for s in self.nusc.scene}
            missing = [n for n in names if n not in known]
            if missing:
                raise DatasetError(f"{path}: split {split!r} names scenes not in the scene table: {missing[:5]}")
            return set(names)
        from nuscenes.utils.splits import create_splits_scenes

        predefined = create_splits_scenes(verbose=False)
        if split in predefined:
            return set(predefined[split])
        if splits is None:
            raise DatasetError(f"{path}: not found; split {split!r} is not a devkit split, so a custom splits.json is expected")
        raise DatasetError(f"{path}: expected a list of scene names under {split!r} (splits found: {sorted(splits)})")

    def _build_scene(self, rec: dict) -> _Scene:
        nusc = self.nusc
        scene_path, sample_path = self._table_path("scene"), self._table_path("sample")
        log = self._linked("scene", rec, "log_token", "log")
        limit = record_field(scene_path, rec, "nbr_samples")
        if not isinstance(limit, int) or isinstance(limit, bool) or limit < 1:
            raise DatasetError(f"{scene_path}: record {rec['token']!r}: field 'nbr_samples' = {short_repr(limit)}, expected an int >= 1")
        tokens: list[str] = []
        times: list[int] = []
        cur = self._linked("scene", rec, "first_sample_token", "sample")
        while True:
            tok = cur["token"]
            if tok in tokens:  # only reachable through a 'next' link: tokens is non-empty
                raise DatasetError(f"{sample_path}: record {tokens[-1]!r}: field 'next' = {tok!r} repeats a keyframe of scene {rec['name']} (cycle in the sample chain)")
            if len(tokens) == limit:
                raise DatasetError(
                    f"{scene_path}: record {rec['token']!r}: field 'nbr_samples' = {limit}, but the sample chain from "
                    f"first_sample_token continues past it (record {tokens[-1]!r} has 'next' = {tok!r})"
                )
            if record_field(sample_path, cur, "scene_token") != rec["token"]:
                raise DatasetError(f"{sample_path}: record {tok!r}: field 'scene_token' = {short_repr(cur['scene_token'])}, expected {rec['token']!r} (reached along the sample chain of scene {rec['name']})")
            check_finite(sample_path, cur, ("timestamp",))
            ts = int(cur["timestamp"])
            if times and ts <= times[-1]:
                raise DatasetError(f"{sample_path}: record {tok!r}: field 'timestamp' = {ts}, expected > {times[-1]} (timestamp of the previous keyframe {tokens[-1]!r})")
            tokens.append(tok)
            times.append(ts)
            if record_field(sample_path, cur, "next") == "":
                break
            cur = self._linked("sample", cur, "next", "sample")
        if len(tokens) != limit:
            raise DatasetError(f"{scene_path}: record {rec['token']!r}: field 'nbr_samples' = {limit}, but the sample chain from first_sample_token holds {len(tokens)} keyframes")
        poses = []
        for t in tokens:
            sample = nusc.get("sample", t)
            if LIDAR_CHANNEL not in sample["data"]:
                raise DatasetError(f"{self._table_path('sample_data')}: sample {t} has no {LIDAR_CHANNEL} keyframe sample_data (needed for its ego pose)")
            poses.append(self._ego_pose_of(sample["data"][LIDAR_CHANNEL]))
        return _Scene(rec["token"], rec["name"], log["location"], rec.get("description", ""), tokens, np.array(times, dtype=np.int64), poses)

    def _ego_pose_of(self, sample_data_token: str) -> Pose:
        """ego -> global pose of a sample_data (its ego_pose record was checked in ``check_tables``)."""
        sd = self.nusc.get("sample_data", sample_data_token)
        return Pose.from_record(self._linked("sample_data", sd, "ego_pose_token", "ego_pose"))

    def _load_light_states(self) -> dict:
        path = os.path.join(self.dataroot, self.version, LIGHT_STATES_FILE)
        if not os.path.isfile(path):
            return {}
        data = read_table(path, dict, f"a JSON object of format {LIGHT_STATES_FORMAT!r}")
        if data.get("format") != LIGHT_STATES_FORMAT or not isinstance(data.get("scenes"), dict):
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

    # --- identity ---
    @property
    def fingerprint(self) -> str:
        """SHA-256 of what this reader's keyframes are, independent of where the dataset lies: per keyframe of the
        split (reader order) its token, timestamp, LIDAR_TOP ego pose (mm / 1e-6) and annotation tokens. Two
        worlds generated with other seeds share token names but not poses, so they differ; a moved or copied
        dataset keeps it. Training runs record it so that resuming on other data is refused (`training.loop`)."""
        if getattr(self, "_fingerprint", None) is None:
            digest = hashlib.sha256(f"{self.version}|{self.split}".encode())
            for scene in self._scenes:
                for tok, ts, pose in zip(scene.sample_tokens, scene.timestamps, scene.ego_poses):
                    t = np.round(np.asarray(pose.translation, dtype=np.float64) * 1e3).astype(np.int64)
                    r = np.round(np.asarray(pose.rotation, dtype=np.float64) * 1e6).astype(np.int64)
                    anns = ",".join(sorted(self.nusc.get("sample", tok)["anns"]))
                    digest.update(f"{tok}|{int(ts)}|{t.tolist()}|{r.tolist()}|{anns};".encode())
            self._fingerprint = digest.hexdigest()
        return self._fingerprint

    @property
    def dataset_id(self) -> dict:
        """What a training run records about its data: {"version", "split", "keyframes", "sha256"} (`fingerprint`),
        and "bev_source" where the BEV source says what its maps are (a learned encoder's weights hash, a precomputed
        export's source), so a run is not resumed on the features of a retrained encoder or another export."""
        out = {"version": self.version, "split": self.split, "keyframes": len(self), "sha256": self.fingerprint}
        identity = getattr(self.bev_source, "identity", None)
        if identity:
            out["bev_source"] = identity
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
        source = self.bev_source
        if isinstance(source, KeyedBEVSource):
            bev = source.load(token)
        elif isinstance(source, SensorBEVSource):
            bev = self._sensor_bev(source, scene, k, cameras)
        elif isinstance(source, TemporalBEVSource):
            current = self._cached_base_render(source, scene, k, vmap)
            past = [(self._cached_base_render(source, scene, k - h), ego.inverse().compose(scene.ego_poses[k - h]))
                    if k - h >= 0 else None for h in source.offsets_keyframes]  # keyframes before t only
            bev = source.stack(current, past)
        elif source is not None:
            bev = self._render_keyframe(source, scene, k, vmap)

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
    def _sensor_bev(self, source: SensorBEVSource, scene: _Scene, k: int, cameras: dict) -> np.ndarray:
        """``source.from_cameras`` of keyframe k with keyframe k - 1's cameras (in its ego frame) for temporal fusion."""
        if k == 0:
            return source.from_cameras(scene.sample_tokens[k], cameras)
        prev_token, prev_pose = scene.sample_tokens[k - 1], scene.ego_poses[k - 1]

        def previous_cameras() -> dict:
            sample = self.nusc.get("sample", prev_token)
            return {ch: self._camera(sample, ch, prev_pose) for ch in CAMERA_CHANNELS}

        return source.from_cameras(scene.sample_tokens[k], cameras, prev_token, previous_cameras,
                                   scene.ego_poses[k].inverse().compose(prev_pose))

    def _cached_base_render(self, source: TemporalBEVSource, scene: _Scene, k: int,
                            vmap: VectorMap | None = None) -> np.ndarray:
        """``_render_keyframe(source.base, ...)``, remembered for the last max(offsets) + 1 keyframes rendered.

        A keyframe's base render depends on its own token, inputs and seed only, so reading keyframes in
        order renders each once (not 1 + len(offsets) times). First in, first out (an LRU would evict the
        current keyframe, looked up before its past ones). Returned arrays are read-only; `stack` copies.
        """
        key = (id(source.base), scene.sample_tokens[k])
        cache = self._bev_cache
        if key in cache:
            return cache[key]
        bev = self._render_keyframe(source.base, scene, k, vmap)
        bev.setflags(write=False)
        cache[key] = bev
        while len(cache) > max(source.offsets_keyframes) + 1:
            cache.popitem(last=False)
        return bev

    def _render_keyframe(self, source, scene: _Scene, k: int, vmap: VectorMap | None = None) -> np.ndarray:
        """(C, H, W) float32 ``source.render`` of keyframe k in ITS ego frame (module docstring, "BEV").

        vmap: keyframe k's ego-frame vector map when already cropped (else cropped here).
        """
        token, ego = scene.sample_tokens[k], scene.ego_poses[k]
        sample = self.nusc.get("sample", token)
        if vmap is None:
            vmap = self._vector_map(scene, int(sample["timestamp"]), ego)
        rng = np.random.default_rng([self.seed, zlib.crc32(token.encode("utf-8"))])
        perceived = self._boxes(sample, ego, backward_velocity=True)
        return np.asarray(source.render(vmap, perceived, rng), dtype=np.float32)

    def _camera(self, sample: dict, channel: str, ego: Pose) -> CameraImage:
        sd_token = sample["data"].get(channel)
        if sd_token is None:
            raise DatasetError(f"{self._table_path('sample_data')}: sample {sample['token']} has no {channel} keyframe sample_data")
        sd = self.nusc.get("sample_data", sd_token)
        cs = self._linked("sample_data", sd, "calibrated_sensor_token", "calibrated_sensor")
        intrinsic = np.asarray(cs["camera_intrinsic"], dtype=np.float64)  # checked in check_tables (camera sensors)
        if intrinsic.shape != (3, 3):
            raise DatasetError(f"{self._table_path('calibrated_sensor')}: record {cs['token']!r} ({channel}): field 'camera_intrinsic' = {short_repr(cs['camera_intrinsic'])}, expected (3, 3) (is its sensor a camera?)")
        cam_ego = self._ego_pose_of(sd_token)
        sensor_to_ego = ego.inverse().compose(cam_ego).compose(Pose.from_record(cs))
        path = os.path.join(self.dataroot, sd["filename"])
        if not os.path.isfile(path):
            raise DatasetError(f"{path}: image file missing ({channel} of sample {sample['token']}; expected an image file)")
        try:
            with Image.open(path) as im:
                image = np.array(im.convert("RGB"), dtype=np.uint8)
        except OSError as e:
            raise DatasetError(one_line(f"{path}: cannot read image ({e}); expected an RGB image file")) from None
        return CameraImage(channel, image, intrinsic, sensor_to_ego)

    def _boxes(self, sample: dict, ego: Pose, backward_velocity: bool = False) -> Boxes:
        """Detection-class annotations of ``sample`` in the ego frame of ``ego``.

        Velocity: ``nusc.box_velocity`` (GT), or with ``backward_velocity`` the perception rule
        (backward difference from the previous annotation; module docstring).
        """
        from nuscenes.eval.detection.utils import category_to_detection_name

        nusc = self.nusc
        rows = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name is None:
                continue
            if backward_velocity:
                vel = self._backward_velocity(ann)
            else:
                if ann.get("next"):  # the devkit follows it; a broken link would be a bare KeyError
                    self._linked("sample_annotation", ann, "next", "sample_annotation")
                vel = np.nan_to_num(np.asarray(nusc.box_velocity(ann_token), dtype=np.float64), nan=0.0)  # (3,) global
            w, l, h = (float(v) for v in ann["size"])
            attrs = ann.get("attribute_tokens") or []
            rows.append((
                ann["translation"], (l, w, h), quaternion_yaw(ann["rotation"]), vel[:2], DETECTION_CLASSES.index(name),
                self._vis_level.get(ann.get("visibility_token", ""), 0), int(ann.get("num_lidar_pts", 0)),
                ann["instance_token"], nusc.get("attribute", attrs[0])["name"] if attrs else "",
            ))
        if not rows:
            return Boxes.empty()
        global_boxes = Boxes(
            center=np.array([r[0] for r in rows], dtype=np.float64), size=np.array([r[1] for r in rows], dtype=np.float64),
            yaw=np.array([r[2] for r in rows], dtype=np.float64), velocity=np.array([r[3] for r in rows], dtype=np.float64),
            class_index=np.array([r[4] for r in rows], dtype=np.int64), visibility=np.array([r[5] for r in rows], dtype=np.int64),
            num_lidar_pts=np.array([r[6] for r in rows], dtype=np.int64),
            instance_tokens=[r[7] for r in rows], attributes=[r[8] for r in rows],
        )
        return global_boxes.transformed(ego.inverse())

    def _backward_velocity(self, ann: dict) -> np.ndarray:
        """(3,) global velocity (p_t - p_prev) / (t - t_prev) from the previous annotation; 0 if none or gap out of (0, 1.5 s]."""
        if not record_field(self._table_path("sample_annotation"), ann, "prev"):
            return np.zeros(3)
        prev = self._linked("sample_annotation", ann, "prev", "sample_annotation")
        t = self._linked("sample_annotation", ann, "sample_token", "sample")["timestamp"]
        t_prev = self._linked("sample_annotation", prev, "sample_token", "sample")["timestamp"]
        dt = (int(t) - int(t_prev)) * 1e-6
        if not 0.0 < dt <= BEV_VELOCITY_MAX_GAP_S:
            return np.zeros(3)
        return (np.asarray(ann["translation"], dtype=np.float64) - np.asarray(prev["translation"], dtype=np.float64)) / dt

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
        """The scene's CAN 'pose' messages sorted by utime, or None when the scene has no CAN data (module docstring)."""
        if scene_name in self._can_cache:
            return self._can_cache[scene_name]
        msgs = None
        path = os.path.join(self._can_dir, f"{scene_name}_pose.json")
        if _SCENE_NAME.fullmatch(scene_name) and int(scene_name[-4:]) not in self._can_blacklist and os.path.isfile(path):
            raw = read_table(path, list, "a JSON list of CAN 'pose' messages")
            fields = ("utime", "vel", "accel", "rotation_rate")
            check_finite_table(path, raw, fields, labels=lambda i, m: f"message {i}" + (f" (utime {m['utime']})" if isinstance(m, dict) and "utime" in m else ""))
            raw = sorted(raw, key=lambda m: m["utime"])
            msgs = {"utime": np.array([int(m["utime"]) for m in raw], dtype=np.int64)}
            msgs.update({name: np.array([m[name] for m in raw], dtype=np.float64).reshape(-1, 3) for name in fields[1:]})
        self._can_cache[scene_name] = msgs
        return msgs

    def _can_at(self, scene: _Scene, k: int) -> EgoKinematics | None:
        if not self._has_can:
            return None
        msgs = self._can_pose_messages(scene.name)
        if msgs is None:
            return None
        t = int(scene.timestamps[k])
        j = int(np.searchsorted(msgs["utime"], t, side="right")) - 1  # last message with utime <= t
        if j < 0 or t - int(msgs["utime"][j]) > CAN_MAX_GAP_S * 1e6:
            return None
        vel, acc, rr = msgs["vel"][j], msgs["accel"][j], msgs["rotation_rate"][j]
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

    def _map_path(self, location: str) -> str:
        return os.path.join(self.dataroot, "maps", "expansion", f"{location}.json")

    def _map(self, location: str) -> ExpansionMap | None:
        if location not in self._maps:
            path = self._map_path(location)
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
    """Kinematics at keyframe k from keyframe ego poses 0..k only (backward differences; rule in the module docstring).

    ego_poses: K poses ego -> global; timestamps_us: (K,). Returns vectors in the ego frame at k.
    Poses after k are never read.
    """
    if k == 0:
        return EgoKinematics(np.zeros(2), np.zeros(2), 0.0, "ego_pose")
    t = np.asarray(timestamps_us, dtype=np.float64) * 1e-6

    def velocity(j: int) -> np.ndarray:  # (3,) global, backward difference ending at keyframe j
        return (ego_poses[j].translation - ego_poses[j - 1].translation) / (t[j] - t[j - 1])

    vel = velocity(k)
    acc = (vel - velocity(k - 1)) / ((t[k] - t[k - 2]) / 2.0) if k >= 2 else np.zeros(3)
    yaw_rate = float(wrap_angle(ego_poses[k].yaw - ego_poses[k - 1].yaw)) / (t[k] - t[k - 1])
    to_ego = ego_poses[k].rotation.T  # full inverse rotation (global -> ego at k)
    return EgoKinematics((to_ego @ vel)[:2], (to_ego @ acc)[:2], yaw_rate, "ego_pose")


_NIGHT = re.compile(r"\bnight\b", re.IGNORECASE)
_RAIN = re.compile(r"\brain\w*", re.IGNORECASE)


def scene_labels(description: str, location: str) -> dict[str, str]:
    """'lighting' ('day'|'night'), 'weather' ('clear'|'rain') from a scene description, plus 'location'."""
    return {
        "lighting": "night" if _NIGHT.search(description or "") else "day",
        "weather": "rain" if _RAIN.search(description or "") else "clear",
        "location": location,
    }
