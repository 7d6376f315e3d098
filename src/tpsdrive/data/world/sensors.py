"""The synthetic world's sensor rig: six pinhole cameras and one LIDAR_TOP, nuScenes-like.

Frames (see ``tpsdrive.frames``):
- ego: x forward, y left, z up, origin at the ego-pose origin (rear axle, on the ground).
- camera: x right, y down, z forward (optical axis), the nuScenes convention.
  ``CameraSpec.sensor_to_ego`` maps camera-frame points to the ego frame, so its rotation's
  columns are the camera axes written in the ego frame.
- lidar: x forward, y left, z up (our LIDAR_TOP is mounted with yaw 0; real nuScenes'
  is rotated by -90 deg, which nothing here depends on).

Image coordinates: u right, v down, continuous; pixel (row i, col j) covers
u in [j, j + 1), v in [i, i + 1), so its centre is (j + 0.5, i + 0.5) and the principal
point (W / 2, H / 2) is the image centre. A point projected to (u, v) lands in pixel
(floor(v), floor(u)), exactly as the devkit's ``view_points`` would place it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from tpsdrive.constants import CAMERA_CHANNELS
from tpsdrive.frames import Pose

# Camera mounts in the ego frame: channel -> (x, y, z) metres, yaw deg (0 = looking along +x, CCW).
# Close to nuScenes' calibrated_sensor records (rounded).
CAMERA_MOUNTS: dict[str, tuple[tuple[float, float, float], float]] = {
    "CAM_FRONT": ((1.70, 0.00, 1.51), 0.0),
    "CAM_FRONT_RIGHT": ((1.55, -0.49, 1.50), -55.0),
    "CAM_BACK_RIGHT": ((1.05, -0.48, 1.56), -110.0),
    "CAM_BACK": ((0.03, 0.00, 1.58), 180.0),
    "CAM_BACK_LEFT": ((1.05, 0.48, 1.56), 110.0),
    "CAM_FRONT_LEFT": ((1.52, 0.49, 1.51), 55.0),
}
assert tuple(CAMERA_MOUNTS) == CAMERA_CHANNELS


@dataclass
class CameraRigConfig:
    """The six-camera rig.

    image_width / image_height: image size in pixels (nuScenes is 1600 x 900; we render
        small images, same 16:9 aspect by default).
    horizontal_fov_deg: horizontal field of view of every camera except CAM_BACK, degrees.
    back_horizontal_fov_deg: horizontal field of view of CAM_BACK (nuScenes' is wider), degrees.
    Pixels are square (fy = fx), the principal point is the image centre.
    """

    image_width: int = 256
    image_height: int = 144
    horizontal_fov_deg: float = 70.0
    back_horizontal_fov_deg: float = 110.0

    def __post_init__(self) -> None:
        if self.image_width < 8:
            raise ValueError(f"{self.image_width=} must be >= 8 pixels")
        if self.image_height < 8:
            raise ValueError(f"{self.image_height=} must be >= 8 pixels")
        if not 1.0 <= self.horizontal_fov_deg < 179.0:
            raise ValueError(f"{self.horizontal_fov_deg=} must be in [1, 179) degrees")
        if not 1.0 <= self.back_horizontal_fov_deg < 179.0:
            raise ValueError(f"{self.back_horizontal_fov_deg=} must be in [1, 179) degrees")


@dataclass(frozen=True)
class CameraSpec:
    """One calibrated camera.

    channel: nuScenes channel name.
    intrinsic: (3, 3) float64 pinhole matrix.
    sensor_to_ego: camera -> ego transform (camera frame x right, y down, z forward).
    width / height: image size in pixels.
    """

    channel: str
    intrinsic: np.ndarray
    sensor_to_ego: Pose
    width: int
    height: int


def pinhole_intrinsic(width: int, height: int, horizontal_fov_deg: float) -> np.ndarray:
    """(3, 3) intrinsic with square pixels and the principal point at the image centre."""
    fx = (width / 2.0) / np.tan(np.deg2rad(horizontal_fov_deg) / 2.0)
    return np.array([[fx, 0.0, width / 2.0], [0.0, fx, height / 2.0], [0.0, 0.0, 1.0]], dtype=np.float64)


def camera_rotation(yaw: float) -> np.ndarray:
    """(3, 3) camera -> ego rotation of a level camera looking along ego yaw ``yaw`` (rad).

    Columns: camera x (right), y (down), z (forward) in the ego frame.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    right = np.array([s, -c, 0.0])
    down = np.array([0.0, 0.0, -1.0])
    forward = np.array([c, s, 0.0])
    return np.stack([right, down, forward], axis=1)


def camera_rig(cfg: CameraRigConfig | None = None) -> list[CameraSpec]:
    """The six cameras in CAMERA_CHANNELS order, mounted as in ``CAMERA_MOUNTS``."""
    cfg = cfg or CameraRigConfig()
    specs = []
    for channel in CAMERA_CHANNELS:
        (x, y, z), yaw_deg = CAMERA_MOUNTS[channel]
        fov = cfg.back_horizontal_fov_deg if channel == "CAM_BACK" else cfg.horizontal_fov_deg
        pose = Pose(camera_rotation(np.deg2rad(yaw_deg)), np.array([x, y, z], dtype=np.float64))
        specs.append(
            CameraSpec(channel, pinhole_intrinsic(cfg.image_width, cfg.image_height, fov), pose,
                       cfg.image_width, cfg.image_height)
        )
    return specs


@dataclass
class LidarConfig:
    """LIDAR_TOP: a spinning multi-beam lidar (HDL-32E-like), one full sweep per keyframe.

    num_beams: number of lasers (rings); ring 0 is the lowest beam.
    elevation_min_deg / elevation_max_deg: elevation of the lowest / highest beam, degrees
        (beams equally spaced in between).
    num_azimuth: firings per revolution; azimuth 0 along lidar +x, counter-clockwise.
    max_range_m: returns farther than this are dropped, metres.
    mount_xyz: lidar origin in the ego frame, metres.
    mount_yaw_deg: lidar yaw in the ego frame, degrees (lidar frame x forward, y left, z up).
    range_noise_m: std of Gaussian range noise, metres (only applied when an rng is given).
    """

    num_beams: int = 32
    elevation_min_deg: float = -30.0
    elevation_max_deg: float = 10.0
    num_azimuth: int = 1024
    max_range_m: float = 70.0
    mount_xyz: tuple[float, float, float] = (0.94, 0.0, 1.84)
    mount_yaw_deg: float = 0.0
    range_noise_m: float = 0.02

    def __post_init__(self) -> None:
        if self.num_beams < 1:
            raise ValueError(f"{self.num_beams=} must be >= 1")
        if self.num_azimuth < 1:
            raise ValueError(f"{self.num_azimuth=} must be >= 1")
        if not -90.0 < self.elevation_min_deg <= self.elevation_max_deg < 90.0:
            raise ValueError(
                f"{self.elevation_min_deg=}, {self.elevation_max_deg=}: need -90 < min <= max < 90 degrees"
            )
        if self.max_range_m <= 0:
            raise ValueError(f"{self.max_range_m=} must be > 0 metres")
        if len(self.mount_xyz) != 3:
            raise ValueError(f"{self.mount_xyz=} must be (x, y, z)")
        if self.range_noise_m < 0:
            raise ValueError(f"{self.range_noise_m=} must be >= 0 metres")


def lidar_mount(cfg: LidarConfig | None = None) -> Pose:
    """lidar -> ego transform (the LIDAR_TOP calibrated_sensor)."""
    cfg = cfg or LidarConfig()
    x, y, z = cfg.mount_xyz
    return Pose.from_xy_yaw(x, y, np.deg2rad(cfg.mount_yaw_deg), z)


def lidar_rays(cfg: LidarConfig | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Unit ray directions in the lidar frame and their ring index.

    Returns dirs (R, 3) float64 and ring (R,) int, R = num_beams * num_azimuth, ordered
    ring-major (ray r = ring * num_azimuth + azimuth step).
    """
    cfg = cfg or LidarConfig()
    elev = np.deg2rad(np.linspace(cfg.elevation_min_deg, cfg.elevation_max_deg, cfg.num_beams))  # (B,)
    az = np.arange(cfg.num_azimuth) * (2.0 * np.pi / cfg.num_azimuth)  # (A,)
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    dirs = np.stack(
        np.broadcast_arrays(ce * np.cos(az)[None, :], ce * np.sin(az)[None, :], se), axis=-1
    ).reshape(-1, 3)  # (B * A, 3)
    ring = np.repeat(np.arange(cfg.num_beams), cfg.num_azimuth)
    return dirs, ring
