"""Ego-frame boxes -> the nuScenes detection results format (global frame), for any keyframe.

The one place where predicted (or generator ground-truth) boxes become the devkit's results
JSON: `size` is (width, length, height), rotation a (w, x, y, z) quaternion about z,
velocity (vx, vy) in the global frame, plus detection name, score and attribute.
"""

from __future__ import annotations

import numpy as np

from ..fileio import atomic_json
from ..frames import Pose, yaw_to_quaternion
from ..types import Boxes

MOVING_SPEED_MPS = 0.2


def attribute_from_velocity(name: str, speed: float) -> str:
    """The attribute a detector without an attribute branch reports (CenterPoint's nuScenes rule):
    moving above 0.2 m/s, else the class's resting attribute; '' for cones and barriers."""
    moving = speed > MOVING_SPEED_MPS
    if name in ("traffic_cone", "barrier"):
        return ""
    if name == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if name in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if moving else "cycle.without_rider"
    return "vehicle.moving" if moving else "vehicle.parked"


def boxes_to_results(boxes: Boxes, ego_pose: Pose, sample_token: str, scores: np.ndarray | None = None) -> list[dict]:
    """Results records of one keyframe. boxes: ego frame of that keyframe; ego_pose: its ego -> global."""
    g = boxes.transformed(ego_pose)
    scores = np.ones(len(g)) if scores is None else np.asarray(scores, dtype=np.float64)
    if scores.shape != (len(g),):
        raise ValueError(f"scores has shape {scores.shape}, expected ({len(g)},)")
    out = []
    for i, name in enumerate(g.class_names):
        length, width, height = g.size[i]
        out.append({
            "sample_token": sample_token,
            "translation": [float(v) for v in g.center[i]],
            "size": [float(width), float(length), float(height)],
            "rotation": yaw_to_quaternion(float(g.yaw[i])),
            "velocity": [float(g.velocity[i, 0]), float(g.velocity[i, 1])],
            "detection_name": name,
            "detection_score": float(scores[i]),
            "attribute_name": g.attributes[i] or attribute_from_velocity(name, float(np.linalg.norm(g.velocity[i]))),
        })
    return out


def write_results(path: str, results: dict[str, list[dict]], modality: str = "camera") -> None:
    """The results JSON the devkit's DetectionEval reads (atomic write). results: sample token -> records."""
    meta = {"use_camera": modality == "camera", "use_lidar": modality == "lidar", "use_radar": False,
            "use_map": False, "use_external": modality == "privileged"}
    atomic_json(path, {"meta": meta, "results": results})
