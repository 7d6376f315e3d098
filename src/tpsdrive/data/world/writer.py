"""Writes simulated scenes in the nuScenes format (tables, images, lidar, map expansion, CAN bus).

Layout of a generated dataroot (what the devkit and `tpsdrive.data.nuscenes` read):

    v1.0-synthetic/<13 tables>.json
    v1.0-synthetic/splits.json                    custom splits: synthetic_train, synthetic_val, synthetic_all
    v1.0-synthetic/traffic_light_states.json      sidecar: light state changes (nuScenes has no table for them)
    v1.0-synthetic/world_states/<scene>.npz       sidecar: every object's 10 Hz state (see `write_world_states`)
    samples/CAM_*/<scene>__<channel>__<timestamp>.jpg, samples/LIDAR_TOP/...pcd.bin
    maps/<map token>.png                          the `map` table's semantic prior (drivable mask, 0.1 m/px)
    maps/expansion/<location>.json                map expansion v1.3 schema, lanes as arcline_path_3
    can_bus/<scene>_pose.json                     CAN 'pose' messages at 10 Hz (ego-frame vel / accel / rotation rate)

Map choice: every synthetic scene has its own location name `synthetic-<scene>`. The
devkit's `NuScenesMap` accepts only the four real locations, so the project reads real and
synthetic maps alike through its own reader of the expansion JSON
(`tpsdrive.data.map_expansion`), and the synthetic writer uses exactly the v1.3 schema.
Tokens are 32-hex strings derived from names, so a dataset is reproducible byte for byte.
"""

from __future__ import annotations

import hashlib
import os

import numpy as np
import shapely
from PIL import Image, ImageDraw
from shapely.geometry import LineString, MultiPolygon, Polygon

from ...constants import (CAMERA_CHANNELS, KEYFRAME_DT_S, LIDAR_CHANNEL, LIGHT_STATES_FILE, LIGHT_STATES_FORMAT,
                          NUSCENES_TABLES, SIM_HZ, VISIBILITY_LEVELS)
from ...fileio import atomic_json
from ...frames import yaw_to_quaternion
from .agents import CLASS_SPECS, NUSCENES_ATTRIBUTES, NUSCENES_CATEGORIES
from .capture import KeyframeCapture
from .scenario import Scenario
from .sensors import CameraSpec, LidarConfig, lidar_mount

VERSION = "v1.0-synthetic"
TABLES = NUSCENES_TABLES
MAP_MASK_RESOLUTION_M = 0.1
TIME_ORIGIN_US = 1_600_000_000_000_000
SCENE_SPACING_US = 100_000_000  # scenes start 100 s apart


def token(*parts: object) -> str:
    """Deterministic 32-hex token from a name."""
    return hashlib.md5("/".join(str(p) for p in parts).encode()).hexdigest()


def scene_start_us(index: int) -> int:
    return TIME_ORIGIN_US + index * SCENE_SPACING_US


def _write_json(path: str, obj: object) -> None:
    """Atomic JSON write (temp file + rename)."""
    atomic_json(path, obj)


def static_tables() -> dict[str, list[dict]]:
    """The tables shared by every scene: sensors, categories, attributes, visibility levels."""
    sensors = [{"token": token("sensor", ch), "channel": ch, "modality": "camera"} for ch in CAMERA_CHANNELS]
    sensors.append({"token": token("sensor", LIDAR_CHANNEL), "channel": LIDAR_CHANNEL, "modality": "lidar"})
    category = [{"token": token("category", c), "name": c, "description": c, "index": i}
                for i, c in enumerate(NUSCENES_CATEGORIES)]
    attribute = [{"token": token("attribute", a), "name": a, "description": a} for a in NUSCENES_ATTRIBUTES]
    visibility = [{"token": k, "level": lvl, "description": f"visibility of the whole object is between {int(lo * 100)} and {int(hi * 100)} %"}
                  for k, (lvl, lo, hi) in VISIBILITY_LEVELS.items()]
    return {"sensor": sensors, "category": category, "attribute": attribute, "visibility": visibility}


