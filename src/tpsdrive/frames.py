"""All frame conversions: global <-> ego <-> sensor, and 2D yaw helpers.

Frames (nuScenes conventions):
- global: the map frame, z up.
- ego: the vehicle frame at the ego-pose origin (rear axle): x forward, y left, z up.
- sensor: a camera or lidar frame given by its calibrated_sensor record (relative to ego).
  Cameras: x right, y down, z forward (optical axis).

Quaternions are (w, x, y, z), as nuScenes stores them. Nothing else in the package does
frame maths ad hoc; it calls these functions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pyquaternion import Quaternion


def yaw_to_quaternion(yaw: float) -> list[float]:
    """Rotation about +z by ``yaw`` (rad) as a (w, x, y, z) list."""
    return [float(np.cos(yaw / 2.0)), 0.0, 0.0, float(np.sin(yaw / 2.0))]


def quaternion_yaw(q: list[float] | np.ndarray | Quaternion) -> float:
    """Yaw (rad, about +z, 0 along +x) of a (w, x, y, z) quaternion: the angle of its rotated x-axis."""
    quat = q if isinstance(q, Quaternion) else Quaternion(*[float(v) for v in q])
    v = quat.rotation_matrix[:, 0]
    return float(np.arctan2(v[1], v[0]))


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class Pose:
    """A rigid transform 'child -> parent': p_parent = R @ p_child + t.

    rotation: (3, 3); translation: (3,).
    """

    rotation: np.ndarray
    translation: np.ndarray

    @staticmethod
    def from_record(record: dict) -> "Pose":
        """From a nuScenes ego_pose / calibrated_sensor record (translation, rotation w,x,y,z)."""
        rot = Quaternion(*[float(v) for v in record["rotation"]]).rotation_matrix
        return Pose(rot, np.asarray(record["translation"], dtype=np.float64))

    @staticmethod
    def from_xy_yaw(x: float, y: float, yaw: float, z: float = 0.0) -> "Pose":
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Pose(rot, np.array([x, y, z], dtype=np.float64))

    @property
    def yaw(self) -> float:
        return float(np.arctan2(self.rotation[1, 0], self.rotation[0, 0]))

    def inverse(self) -> "Pose":
        rt = self.rotation.T
        return Pose(rt, -rt @ self.translation)

    def compose(self, other: "Pose") -> "Pose":
        """self ∘ other: maps other's child frame to self's parent frame."""
        return Pose(self.rotation @ other.rotation, self.rotation @ other.translation + self.translation)

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform points (..., 3) or (..., 2) (z taken as 0 and dropped again) child -> parent."""
        pts = np.asarray(points, dtype=np.float64)
        if pts.shape[-1] == 2:
            full = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
            return (full @ self.rotation.T + self.translation)[..., :2]
        return pts @ self.rotation.T + self.translation

    def apply_yaw(self, yaw: np.ndarray | float) -> np.ndarray | float:
        """Map a yaw angle (about z) from the child frame to the parent frame (z-up rotations only)."""
        return wrap_angle(np.asarray(yaw) + self.yaw)

    def to_record(self) -> dict:
        q = Quaternion(matrix=self.rotation)
        return {"translation": [float(v) for v in self.translation], "rotation": [float(v) for v in q.elements]}


def global_to_ego(points: np.ndarray, ego_pose: Pose) -> np.ndarray:
    """(..., 2|3) global -> ego frame of ``ego_pose`` (ego -> global)."""
    return ego_pose.inverse().apply(points)


def ego_to_global(points: np.ndarray, ego_pose: Pose) -> np.ndarray:
    """(..., 2|3) ego frame -> global."""
    return ego_pose.apply(points)


def ego_to_sensor(points: np.ndarray, sensor_pose: Pose) -> np.ndarray:
    """(..., 3) ego frame -> sensor frame, ``sensor_pose`` being the calibrated_sensor (sensor -> ego)."""
    return sensor_pose.inverse().apply(points)


def sensor_to_ego(points: np.ndarray, sensor_pose: Pose) -> np.ndarray:
    """(..., 3) sensor frame -> ego frame."""
    return sensor_pose.apply(points)


def project_to_image(points_cam: np.ndarray, intrinsic: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of (N, 3) camera-frame points; returns (N, 2) pixels (u right, v down) and depth (N,)."""
    depth = points_cam[:, 2]
    uvw = points_cam @ intrinsic.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


def box_corners_2d(x: np.ndarray, y: np.ndarray, length: np.ndarray, width: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Footprint corners of oriented boxes, (..., 4, 2) counter-clockwise from front-left.

    Inputs broadcast together; the box centre is (x, y), length along its heading ``yaw``.
    """
    x, y, length, width, yaw = np.broadcast_arrays(*map(np.asarray, (x, y, length, width, yaw)))
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) in units of (hl, hw)
    dx = local[:, 0] * hl[..., None]
    dy = local[:, 1] * hw[..., None]
    cx = x[..., None] + c[..., None] * dx - s[..., None] * dy
    cy = y[..., None] + s[..., None] * dx + c[..., None] * dy
    return np.stack([cx, cy], axis=-1)


def ego_footprint(x: np.ndarray, y: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Ego box corners (..., 4, 2) for ego-origin poses (x, y, yaw): the box centre is 0.5 m ahead of the origin."""
    from .constants import EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M, EGO_WIDTH_M

    x, y, yaw = map(np.asarray, (x, y, yaw))
    cx = x + EGO_ORIGIN_TO_BOX_CENTRE_M * np.cos(yaw)
    cy = y + EGO_ORIGIN_TO_BOX_CENTRE_M * np.sin(yaw)
    return box_corners_2d(cx, cy, EGO_LENGTH_M, EGO_WIDTH_M, yaw)
