"""Driving rules, checked on what the reader returns from the written dataroot (all scenes).

The generator validates its simulation in memory (`world/validate.py`); these tests check the
same promises again on the files, as a consumer of the dataset sees them: the expert ego never
collides and stays on the drivable area, no vehicle runs a red light, and the dataset covers
every command, class, lighting and weather.
"""

from __future__ import annotations

import bisect
import json
import os
from collections import Counter
from dataclasses import dataclass

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from tpsdrive.constants import COMMANDS, DETECTION_CLASSES, NUSCENES_FUTURE_STEPS, VEHICLE_CLASSES
from tpsdrive.data.map_expansion import load_expansion_map
from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.data.world.writer import VERSION
from tpsdrive.frames import Pose, box_corners_2d, ego_footprint
from tpsdrive.types import Boxes, Trajectory


VEHICLE_CLASS_INDICES = {DETECTION_CLASSES.index(c) for c in VEHICLE_CLASSES}


@dataclass
class Keyframe:
    """What these tests need of one `reader[i]` (images dropped to keep memory small)."""

    scene: str
    location: str
    timestamp_us: int
    ego_pose: Pose  # ego -> global
    command: int
    boxes: Boxes  # ego frame
    trajectory: Trajectory  # current ego frame
    scene_labels: dict[str, str]


@pytest.fixture(scope="module")
def keyframes(world) -> list[Keyframe]:
    reader = NuScenesReader(world.dataroot, VERSION, split="synthetic_all")
    names = {s["token"]: s["name"] for s in reader.nusc.scene}
    out = []
    for i in range(len(reader)):
        sample, targets = reader[i]
        out.append(Keyframe(names[sample.scene_token], targets.scene_labels["location"], sample.timestamp_us,
                            sample.ego_pose, sample.command, targets.boxes, targets.trajectory, targets.scene_labels))
    assert len({kf.scene for kf in out}) == len(world.results)
    return out


def _by_scene(keyframes: list[Keyframe]) -> dict[str, list[Keyframe]]:
    out: dict[str, list[Keyframe]] = {}
    for kf in keyframes:
        out.setdefault(kf.scene, []).append(kf)
    return out


def _box_polygons(boxes: Boxes) -> np.ndarray:
    corners = box_corners_2d(boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0], boxes.size[:, 1], boxes.yaw)
    return shapely.polygons(corners.reshape(-1, 4, 2))


# --- (a) collisions ---
def test_ego_never_collides(keyframes):
    """Now and along the GT future (1..6 keyframes): what the planning collision-rate metric assumes of GT."""
    ego_now = Polygon(ego_footprint(0.0, 0.0, 0.0))
    problems = []
    for scene, kfs in _by_scene(keyframes).items():
        for k, kf in enumerate(kfs):
            hit = shapely.intersects(ego_now, _box_polygons(kf.boxes))
            if hit.any():
                problems.append(f"{scene} keyframe {k}: ego overlaps {[kf.boxes.instance_tokens[i] for i in np.flatnonzero(hit)]}")
            to_now = kf.ego_pose.inverse()
            for j in range(1, NUSCENES_FUTURE_STEPS + 1):
                if not kf.trajectory.valid[j - 1]:
                    break
                fut = kfs[k + j]
                boxes = fut.boxes.transformed(to_now.compose(fut.ego_pose))  # ego frame at k+j -> ego frame at k
                x, y, yaw = kf.trajectory.poses[j - 1]
                hit = shapely.intersects(Polygon(ego_footprint(x, y, yaw)), _box_polygons(boxes))
                if hit.any():
                    problems.append(f"{scene} keyframe {k}: GT future pose {j} overlaps boxes at keyframe {k + j}")
    assert not problems, problems[:10]


def test_collision_check_detects_overlap(keyframes):
    """Control: a box placed on the ego is found."""
    kf = next(kf for kf in keyframes if len(kf.boxes))
    boxes = kf.boxes.select(np.arange(len(kf.boxes)) == 0)
    boxes.center[0, :2] = (1.0, 0.5)
    assert shapely.intersects(Polygon(ego_footprint(0.0, 0.0, 0.0)), _box_polygons(boxes)).all()


