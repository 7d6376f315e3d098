"""Physical and dataset constants, written down once.

Every other module imports these; none repeats the numbers.
"""

from __future__ import annotations

# --- The ego vehicle (nuScenes' Renault Zoe, as the official planning metrics assume) ---
EGO_LENGTH_M = 4.084
EGO_WIDTH_M = 1.85
EGO_HEIGHT_M = 1.56
# The ego-pose origin (rear axle) lies this far BEHIND the ego box centre, i.e. the box
# centre is at x = +0.5 m in the ego frame. This is what ST-P3 / UniAD's collision check assumes.
EGO_ORIGIN_TO_BOX_CENTRE_M = 0.5
# Kinematic bicycle model wheelbase (navsim / nuScenes ego).
EGO_WHEELBASE_M = 2.588

# --- Time ---
SIM_HZ = 10  # world simulation rate
KEYFRAME_HZ = 2  # nuScenes keyframe (sample) rate
SIM_DT_S = 1.0 / SIM_HZ
KEYFRAME_DT_S = 1.0 / KEYFRAME_HZ
STEPS_PER_KEYFRAME = SIM_HZ // KEYFRAME_HZ

# --- Planning horizons (keyframes at 0.5 s) ---
NUSCENES_FUTURE_STEPS = 6  # 3 s: nuScenes L2 / collision metrics
NAVSIM_FUTURE_STEPS = 8  # 4 s: NAVSIM PDM scoring, planner output

# --- Navigation command rule (ST-P3 / UniAD / VAD): lateral offset of the last nuScenes waypoint ---
COMMAND_LATERAL_THRESHOLD_M = 2.0
COMMANDS = ("straight", "left", "right")  # index = command id

# --- nuScenes detection classes, in the devkit's / metrics.md order ---
DETECTION_CLASSES = (
    "car",
    "truck",
    "bus",
    "trailer",
    "construction_vehicle",
    "pedestrian",
    "motorcycle",
    "bicycle",
    "traffic_cone",
    "barrier",
)
VEHICLE_CLASSES = ("car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle")

# Camera channels in nuScenes order.
CAMERA_CHANNELS = (
    "CAM_FRONT",
    "CAM_FRONT_RIGHT",
    "CAM_BACK_RIGHT",
    "CAM_BACK",
    "CAM_BACK_LEFT",
    "CAM_FRONT_LEFT",
)
# NAVSIM / OpenScene's eight cameras (navsim common/dataclasses.py `Cameras`; the paper's planner reads F0, L0, R0)
NAVSIM_CAMERA_CHANNELS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
CAMERA_RIGS = {"nuscenes": CAMERA_CHANNELS, "navsim": NAVSIM_CAMERA_CHANNELS}  # a Sample's cameras: one rig, in order
LIDAR_CHANNEL = "LIDAR_TOP"

# nuScenes visibility bins (the `visibility` table): token -> (level, fraction range)
VISIBILITY_LEVELS = {
    "1": ("v0-40", 0.0, 0.4),
    "2": ("v40-60", 0.4, 0.6),
    "3": ("v60-80", 0.6, 0.8),
    "4": ("v80-100", 0.8, 1.0),
}

# The 13 nuScenes tables (every version folder holds one JSON file each).
NUSCENES_TABLES = (
    "category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose",
    "log", "scene", "sample", "sample_data", "sample_annotation", "map",
)
# Traffic-light sidecar in the version folder (nuScenes has no table for light states).
LIGHT_STATES_FILE = "traffic_light_states.json"
LIGHT_STATES_FORMAT = "tpsdrive.traffic_light_states/1"

# The four real nuScenes map locations (NuScenesMap accepts only these).
NUSCENES_LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")

# The demo's two Stage-2 variants (config.Stage2Config.variants): TPS-Drive (no ego status) and TPS-Drive*
STAGE2_VARIANTS = ("tps_drive", "tps_drive_ego")
