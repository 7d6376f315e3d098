"""Hand-built test objects: a 4-way intersection map crop, GT boxes, and a tiny Sample / Targets.

Everything is in the ego frame (x forward, y left). No randomness unless an rng is passed.
"""

from __future__ import annotations

import numpy as np

from tpsdrive.constants import CAMERA_CHANNELS, DETECTION_CLASSES
from tpsdrive.frames import Pose
from tpsdrive.types import Boxes, CameraImage, EgoKinematics, MapElement, Sample, Targets, Trajectory, VectorMap

ROAD_HALF_WIDTH_M = 7.0  # 2 lanes each way, 3.5 m lanes
CROSS_X_M = 20.0  # the crossing road's centre line is at x = 20 m
TYPICAL_SIZES = {  # (length, width, height)
    "car": (4.5, 1.9, 1.6),
    "truck": (7.5, 2.6, 3.2),
    "bus": (11.0, 2.9, 3.4),
    "trailer": (9.0, 2.6, 3.6),
    "construction_vehicle": (6.0, 2.8, 3.0),
    "pedestrian": (0.7, 0.7, 1.75),
    "motorcycle": (2.1, 0.8, 1.5),
    "bicycle": (1.8, 0.6, 1.3),
    "traffic_cone": (0.4, 0.4, 0.9),
    "barrier": (0.5, 2.0, 1.0),
}


def _rect(x0: float, x1: float, y0: float, y1: float) -> np.ndarray:
    return np.array([[x1, y1], [x0, y1], [x0, y0], [x1, y0]], dtype=np.float64)


def _line(a: tuple[float, float], b: tuple[float, float], step: float = 2.0) -> np.ndarray:
    n = max(2, int(np.hypot(b[0] - a[0], b[1] - a[1]) / step) + 1)
    return np.linspace(a, b, n)


def make_vector_map(extent: float = 60.0) -> VectorMap:
    """A 4-way intersection: a road along x (|y| < 7) crossing a road along y (|x - 20| < 7)."""
    hw, cx, e = ROAD_HALF_WIDTH_M, CROSS_X_M, extent
    drivable = [MapElement("da_x", _rect(-e, e, -hw, hw)), MapElement("da_y", _rect(cx - hw, cx + hw, -e, e))]
    lanes, lane_div, road_div = [], [], []
    for off in (-5.25, -1.75, 1.75, 5.25):
        heading = 0.0 if off < 0 else np.pi  # right-hand traffic: forward lanes on the right (y < 0)
        pts = _line((-e, off), (e, off))
        lanes.append(MapElement(f"lane_x_{off}", np.column_stack([pts, np.full(len(pts), heading)])))
        pts = _line((cx + off, -e), (cx + off, e))
        lanes.append(MapElement(f"lane_y_{off}", np.column_stack([pts, np.full(len(pts), np.pi / 2)])))
    for off in (-3.5, 3.5):
        lane_div.append(MapElement(f"ld_x_{off}", _line((-e, off), (cx - hw, off))))
        lane_div.append(MapElement(f"ld_x2_{off}", _line((cx + hw, off), (e, off))))
        lane_div.append(MapElement(f"ld_y_{off}", _line((cx + off, -e), (cx + off, -hw))))
        lane_div.append(MapElement(f"ld_y2_{off}", _line((cx + off, hw), (cx + off, e))))
    road_div.append(MapElement("rd_x", _line((-e, 0.0), (cx - hw, 0.0))))
    road_div.append(MapElement("rd_x2", _line((cx + hw, 0.0), (e, 0.0))))
    road_div.append(MapElement("rd_y", _line((cx, -e), (cx, -hw))))
    road_div.append(MapElement("rd_y2", _line((cx, hw), (cx, e))))
    crossings = [
        MapElement("pc_s", _rect(cx - hw - 4.0, cx - hw, -hw, hw)),
        MapElement("pc_n", _rect(cx + hw, cx + hw + 4.0, -hw, hw)),
        MapElement("pc_w", _rect(cx - hw, cx + hw, hw, hw + 4.0)),
        MapElement("pc_e", _rect(cx - hw, cx + hw, -hw - 4.0, -hw)),
    ]
    walkways = [
        MapElement("ww_1", _rect(-e, cx - hw, hw, hw + 3.0)),
        MapElement("ww_2", _rect(-e, cx - hw, -hw - 3.0, -hw)),
        MapElement("ww_3", _rect(cx + hw, e, hw, hw + 3.0)),
        MapElement("ww_4", _rect(cx + hw, e, -hw - 3.0, -hw)),
    ]
    stop_lines = [MapElement("sl_s", _rect(cx - hw - 4.6, cx - hw - 4.1, -hw, 0.0))]
    return VectorMap(
        drivable_area=drivable, lanes=lanes, ped_crossing=crossings, walkway=walkways, stop_line=stop_lines,
        road_divider=road_div, lane_divider=lane_div,
        traffic_lights=np.array([[cx - hw - 4.5, -hw - 1.0, np.pi]]), light_states=["red"],
    )


