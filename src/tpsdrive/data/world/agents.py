"""Agent classes of the synthetic world: nuScenes categories, attributes and sizes.

Sizes are (length, width, height) ranges in metres, close to the nuScenes class means.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ClassSpec:
    category: str  # nuScenes category name (the devkit maps it to the detection class)
    length: tuple[float, float]
    width: tuple[float, float]
    height: tuple[float, float]
    desired_speed: tuple[float, float] = (0.0, 0.0)  # m/s


CLASS_SPECS: dict[str, ClassSpec] = {
    "car": ClassSpec("vehicle.car", (4.2, 4.9), (1.75, 2.0), (1.45, 1.75), (8.0, 12.5)),
    "truck": ClassSpec("vehicle.truck", (6.0, 7.5), (2.3, 2.6), (2.8, 3.4), (7.0, 10.0)),
    "bus": ClassSpec("vehicle.bus.rigid", (10.5, 12.0), (2.7, 2.95), (3.2, 3.6), (7.0, 10.0)),
    "trailer": ClassSpec("vehicle.trailer", (8.0, 11.0), (2.4, 2.6), (3.2, 3.8), (0.0, 0.0)),
    "construction_vehicle": ClassSpec("vehicle.construction", (5.5, 7.0), (2.2, 2.4), (2.8, 3.4)),
    "pedestrian": ClassSpec("human.pedestrian.adult", (0.6, 0.8), (0.6, 0.75), (1.55, 1.9), (1.0, 1.6)),
    "motorcycle": ClassSpec("vehicle.motorcycle", (2.0, 2.3), (0.75, 0.9), (1.4, 1.6), (8.0, 12.0)),
    "bicycle": ClassSpec("vehicle.bicycle", (1.7, 1.9), (0.55, 0.65), (1.2, 1.5), (4.0, 6.0)),
    "traffic_cone": ClassSpec("movable_object.trafficcone", (0.4, 0.45), (0.4, 0.45), (0.7, 1.0)),
    "barrier": ClassSpec("movable_object.barrier", (2.0, 2.6), (0.4, 0.6), (0.9, 1.1)),
}

# All nuScenes categories (the category table lists them all, as the real one does).
NUSCENES_CATEGORIES = (
    "animal", "human.pedestrian.adult", "human.pedestrian.child", "human.pedestrian.construction_worker",
    "human.pedestrian.personal_mobility", "human.pedestrian.police_officer", "human.pedestrian.stroller",
    "human.pedestrian.wheelchair", "movable_object.barrier", "movable_object.debris",
    "movable_object.pushable_pullable", "movable_object.trafficcone", "static_object.bicycle_rack",
    "vehicle.bicycle", "vehicle.bus.bendy", "vehicle.bus.rigid", "vehicle.car", "vehicle.construction",
    "vehicle.emergency.ambulance", "vehicle.emergency.police", "vehicle.motorcycle", "vehicle.trailer",
    "vehicle.truck",
)
NUSCENES_ATTRIBUTES = (
    "vehicle.moving", "vehicle.stopped", "vehicle.parked", "cycle.with_rider", "cycle.without_rider",
    "pedestrian.sitting_lying_down", "pedestrian.standing", "pedestrian.moving",
)
MOVING_SPEED_MPS = 0.2  # above this a vehicle is 'moving', below 'stopped' (or 'parked' if it never moves)


def attribute_for(cls: str, speed: float, parked: bool, has_rider: bool) -> str:
    """The nuScenes attribute of an agent in one frame ('' for cones and barriers)."""
    if cls in ("traffic_cone", "barrier"):
        return ""
    if cls == "pedestrian":
        return "pedestrian.moving" if speed > MOVING_SPEED_MPS else "pedestrian.standing"
    if cls in ("bicycle", "motorcycle"):
        return "cycle.with_rider" if has_rider else "cycle.without_rider"
    if parked:
        return "vehicle.parked"
    return "vehicle.moving" if speed > MOVING_SPEED_MPS else "vehicle.stopped"
