"""Sensor capture of one keyframe of a simulated scene: six camera images, a LIDAR_TOP sweep,
per-box lidar point counts and visibility, and the ground-truth boxes in the ego frame.

The boxes here are the generator's own ground truth, taken from the simulator's state: the
writer stores them in the tables, and the tests compare what the reader returns with them.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ...constants import DETECTION_CLASSES, STEPS_PER_KEYFRAME
from ...frames import Pose
from ...types import Boxes
from .raycast import BoxArrays, box_visibility, simulate_lidar, visibility_levels
from .render import (CROSSWALK, LANE_MARKING, PARKING, ROAD, SIDEWALK, STOP_LINE, Conditions, GroundRaster,
                     rasterize_ground, render_camera)
from .scenario import Scenario
from .sensors import CameraRigConfig, CameraSpec, LidarConfig, camera_rig, lidar_mount


@dataclass(frozen=True)
class CaptureConfig:
    """What is recorded at each keyframe."""

    cameras: CameraRigConfig = field(default_factory=CameraRigConfig)
    lidar: LidarConfig = field(default_factory=lambda: LidarConfig(num_azimuth=512))
    annotation_range_m: float = 80.0  # objects within this distance of the ego are annotated
    ground_resolution_m: float = 0.1

    def __post_init__(self) -> None:
        if not 10.0 <= self.annotation_range_m <= 200.0:
            raise ValueError(f"{self.annotation_range_m=} outside [10, 200] m")


@dataclass
class KeyframeCapture:
    """Everything recorded at one keyframe.

    ego_pose: ego -> global. boxes: GT in the ego frame at this keyframe (from the simulator);
    agent_ids: (M,) simulator ids of those boxes; images / masks: per camera channel;
    lidar_points: (N, 5) in the LIDAR_TOP frame.
    """

    step: int
    ego_pose: Pose
    boxes: Boxes
    agent_ids: np.ndarray
    images: dict[str, np.ndarray]
    instance_masks: dict[str, np.ndarray]
    lidar_points: np.ndarray


def ground_raster(scenario: Scenario, resolution: float) -> GroundRaster:
    """The semantic ground of a scene, drawn from its road map (later layers paint over earlier)."""
    road = scenario.road
    layers = [(SIDEWALK, w) for w in road.walkways]
    layers.append((ROAD, road.drivable))
    layers += [(PARKING, sh.polygon) for sh in road.shoulders if sh.use == "parking"]
    layers += [(CROSSWALK, cw.polygon) for cw in road.crosswalks]
    layers += [(LANE_MARKING, line, 0.15) for line in road.lane_dividers]
    layers += [(LANE_MARKING, line, 0.35) for line in road.road_dividers]
    layers += [(STOP_LINE, sl.polygon) for sl in road.stop_lines]
    return rasterize_ground(layers, road.bounds, resolution)


def global_boxes(scenario: Scenario, step: int, ids: np.ndarray) -> BoxArrays:
    """Boxes of the given agents at a step, global frame (ego excluded by the caller)."""
    h = scenario.history
    sizes = np.array([scenario.agents[i].size for i in ids], dtype=np.float64).reshape(-1, 3)
    centre = np.stack([h.x[step, ids], h.y[step, ids], sizes[:, 2] / 2], axis=1)
    cls = np.array([DETECTION_CLASSES.index(scenario.agents[i].cls) for i in ids], dtype=np.int64)
    return BoxArrays(centre, sizes, h.yaw[step, ids], cls)


def ego_pose_at(scenario: Scenario, step: int) -> Pose:
    h = scenario.history
    return Pose.from_xy_yaw(float(h.x[step, 0]), float(h.y[step, 0]), float(h.yaw[step, 0]))


def annotated_agents(scenario: Scenario, step: int, range_m: float) -> np.ndarray:
    """Ids of the agents present within range of the ego at a step (the ego itself excluded)."""
    h = scenario.history
    d = np.hypot(h.x[step] - h.x[step, 0], h.y[step] - h.y[step, 0])
    ok = h.present[step] & (d <= range_m)
    ok[0] = False
    return np.flatnonzero(ok)


def capture_keyframe(scenario: Scenario, keyframe: int, cfg: CaptureConfig, ground: GroundRaster,
                     rig: list[CameraSpec] | None = None) -> KeyframeCapture:
    """Render and measure one keyframe (deterministic: sensor noise from default_rng([*seeds, attempt, keyframe]))."""
    step = keyframe * STEPS_PER_KEYFRAME
    rig = rig or camera_rig(cfg.cameras)
    ego_pose = ego_pose_at(scenario, step)
    ids = annotated_agents(scenario, step, cfg.annotation_range_m)
    gboxes = global_boxes(scenario, step, ids)
    rng = np.random.default_rng([*scenario.seeds, scenario.attempt, keyframe])
    conditions = Conditions(lighting=scenario.lighting, weather=scenario.weather)
    images, masks = {}, {}
    for spec in rig:
        images[spec.channel], masks[spec.channel] = render_camera(spec, ego_pose, ground, gboxes, conditions, rng)
    lidar_to_global = ego_pose.compose(lidar_mount(cfg.lidar))
    points, hits = simulate_lidar(lidar_to_global, gboxes, cfg.lidar, ground=ground, rng=rng)
    visibility = visibility_levels(box_visibility(rig, ego_pose, gboxes)) if len(ids) else np.zeros(0, int)

    h = scenario.history
    to_ego = ego_pose.inverse()
    speed = h.speed[step, ids]
    vel_global = np.stack([speed * np.cos(h.yaw[step, ids]), speed * np.sin(h.yaw[step, ids])], axis=1)
    boxes_global = Boxes(
        center=gboxes.center, size=gboxes.size, yaw=gboxes.yaw, velocity=vel_global.reshape(-1, 2),
        class_index=gboxes.class_index, visibility=np.asarray(visibility, dtype=np.int64),
        num_lidar_pts=np.asarray(hits, dtype=np.int64),
        instance_tokens=[f"{scenario.name}/agent/{i}" for i in ids], attributes=[str(h.attribute[step, i]) for i in ids],
    )
    return KeyframeCapture(step, ego_pose, boxes_global.transformed(to_ego), ids, images, masks, points)