# --- (b) drivable area ---
def test_ego_stays_on_drivable_area(world, keyframes):
    problems = []
    for scene, kfs in _by_scene(keyframes).items():
        drivable = load_expansion_map(os.path.join(world.dataroot, "maps", "expansion", f"{kfs[0].location}.json")).drivable_union
        assert drivable.area > 0, scene
        for k, kf in enumerate(kfs):
            corners = kf.ego_pose.apply(ego_footprint(0.0, 0.0, 0.0))  # (4, 2) global
            inside = shapely.contains_xy(drivable, corners[:, 0], corners[:, 1])
            if not inside.all():
                problems.append(f"{scene} keyframe {k}: ego corners {corners[~inside].round(2).tolist()} off the drivable area")
    assert not problems, problems[:10]


# --- (c) red lights ---
@dataclass
class StopLine:
    token: str
    light: str
    line: LineString  # the polygon's long axis (global frame)
    direction: np.ndarray  # (2,) unit vector of travel of the lane it stops


def load_stop_lines(map_path: str) -> list[StopLine]:
    """Stop lines of a map-expansion file, with their light and the heading of the lane crossing them."""
    with open(map_path) as f:
        data = json.load(f)
    nodes = {n["token"]: (n["x"], n["y"]) for n in data["node"]}
    polygons = {p["token"]: Polygon([nodes[t] for t in p["exterior_node_tokens"]]) for p in data["polygon"]}
    lanes = load_expansion_map(map_path).lane_centerlines
    out = []
    for rec in data["stop_line"]:
        poly = polygons[rec["polygon_token"]]
        rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]  # (4, 2)
        edges = [(rect[i], rect[(i + 1) % 4]) for i in range(4)]
        short = sorted(edges, key=lambda e: np.linalg.norm(e[1] - e[0]))[:2]
        axis = LineString([(short[0][0] + short[0][1]) / 2, (short[1][0] + short[1][1]) / 2])
        headings = [pts[np.argmin(np.linalg.norm(pts[:, :2] - np.asarray(poly.centroid.coords[0]), axis=1)), 2]
                    for pts in lanes.values() if LineString(pts[:, :2]).intersects(axis)]
        assert headings, f"{map_path}: no lane crosses stop line {rec['token']}"
        direction = np.array([np.cos(headings[0]), np.sin(headings[0])])
        for light in rec["traffic_light_tokens"]:
            out.append(StopLine(rec["token"], light, axis, direction))
    return out


def light_state(changes: list[list], t_us: int) -> str:
    """State of one light at t from its sidecar changes [[t_us, state], ...] ('unknown' before the first)."""
    times = [int(t) for t, _ in changes]
    i = bisect.bisect_right(times, t_us)
    return str(changes[i - 1][1]) if i else "unknown"


def stop_line_crossings(tracks: dict[str, list[tuple[int, np.ndarray]]], stop_lines: list[StopLine],
                        lights: dict[str, list[list]]) -> list[tuple[str, str, str, str]]:
    """Tracks: instance -> [(t_us, (2,) global centre)] at consecutive keyframes. Every time a centre's segment
    between two keyframes crosses a stop line's axis in its lane's direction: (instance, stop line, light
    state at the first keyframe, at the second)."""
    out = []
    for inst, track in tracks.items():
        for (t0, p0), (t1, p1) in zip(track[:-1], track[1:]):
            seg = LineString([p0, p1])
            for sl in stop_lines:
                if float(np.dot(p1 - p0, sl.direction)) > 0 and seg.intersects(sl.line):
                    out.append((inst, sl.token, light_state(lights[sl.light], t0), light_state(lights[sl.light], t1)))
    return out


def red_light_violations(tracks: dict[str, list[tuple[int, np.ndarray]]], stop_lines: list[StopLine],
                         lights: dict[str, list[list]]) -> list[tuple[str, str, str, str]]:
    """The crossings made while the light is red at both keyframes."""
    return [c for c in stop_line_crossings(tracks, stop_lines, lights) if c[2] == c[3] == "red"]


