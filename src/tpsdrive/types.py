"""Core data types: model inputs (`Sample`) and ground truth (`Targets`) are different types.

A feature builder that receives a `Sample` cannot read labels by accident. Every array's
shape and frame is stated and checked in ``__post_init__``.

Sizes are (length, width, height) in metres throughout the package; the nuScenes
tables store (width, length, height) and only the reader / writer convert.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .constants import CAMERA_RIGS, COMMANDS, DETECTION_CLASSES
from .frames import Pose


def _check(name: str, arr: np.ndarray, shape: tuple, dtype_kind: str | None = None) -> None:
    """Check ``arr.shape`` against ``shape`` (None = any size) and its dtype kind ('f', 'i', 'b', 'u')."""
    if not isinstance(arr, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(arr).__name__}")
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
        raise ValueError(f"{name} has shape {arr.shape}, expected {shape}")
    if dtype_kind is not None and arr.dtype.kind not in dtype_kind:
        raise ValueError(f"{name} has dtype {arr.dtype}, expected kind {dtype_kind!r}")
    if arr.dtype.kind == "f" and not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf values")


@dataclass
class Boxes:
    """M oriented 3D boxes in one frame (stated by whoever builds them; usually the ego frame).

    center: (M, 3) box centre (x, y, z), metres.
    size: (M, 3) (length, width, height), metres.
    yaw: (M,) heading about +z, rad, 0 along +x.
    velocity: (M, 2) (vx, vy), m/s, same frame.
    class_index: (M,) int, index into DETECTION_CLASSES.
    visibility: (M,) int, nuScenes visibility level 1..4 (1 = 0–40 %); 0 when unknown.
    num_lidar_pts: (M,) int.
    instance_tokens / attributes: M strings each ('' = no attribute).
    """

    center: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    class_index: np.ndarray
    visibility: np.ndarray
    num_lidar_pts: np.ndarray
    instance_tokens: list[str] = field(default_factory=list)
    attributes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        m = len(self.yaw)
        _check("Boxes.center", self.center, (m, 3), "f")
        _check("Boxes.size", self.size, (m, 3), "f")
        _check("Boxes.yaw", self.yaw, (m,), "f")
        _check("Boxes.velocity", self.velocity, (m, 2), "f")
        _check("Boxes.class_index", self.class_index, (m,), "iu")
        _check("Boxes.visibility", self.visibility, (m,), "iu")
        _check("Boxes.num_lidar_pts", self.num_lidar_pts, (m,), "iu")
        if m and (self.class_index.min() < 0 or self.class_index.max() >= len(DETECTION_CLASSES)):
            raise ValueError(f"Boxes.class_index out of range [0, {len(DETECTION_CLASSES)}): {self.class_index}")
        if len(self.instance_tokens) != m or len(self.attributes) != m:
            raise ValueError(
                f"Boxes: {len(self.instance_tokens)} instance tokens / {len(self.attributes)} attributes for {m} boxes"
            )

    def __len__(self) -> int:
        return len(self.yaw)

    @staticmethod
    def empty() -> "Boxes":
        z = np.zeros
        return Boxes(z((0, 3)), z((0, 3)), z(0), z((0, 2)), z(0, int), z(0, int), z(0, int), [], [])

    @property
    def class_names(self) -> list[str]:
        return [DETECTION_CLASSES[i] for i in self.class_index]

    def select(self, mask: np.ndarray) -> "Boxes":
        idx = np.flatnonzero(mask)
        return Boxes(
            self.center[idx], self.size[idx], self.yaw[idx], self.velocity[idx], self.class_index[idx],
            self.visibility[idx], self.num_lidar_pts[idx],
            [self.instance_tokens[i] for i in idx], [self.attributes[i] for i in idx],
        )

    def transformed(self, pose: Pose) -> "Boxes":
        """The same boxes mapped by ``pose`` (child -> parent); velocities are rotated only."""
        vel3 = np.concatenate([self.velocity, np.zeros((len(self), 1))], axis=1) @ pose.rotation.T
        return Boxes(
            pose.apply(self.center), self.size.copy(), np.asarray(pose.apply_yaw(self.yaw), dtype=np.float64),
            vel3[:, :2], self.class_index.copy(), self.visibility.copy(), self.num_lidar_pts.copy(),
            list(self.instance_tokens), list(self.attributes),
        )


@dataclass
class Trajectory:
    """Future ego poses at fixed spacing ``dt`` after the current keyframe, in the current ego frame.

    poses: (T, 3) (x, y, heading) of the ego-pose origin; metres / rad.
    valid: (T,) bool — False where the scene ended before that step (pose then repeats the last valid one).
    """

    poses: np.ndarray
    valid: np.ndarray
    dt: float = 0.5

    def __post_init__(self) -> None:
        _check("Trajectory.poses", self.poses, (None, 3), "f")
        _check("Trajectory.valid", self.valid, (len(self.poses),), "b")

    @property
    def xy(self) -> np.ndarray:
        """(T, 2) waypoints."""
        return self.poses[:, :2]

    @property
    def all_valid(self) -> bool:
        return bool(self.valid.all())


@dataclass
class MapElement:
    """One vector-map element in some frame: a polygon (closed, not repeated) or a polyline.

    points: (N, 2) for polygons / polylines, (N, 3) (x, y, heading) for lane centre lines.
    """

    token: str
    points: np.ndarray


@dataclass
class VectorMap:
    """A crop of the vector map in the current ego frame (x forward, y left).

    Layers follow the nuScenes map expansion: polygons for drivable_area, ped_crossing,
    walkway, stop_line; polylines for road_divider, lane_divider; lanes as centre lines
    (N, 3) with heading. traffic_lights: (K, 3) (x, y, heading the light faces) and
    light_states: K strings in {'red', 'yellow', 'green', 'unknown'} (real nuScenes has
    no light states: always 'unknown'). There is no lane -> light association.
    """

    drivable_area: list[MapElement] = field(default_factory=list)
    lanes: list[MapElement] = field(default_factory=list)
    ped_crossing: list[MapElement] = field(default_factory=list)
    walkway: list[MapElement] = field(default_factory=list)
    stop_line: list[MapElement] = field(default_factory=list)
    road_divider: list[MapElement] = field(default_factory=list)
    lane_divider: list[MapElement] = field(default_factory=list)
    traffic_lights: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    light_states: list[str] = field(default_factory=list)

    POLYGON_LAYERS = ("drivable_area", "ped_crossing", "walkway", "stop_line")
    LINE_LAYERS = ("road_divider", "lane_divider")

    def __post_init__(self) -> None:
        _check("VectorMap.traffic_lights", self.traffic_lights, (None, 3), "f")
        if len(self.light_states) != len(self.traffic_lights):
            raise ValueError(f"VectorMap: {len(self.light_states)} light states for {len(self.traffic_lights)} lights")
        for lane in self.lanes:
            _check(f"VectorMap.lanes[{lane.token}]", lane.points, (None, 3), "f")

    def transformed(self, pose: Pose) -> "VectorMap":
        """Map every element by ``pose`` (child -> parent)."""

        def move(elements: list[MapElement]) -> list[MapElement]:
            return [MapElement(e.token, pose.apply(e.points)) for e in elements]

        lanes = []
        for lane in self.lanes:
            xy = pose.apply(lane.points[:, :2])
            lanes.append(MapElement(lane.token, np.column_stack([xy, pose.apply_yaw(lane.points[:, 2])])))
        lights = self.traffic_lights
        if len(lights):
            lights = np.column_stack([pose.apply(lights[:, :2]), pose.apply_yaw(lights[:, 2])])
        return VectorMap(
            drivable_area=move(self.drivable_area), lanes=lanes, ped_crossing=move(self.ped_crossing),
            walkway=move(self.walkway), stop_line=move(self.stop_line), road_divider=move(self.road_divider),
            lane_divider=move(self.lane_divider), traffic_lights=lights, light_states=list(self.light_states),
        )


@dataclass
class CameraImage:
    """One camera's image with its calibration.

    image: (H, W, 3) uint8 RGB.
    intrinsic: (3, 3) pinhole matrix.
    sensor_to_ego: camera -> ego frame of the keyframe (its LIDAR_TOP ego pose); camera frame:
        x right, y down, z forward. On real data the camera's ego pose differs from the lidar's
        (different capture times), so this is inv(ego_lidar) ∘ ego_cam ∘ calibrated_sensor; it
        equals the calibrated_sensor transform only when the two ego poses coincide.
    """

    channel: str
    image: np.ndarray
    intrinsic: np.ndarray
    sensor_to_ego: Pose

    def __post_init__(self) -> None:
        _check(f"CameraImage[{self.channel}].image", self.image, (None, None, 3), "u")
        _check(f"CameraImage[{self.channel}].intrinsic", self.intrinsic, (3, 3), "f")


@dataclass
class EgoKinematics:
    """Ego motion at the keyframe, in the current ego frame.

    velocity: (2,) m/s; acceleration: (2,) m/s²; yaw_rate: rad/s. source: 'can_bus' or 'ego_pose'.
    """

    velocity: np.ndarray
    acceleration: np.ndarray
    yaw_rate: float
    source: str

    def __post_init__(self) -> None:
        _check("EgoKinematics.velocity", self.velocity, (2,), "f")
        _check("EgoKinematics.acceleration", self.acceleration, (2,), "f")
        if not np.isfinite(self.yaw_rate):
            raise ValueError(f"EgoKinematics.yaw_rate={self.yaw_rate} is not finite")

    @property
    def speed(self) -> float:
        return float(np.linalg.norm(self.velocity))

    def vector(self) -> np.ndarray:
        """(5,) float32 (vx, vy, ax, ay, yaw rate): the planner's ego-status input (TPS-Drive*)."""
        return np.array([*self.velocity, *self.acceleration, self.yaw_rate], dtype=np.float32)