def scene_tables(scenario: Scenario, index: int, captures: list[KeyframeCapture], rig: list[CameraSpec],
                 lidar_cfg: LidarConfig, dataroot: str, jpeg_quality: int = 92) -> dict[str, list[dict]]:
    """Write one scene's files and return its rows of the scene-dependent tables."""
    name = scenario.name
    t0 = scene_start_us(index)
    location = f"synthetic-{name}"
    log_tok, scene_tok, map_tok = token(name, "log"), token(name, "scene"), token(name, "map")
    out: dict[str, list[dict]] = {t: [] for t in TABLES}
    out["log"].append({"token": log_tok, "logfile": f"{name}-log", "vehicle": "synthetic-ego",
                       "date_captured": "2026-01-01", "location": location})
    out["map"].append({"token": map_tok, "log_tokens": [log_tok], "category": "semantic_prior",
                       "filename": f"maps/{map_tok}.png"})
    write_map_mask(scenario, os.path.join(dataroot, "maps", f"{map_tok}.png"))
    write_map_expansion(scenario, os.path.join(dataroot, "maps", "expansion", f"{location}.json"))

    sensor_poses = {spec.channel: spec.sensor_to_ego for spec in rig}
    sensor_poses[LIDAR_CHANNEL] = lidar_mount(lidar_cfg)
    calib = {}
    for spec_channel, pose in sensor_poses.items():
        rec = {"token": token(name, "calibrated_sensor", spec_channel), "sensor_token": token("sensor", spec_channel),
               **pose.to_record(), "camera_intrinsic": []}
        spec = next((s for s in rig if s.channel == spec_channel), None)
        if spec is not None:
            rec["camera_intrinsic"] = spec.intrinsic.tolist()
        calib[spec_channel] = rec
        out["calibrated_sensor"].append(rec)

    sample_toks = [token(name, "sample", k) for k in range(len(captures))]
    for k, cap in enumerate(captures):
        ts = t0 + int(round(k * KEYFRAME_DT_S * 1e6))
        out["sample"].append({"token": sample_toks[k], "timestamp": ts, "scene_token": scene_tok,
                              "prev": sample_toks[k - 1] if k else "", "next": sample_toks[k + 1] if k + 1 < len(captures) else ""})
        for ch in (*CAMERA_CHANNELS, LIDAR_CHANNEL):
            sd_tok = token(name, "sample_data", ch, k)
            ep_tok = token(name, "ego_pose", ch, k)
            out["ego_pose"].append({"token": ep_tok, "timestamp": ts, **cap.ego_pose.to_record()})
            if ch == LIDAR_CHANNEL:
                rel = f"samples/{ch}/{name}__{ch}__{ts}.pcd.bin"
                _atomic_bytes(os.path.join(dataroot, rel), cap.lidar_points.astype(np.float32).tobytes())
                fmt, hw = "pcd", (0, 0)
            else:
                rel = f"samples/{ch}/{name}__{ch}__{ts}.jpg"
                img = cap.images[ch]
                _atomic_image(Image.fromarray(img), os.path.join(dataroot, rel), quality=jpeg_quality)
                fmt, hw = "jpg", img.shape[:2]
            out["sample_data"].append({
                "token": sd_tok, "sample_token": sample_toks[k], "ego_pose_token": ep_tok,
                "calibrated_sensor_token": calib[ch]["token"], "timestamp": ts, "fileformat": fmt,
                "is_key_frame": True, "height": int(hw[0]), "width": int(hw[1]), "filename": rel,
                "prev": token(name, "sample_data", ch, k - 1) if k else "",
                "next": token(name, "sample_data", ch, k + 1) if k + 1 < len(captures) else ""})

    # Annotations: one instance per simulated agent, its annotations linked in time order.
    per_agent: dict[int, list[tuple[int, int]]] = {}
    for k, cap in enumerate(captures):
        for m, agent_id in enumerate(cap.agent_ids):
            per_agent.setdefault(int(agent_id), []).append((k, m))
    for agent_id, occurrences in sorted(per_agent.items()):
        agent = scenario.agents[agent_id]
        inst = token(name, "instance", agent_id)
        ann = [token(name, "sample_annotation", agent_id, k) for k, _ in occurrences]
        out["instance"].append({"token": inst, "category_token": token("category", CLASS_SPECS[agent.cls].category),
                                "nbr_annotations": len(ann), "first_annotation_token": ann[0], "last_annotation_token": ann[-1]})
        for j, (k, m) in enumerate(occurrences):
            cap = captures[k]
            b = cap.boxes
            centre = cap.ego_pose.apply(b.center[m])
            yaw = cap.ego_pose.apply_yaw(b.yaw[m])
            length, width, height = b.size[m]
            attr = b.attributes[m]
            out["sample_annotation"].append({
                "token": ann[j], "sample_token": sample_toks[k], "instance_token": inst,
                "visibility_token": str(int(b.visibility[m])), "attribute_tokens": [token("attribute", attr)] if attr else [],
                "translation": [float(v) for v in centre], "size": [float(width), float(length), float(height)],
                "rotation": yaw_to_quaternion(float(yaw)), "prev": ann[j - 1] if j else "",
                "next": ann[j + 1] if j + 1 < len(ann) else "", "num_lidar_pts": int(b.num_lidar_pts[m]), "num_radar_pts": 0})
    out["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": len(captures),
                         "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1], "name": name,
                         "description": scenario.description()})
    write_can_bus(scenario, t0, os.path.join(dataroot, "can_bus", f"{name}_pose.json"))
    write_world_states(scenario, t0, captures, os.path.join(dataroot, VERSION, "world_states", f"{name}.npz"))
    return out