def make_boxes(specs: list[tuple]) -> Boxes:
    """Boxes from (class_name, x, y, yaw[, vx, vy[, visibility]]) tuples, typical sizes, resting on z = 0."""
    m = len(specs)
    center, size, yaw, vel, cls, vis = [], [], [], [], [], []
    for spec in specs:
        name, x, y, psi = spec[:4]
        vx, vy = spec[4:6] if len(spec) >= 6 else (0.0, 0.0)
        v = spec[6] if len(spec) >= 7 else 4
        lwh = TYPICAL_SIZES[name]
        center.append((x, y, lwh[2] / 2.0))
        size.append(lwh)
        yaw.append(psi)
        vel.append((vx, vy))
        cls.append(DETECTION_CLASSES.index(name))
        vis.append(v)
    f = lambda a, shape: np.asarray(a, dtype=np.float64).reshape(shape)  # noqa: E731
    return Boxes(
        f(center, (m, 3)), f(size, (m, 3)), f(yaw, (m,)), f(vel, (m, 2)),
        np.asarray(cls, dtype=np.int64).reshape(m), np.asarray(vis, dtype=np.int64).reshape(m),
        np.full(m, 10, dtype=np.int64), [f"inst_{i}" for i in range(m)], [""] * m,
    )


def random_boxes(n: int, rng: np.random.Generator) -> Boxes:
    """n boxes of mixed classes on the two roads of `make_vector_map`, lane-aligned, random speed."""
    names = list(TYPICAL_SIZES)
    probs = np.array([0.45, 0.08, 0.03, 0.03, 0.03, 0.2, 0.04, 0.04, 0.05, 0.05])
    specs = []
    for _ in range(n):
        name = names[rng.choice(len(names), p=probs)]
        if rng.random() < 0.5:
            x, y, yaw = rng.uniform(-50, 50), rng.uniform(-6, 6), 0.0
        else:
            x, y, yaw = CROSS_X_M + rng.uniform(-6, 6), rng.uniform(-50, 50), np.pi / 2
        speed = rng.uniform(0, 12)
        specs.append((name, x, y, yaw, speed * np.cos(yaw), speed * np.sin(yaw), int(rng.integers(1, 5))))
    return make_boxes(specs)


def camera_pose(yaw: float, x: float = 1.5, y: float = 0.0, z: float = 1.6) -> Pose:
    """sensor -> ego for a level camera looking along ego yaw ``yaw`` (camera: x right, y down, z forward)."""
    c, s = np.cos(yaw), np.sin(yaw)
    # columns: camera x (right), y (down), z (optical axis) expressed in the ego frame
    rot = np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]])
    return Pose(rot, np.array([x, y, z]))


CAMERA_YAWS = {
    "CAM_FRONT": 0.0, "CAM_FRONT_RIGHT": -np.radians(55), "CAM_BACK_RIGHT": -np.radians(110),
    "CAM_BACK": np.pi, "CAM_BACK_LEFT": np.radians(110), "CAM_FRONT_LEFT": np.radians(55),
}


def make_sample_and_targets(
    bev: np.ndarray | None = None, image_wh: tuple[int, int] = (64, 36)
) -> tuple[Sample, Targets]:
    """A tiny Sample / Targets pair: six synthetic images (image_wh), a few boxes, a straight trajectory."""
    w, h = image_wh
    k = np.array([[w * 0.6, 0.0, w / 2.0], [0.0, w * 0.6, h / 2.0], [0.0, 0.0, 1.0]])
    cams = {}
    for i, ch in enumerate(CAMERA_CHANNELS):
        img = np.zeros((h, w, 3), dtype=np.uint8)
        img[: h // 2] = (90 + 20 * i, 140, 200)  # sky
        img[h // 2 :] = (80, 80, 80)  # road
        cams[ch] = CameraImage(ch, img, k.copy(), camera_pose(CAMERA_YAWS[ch]))
    sample = Sample(
        token="sample_tok_0", scene_token="scene_0", timestamp_us=1_000_000, cameras=cams, bev=bev, command=1,
        kinematics=EgoKinematics(np.array([5.0, 0.0]), np.array([0.1, 0.0]), 0.02, "can_bus"),
        ego_pose=Pose.from_xy_yaw(100.0, 200.0, 0.3),
    )
    boxes = make_boxes([
        ("car", 10.0, -1.75, 0.0, 5.0, 0.0), ("car", -12.0, -1.75, 0.0, 4.0, 0.0),
        ("truck", 25.0, 5.25, np.pi, -6.0, 0.0), ("pedestrian", 12.0, 8.0, -np.pi / 2, 0.0, -1.2),
        ("bicycle", 6.0, 12.0, np.pi / 2, 0.0, 3.0), ("traffic_cone", 8.0, -6.5, 0.0),
    ])
    t = np.arange(1, 9) * 0.5
    poses = np.column_stack([5.0 * t, 0.05 * t**2, 0.02 * t])
    valid = np.array([True] * 7 + [False])
    poses[7] = poses[6]
    targets = Targets(
        boxes=boxes, future_boxes=None, future_token=None, future_ego_pose=None,
        trajectory=Trajectory(poses, valid), scene_labels={"lighting": "day", "weather": "rain"},
        vector_map=make_vector_map(),
    )
    return sample, targets
