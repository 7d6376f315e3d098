"""The ego vehicle's geometry: the box around its pose origin (the rear axle) and its wheelbase.

    NUSCENES_CAR.front      # rear axle -> front bumper, m
    PACIFICA.footprint(x, y, yaw)   # (..., 4, 2) box corners of poses (x, y, yaw) of the rear axle

Two vehicles: the nuScenes ego (this project's world and nuScenes; constants.py) and nuPlan's Chrysler Pacifica,
NAVSIM's ego (nuplan-devkit `get_pacifica_parameters`: width 2.297 m, rear axle -> front bumper 4.049 m, -> rear
bumper 1.127 m, wheelbase 3.089 m, height 1.777 m; so the box is 5.176 m long, its centre 1.461 m ahead of the
rear axle). The PDM scorer reads the vehicle of each scene's ego (eval/pdm/scene.py `PDMEgo.vehicle`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .constants import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M, EGO_WHEELBASE_M, EGO_WIDTH_M
from .frames import box_corners_2d

__all__ = ["NUSCENES_CAR", "PACIFICA", "VEHICLES", "Vehicle"]


@dataclass(frozen=True)
class Vehicle:
    """name; length, width, height of the box (m); rear_axle_to_centre: the box centre ahead of the pose origin (m);
    wheelbase (m)."""

    name: str
    length: float
    width: float
    height: float
    rear_axle_to_centre: float
    wheelbase: float

    def __post_init__(self) -> None:
        for field in ("length", "width", "height", "wheelbase"):
            if not getattr(self, field) > 0:
                raise ValueError(f"Vehicle {self.name!r}: {field}={getattr(self, field)}, expected > 0")

    @property
    def front(self) -> float:
        """Rear axle -> front bumper (m)."""
        return self.rear_axle_to_centre + self.length / 2

    @property
    def rear(self) -> float:
        """Rear axle -> rear bumper (m), positive when the bumper is behind the axle."""
        return self.length / 2 - self.rear_axle_to_centre

    def footprint(self, x, y, yaw) -> np.ndarray:
        """Box corners (..., 4, 2) of rear-axle poses (counter-clockwise from front-left, as frames.box_corners_2d)."""
        x, y, yaw = map(np.asarray, (x, y, yaw))
        return box_corners_2d(x + self.rear_axle_to_centre * np.cos(yaw), y + self.rear_axle_to_centre * np.sin(yaw),
                              self.length, self.width, yaw)


NUSCENES_CAR = Vehicle("nuscenes-car", EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M, EGO_ORIGIN_TO_BOX_CENTRE_M,
                       EGO_WHEELBASE_M)
PACIFICA = Vehicle("pacifica", 4.049 + 1.127, 2.297, 1.777, (4.049 + 1.127) / 2 - 1.127, 3.089)
VEHICLES = {v.name: v for v in (NUSCENES_CAR, PACIFICA)}