@dataclass
class Sample:
    """Model inputs at one keyframe.

    Two inputs are derived from ground truth ON PURPOSE (everything else is sensor data or
    ego state up to the keyframe):
    - command: derived from the FUTURE GT ego trajectory (lateral offset of the 3 s waypoint),
      as ST-P3 / UniAD / VAD do, standing in for a route planner's instruction.
    - bev: a privileged raster rendered from the GT map and GT boxes at t (optionally with
      simulated perception noise); box velocities in it are backward differences, so it holds
      nothing after t.

    cameras: channel -> CameraImage: one rig of CAMERA_RIGS, all its cameras in its order (nuScenes' six, or
        NAVSIM's eight).
    bev: (C, H, W) float32 BEV features, or None when no BEV source was attached.
    command: navigation command id, index into COMMANDS.
    kinematics: ego motion at t from the CAN bus or past ego poses (no data after t).
    ego_pose: ego -> global at this keyframe (for converting outputs to the global frame).
    timestamp_us: keyframe time, microseconds.
    """

    token: str
    scene_token: str
    timestamp_us: int
    cameras: dict[str, CameraImage]
    bev: np.ndarray | None
    command: int
    kinematics: EgoKinematics
    ego_pose: Pose

    def __post_init__(self) -> None:
        if tuple(self.cameras) not in CAMERA_RIGS.values():
            raise ValueError(f"Sample.cameras has channels {tuple(self.cameras)}, expected one rig of {CAMERA_RIGS}")
        if self.bev is not None:
            _check("Sample.bev", self.bev, (None, None, None), "f")
        if not 0 <= self.command < len(COMMANDS):
            raise ValueError(f"Sample.command={self.command}, expected an index into {COMMANDS}")

    @property
    def command_name(self) -> str:
        return COMMANDS[self.command]


@dataclass
class Targets:
    """Ground truth at one keyframe t.

    boxes: GT boxes at t in the ego frame at t.
    future_boxes: GT boxes at t+Δt in the ego frame AT t+Δt (what a perception stack then
        would output); None when the scene has no keyframe Δt later.
    future_token / future_ego_pose: the keyframe at t+Δt and its ego -> global pose.
    trajectory: the future ego path, 8 poses at 0.5 s in the ego frame at t (the nuScenes
        metrics use the first 6 positions).
    scene_labels: structured scene facts known from the data (e.g. 'lighting', 'weather').
    vector_map: map crop around the ego, ego frame at t; light states at t.
    """

    boxes: Boxes
    future_boxes: Boxes | None
    future_token: str | None
    future_ego_pose: Pose | None
    trajectory: Trajectory
    scene_labels: dict[str, str]
    vector_map: VectorMap