def write_map_mask(scenario: Scenario, path: str) -> None:
    """The devkit's semantic prior: drivable area as a binary PNG at 0.1 m/px; pixel (0, H-1) is global (0, 0)."""
    xmax, ymax = scenario.road.bounds[2], scenario.road.bounds[3]
    w, h = int(np.ceil(xmax / MAP_MASK_RESOLUTION_M)), int(np.ceil(ymax / MAP_MASK_RESOLUTION_M))
    img = Image.new("1", (w, h), 0)
    draw = ImageDraw.Draw(img)
    polys = scenario.road.drivable.geoms if isinstance(scenario.road.drivable, MultiPolygon) else [scenario.road.drivable]

    def px(coords) -> list[tuple[float, float]]:
        c = np.asarray(coords)
        return [(x / MAP_MASK_RESOLUTION_M, h - y / MAP_MASK_RESOLUTION_M) for x, y in c[:, :2]]

    for poly in polys:
        draw.polygon(px(poly.exterior.coords), fill=1)
        for hole in poly.interiors:
            draw.polygon(px(hole.coords), fill=0)
    _atomic_image(img, path)


class _MapJson:
    """Accumulates the map-expansion records (nodes, lines, polygons) with stable tokens."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.data: dict[str, object] = {"version": "1.3", "node": [], "line": [], "polygon": []}
        self.count = 0

    def _node(self, x: float, y: float) -> str:
        tok = token(self.prefix, "node", self.count)
        self.count += 1
        self.data["node"].append({"token": tok, "x": float(x), "y": float(y)})
        return tok

    def line(self, geom: LineString) -> str:
        tok = token(self.prefix, "line", len(self.data["line"]))
        self.data["line"].append({"token": tok, "node_tokens": [self._node(x, y) for x, y in geom.coords]})
        return tok

    def polygon(self, geom: Polygon) -> str:
        tok = token(self.prefix, "polygon", len(self.data["polygon"]))
        geom = shapely.orient_polygons(geom) if hasattr(shapely, "orient_polygons") else geom
        ext = [self._node(x, y) for x, y in list(geom.exterior.coords)[:-1]]
        holes = [{"node_tokens": [self._node(x, y) for x, y in list(r.coords)[:-1]]} for r in geom.interiors]
        self.data["polygon"].append({"token": tok, "exterior_node_tokens": ext, "holes": holes})
        return tok

    def add(self, layer: str, record: dict) -> None:
        self.data.setdefault(layer, []).append(record)


def write_map_expansion(scenario: Scenario, path: str) -> None:
    """The road map in the nuScenes map-expansion v1.3 schema."""
    road = scenario.road
    m = _MapJson(scenario.name)
    drivable = road.drivable.geoms if isinstance(road.drivable, MultiPolygon) else [road.drivable]
    m.add("drivable_area", {"token": token(scenario.name, "drivable_area"), "polygon_tokens": [m.polygon(p.simplify(0.02)) for p in drivable]})
    m.data["arcline_path_3"] = {}
    m.data["connectivity"] = {}
    preds: dict[str, list[str]] = {}
    for lane in road.lanes.values():
        for s in lane.successors:
            preds.setdefault(s, []).append(lane.token)
    for lane in road.lanes.values():
        poly = LineString(lane.path.polyline(0.5)[:, :2]).buffer(lane.width / 2, cap_style="flat")
        rec = {"token": lane.token, "polygon_token": m.polygon(poly.simplify(0.02))}
        if lane.is_connector:
            m.add("lane_connector", rec)
        else:
            m.add("lane", {**rec, "lane_type": "CAR", "from_edge_line_token": "", "to_edge_line_token": "",
                           "left_lane_divider_segments": [], "right_lane_divider_segments": []})
        m.data["arcline_path_3"][lane.token] = lane.path.to_arclines()
        m.data["connectivity"][lane.token] = {"incoming": preds.get(lane.token, []), "outgoing": list(lane.successors)}
    for cw in road.crosswalks:
        m.add("ped_crossing", {"token": cw.token, "polygon_token": m.polygon(cw.polygon), "road_segment_token": ""})
    for i, w in enumerate(road.walkways):
        m.add("walkway", {"token": token(scenario.name, "walkway", i), "polygon_token": m.polygon(w.simplify(0.02))})
    for sl in road.stop_lines:
        m.add("stop_line", {"token": sl.token, "polygon_token": m.polygon(sl.polygon), "stop_line_type": "TRAFFIC_LIGHT",
                            "ped_crossing_tokens": [], "traffic_light_tokens": [sl.light], "road_block_token": ""})
    for i, line in enumerate(road.road_dividers):
        m.add("road_divider", {"token": token(scenario.name, "road_divider", i), "line_token": m.line(line), "road_segment_token": ""})
    for i, line in enumerate(road.lane_dividers):
        m.add("lane_divider", {"token": token(scenario.name, "lane_divider", i), "line_token": m.line(line), "lane_divider_segments": []})
    for lt in road.lights:
        x, y, z = lt.position
        stub = LineString([(x, y), (x + 0.5 * np.cos(lt.yaw), y + 0.5 * np.sin(lt.yaw))])
        m.add("traffic_light", {"token": lt.token, "line_token": m.line(stub), "traffic_light_type": "VERTICAL",
                                "from_road_block_token": "", "items": [],
                                "pose": {"tx": x, "ty": y, "tz": z, "rx": 0.0, "ry": 0.0, "rz": lt.yaw}})
    for layer in ("road_segment", "road_block", "carpark_area", "canvas_edge", "lane_connector", "lane", "ped_crossing",
                  "walkway", "stop_line", "road_divider", "lane_divider", "traffic_light"):
        m.data.setdefault(layer, [])
    _write_json(path, m.data)


def write_can_bus(scenario: Scenario, t0_us: int, path: str) -> None:
    """CAN 'pose' messages at the simulation rate, in the devkit's can_bus layout (ego-frame vel / accel)."""
    h = scenario.history
    msgs = []
    for t in range(h.x.shape[0]):
        v, a, yr = float(h.speed[t, 0]), float(h.accel[t, 0]), float(h.yaw_rate[t, 0])
        msgs.append({"utime": t0_us + int(round(t * 1e6 / SIM_HZ)), "pos": [float(h.x[t, 0]), float(h.y[t, 0]), 0.0],
                     "orientation": yaw_to_quaternion(float(h.yaw[t, 0])), "vel": [v, 0.0, 0.0],
                     "accel": [a, v * yr, 0.0], "rotation_rate": [0.0, 0.0, yr]})
    _write_json(path, msgs)