def _vehicle_tracks(kfs: list[Keyframe]) -> dict[str, list[list[tuple[int, np.ndarray]]]]:
    """Instance -> runs of consecutive keyframes [(t_us, global centre)] (vehicle classes only)."""
    runs: dict[str, list[list[tuple[int, np.ndarray]]]] = {}
    last_seen: dict[str, int] = {}
    for k, kf in enumerate(kfs):
        centres = kf.ego_pose.apply(kf.boxes.center[:, :2]) if len(kf.boxes) else np.zeros((0, 2))
        for i, inst in enumerate(kf.boxes.instance_tokens):
            if int(kf.boxes.class_index[i]) not in VEHICLE_CLASS_INDICES:
                continue
            if last_seen.get(inst) != k - 1:
                runs.setdefault(inst, []).append([])
            runs[inst][-1].append((kf.timestamp_us, centres[i]))
            last_seen[inst] = k
    return runs


@pytest.fixture(scope="module")
def light_sidecar(world) -> dict:
    with open(os.path.join(world.dataroot, VERSION, "traffic_light_states.json")) as f:
        return json.load(f)["scenes"]


def test_no_vehicle_runs_a_red_light(world, keyframes, light_sidecar):
    crossings = []
    for scene, kfs in _by_scene(keyframes).items():
        stop_lines = load_stop_lines(os.path.join(world.dataroot, "maps", "expansion", f"{kfs[0].location}.json"))
        for inst, runs in _vehicle_tracks(kfs).items():
            for i, run in enumerate(runs):
                crossings += stop_line_crossings({f"{scene}/{inst}/{i}": run}, stop_lines, light_sidecar[scene])
    states = Counter((a, b) for _, _, a, b in crossings)
    print(f"{len(crossings)} stop-line crossings, light states (before, after): {dict(states)}")
    assert len(crossings) >= 20, "too few stop-line crossings for the check to mean anything"
    violations = [c for c in crossings if c[2] == c[3] == "red"]
    assert not violations, violations[:10]


def test_red_light_checker_flags_a_fake_run(world, keyframes, light_sidecar):
    """Control: a fake track crossing a stop line during red is flagged; the same during green, or
    driving the other way, is not."""
    for scene, kfs in _by_scene(keyframes).items():
        stop_lines = load_stop_lines(os.path.join(world.dataroot, "maps", "expansion", f"{kfs[0].location}.json"))
        if stop_lines:
            break
    sl = stop_lines[0]
    lights = light_sidecar[scene]
    times = [kf.timestamp_us for kf in kfs]
    pairs = list(zip(times[:-1], times[1:]))
    red = next((a, b) for a, b in pairs if light_state(lights[sl.light], a) == light_state(lights[sl.light], b) == "red")
    not_red = next((a, b) for a, b in pairs if "red" not in {light_state(lights[sl.light], a), light_state(lights[sl.light], b)})
    mid = np.asarray(sl.line.interpolate(0.5, normalized=True).coords[0])
    before, after = mid - 3.0 * sl.direction, mid + 3.0 * sl.direction
    assert red_light_violations({"fake": [(red[0], before), (red[1], after)]}, stop_lines, lights)
    assert not red_light_violations({"fake": [(not_red[0], before), (not_red[1], after)]}, stop_lines, lights)
    assert not red_light_violations({"fake": [(red[0], after), (red[1], before)]}, stop_lines, lights)


# --- (d) commands, (e) coverage ---
def test_every_command_occurs(keyframes):
    full = [kf.command for kf in keyframes if kf.trajectory.valid[:NUSCENES_FUTURE_STEPS].all()]
    counts = Counter(COMMANDS[c] for c in full)
    print(f"commands over {len(full)} keyframes with a full 3 s future: {dict(counts)}")
    for name in COMMANDS:
        assert counts[name] >= 0.05 * len(full), (name, dict(counts))


def test_coverage_of_classes_and_conditions(keyframes):
    classes = Counter(DETECTION_CLASSES[int(c)] for kf in keyframes for c in kf.boxes.class_index)
    assert set(classes) == set(DETECTION_CLASSES), dict(classes)
    lighting = {kf.scene_labels["lighting"] for kf in keyframes}
    weather = {kf.scene_labels["weather"] for kf in keyframes}
    assert lighting == {"day", "night"} and weather == {"clear", "rain"}, (lighting, weather)