def write_world_states(scenario: Scenario, t0_us: int, captures: list[KeyframeCapture], path: str) -> None:
    """Sidecar with every object's 10 Hz state, for scorers that need agents between keyframes.

    Arrays (T steps, A objects; object 0 is the ego, its x/y the ego-pose origin, others the box centre;
    global frame): timestamp_us (T,), x, y, yaw, speed (T, A), present (T, A) bool,
    size (A, 3) (length, width, height), class_name (A,) ('ego' for object 0),
    instance_token (A,) (the `instance` table's token; '' for objects never annotated),
    keyframe_step (K,) the simulation step of each keyframe.
    """
    h = scenario.history
    annotated = {int(i) for cap in captures for i in cap.agent_ids}
    inst = np.array([token(scenario.name, "instance", i) if i in annotated else "" for i in range(len(scenario.agents))])
    cls = np.array(["ego"] + [ag.cls for ag in scenario.agents[1:]])
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, timestamp_us=t0_us + np.rint(np.arange(h.x.shape[0]) * 1e6 / SIM_HZ).astype(np.int64),
                        x=h.x, y=h.y, yaw=h.yaw, speed=h.speed, present=h.present,
                        size=np.array([ag.size for ag in scenario.agents]), class_name=cls, instance_token=inst,
                        keyframe_step=np.array([c.step for c in captures]))
    os.replace(tmp, path)


def light_state_changes(scenario: Scenario, t0_us: int) -> dict[str, list[list]]:
    """Traffic-light sidecar entries of one scene: light token -> [[t_us, state], ...] at each change."""
    out = {}
    for tok, states in scenario.history.light_states.items():
        changes = [[t0_us, str(states[0])]]
        for t in range(1, len(states)):
            if states[t] != states[t - 1]:
                changes.append([t0_us + int(round(t * 1e6 / SIM_HZ)), str(states[t])])
        out[tok] = changes
    return out


def write_dataset_files(dataroot: str, tables: dict[str, list[dict]], splits: dict[str, list[str]],
                        light_states: dict[str, dict[str, list[list]]]) -> None:
    """The version folder: all 13 tables, splits.json and the traffic-light sidecar."""
    vdir = os.path.join(dataroot, VERSION)
    for name in TABLES:
        _write_json(os.path.join(vdir, f"{name}.json"), tables[name])
    _write_json(os.path.join(vdir, "splits.json"), splits)
    _write_json(os.path.join(vdir, LIGHT_STATES_FILE), {"format": LIGHT_STATES_FORMAT, "scenes": light_states})


def _atomic_bytes(path: str, data: bytes) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _atomic_image(img: Image.Image, path: str, **kw) -> None:
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fmt = "JPEG" if path.endswith(".jpg") else "PNG"
    tmp = path + ".tmp"
    img.save(tmp, format=fmt, **kw)
    os.replace(tmp, path)

