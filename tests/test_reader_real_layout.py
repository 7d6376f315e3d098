"""NuScenesReader + ExpansionMap on a hand-built dataset in the real nuScenes layout (tests/fixtures/real_layout.py).

Expectations are computed by hand in the fixture's path frame (the global frame rotated by YAW0):
a quantity in the ego frame at keyframe k is the path-frame offset rotated by -yaw_ego(k).
"""

from __future__ import annotations

import json
import math
import os
import shutil

import numpy as np
import pytest
from shapely.geometry import Point

from fixtures import real_layout as W
from tpsdrive.constants import CAMERA_CHANNELS, COMMANDS
from tpsdrive.data.map_expansion import ExpansionMap, load_expansion_map
from tpsdrive.data.nuscenes import DatasetError, NuScenesReader, navigation_command
from tpsdrive.frames import ego_footprint
from tpsdrive.types import Trajectory, VectorMap

TOL = 1e-6


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return W.build_real_layout(tmp_path_factory.mktemp("nusc_real"))


@pytest.fixture(scope="module")
def reader(root):
    return NuScenesReader(root, W.VERSION)


@pytest.fixture()
def fresh_root(tmp_path):
    """A private copy to break (for error tests)."""
    return W.build_real_layout(tmp_path / "nusc")


def in_ego(k: int, x: float, y: float, yaw: float = 0.0) -> tuple[float, float, float]:
    """Path-frame pose -> ego frame at keyframe k, by hand."""
    ex, ey, eyaw = W.ego_local_pose(k)
    c, s = math.cos(eyaw), math.sin(eyaw)
    dx, dy = x - ex, y - ey
    return (c * dx + s * dy, -s * dx + c * dy, (yaw - eyaw + math.pi) % (2 * math.pi) - math.pi)


def rot_to_ego(k: int, vx: float, vy: float) -> tuple[float, float]:
    eyaw = W.ego_local_pose(k)[2]
    c, s = math.cos(eyaw), math.sin(eyaw)
    return (c * vx + s * vy, -s * vx + c * vy)


# --- indexing and splits ---

def test_all_samples_in_time_order(reader):
    assert len(reader) == W.N_KEYFRAMES
    assert reader.sample_tokens == [W.sample_token(k) for k in range(W.N_KEYFRAMES)]
    assert reader.index_of(W.sample_token(5)) == 5
    sample, _ = reader[-1]
    assert sample.token == W.sample_token(W.N_KEYFRAMES - 1)
    assert sample.timestamp_us == W.T0_US + (W.N_KEYFRAMES - 1) * W.DT_US
    with pytest.raises(IndexError):
        reader[W.N_KEYFRAMES]
    with pytest.raises(KeyError):
        reader.index_of("nope")


def test_custom_split(fresh_root):
    with open(os.path.join(fresh_root, W.VERSION, "splits.json"), "w") as f:
        json.dump({"my_split": [W.SCENE_NAME], "other": []}, f)
    assert len(NuScenesReader(fresh_root, W.VERSION, split="my_split")) == W.N_KEYFRAMES
    with pytest.raises(DatasetError, match="no keyframes"):
        NuScenesReader(fresh_root, W.VERSION, split="other")
    with pytest.raises(DatasetError, match="splits.json"):
        NuScenesReader(fresh_root, W.VERSION, split="missing_split")


def test_predefined_split(root):
    # scene-0061 is in the devkit's mini_train, not in mini_val.
    assert len(NuScenesReader(root, W.VERSION, split="mini_train")) == W.N_KEYFRAMES
    with pytest.raises(DatasetError, match="no keyframes"):
        NuScenesReader(root, W.VERSION, split="mini_val")


# --- sample contents ---

def test_cameras(reader):
    sample, _ = reader[3]
    assert tuple(sample.cameras) == CAMERA_CHANNELS
    for ch, cam in sample.cameras.items():
        assert cam.image.shape == (W.IMAGE_H, W.IMAGE_W, 3) and cam.image.dtype == np.uint8
        assert np.abs(cam.image.astype(int) - W.CAMERA_COLOURS[ch]).max() <= 3  # JPEG
        np.testing.assert_allclose(cam.intrinsic, W.INTRINSIC)
        np.testing.assert_allclose(cam.sensor_to_ego.translation, W.CAMERA_TRANSLATION, atol=TOL)
        # optical axis (camera z) points along the camera's yaw in the ego frame
        axis = cam.sensor_to_ego.rotation[:, 2]
        np.testing.assert_allclose(axis, [math.cos(W.CAMERA_YAWS[ch]), math.sin(W.CAMERA_YAWS[ch]), 0.0], atol=TOL)


def test_ego_pose_is_lidar_ego_pose(reader):
    sample, _ = reader[9]
    gx, gy, gyaw = W.to_global(*W.ego_local_pose(9))
    np.testing.assert_allclose(sample.ego_pose.translation, [gx, gy, 0.0], atol=TOL)
    assert abs(sample.ego_pose.yaw - gyaw) < TOL


@pytest.mark.parametrize("k", [0, 2, 9])
def test_boxes_in_ego_frame(reader, k):
    _, targets = reader[k]
    boxes = targets.boxes
    assert boxes.instance_tokens == ["inst-car", "inst-ped", "inst-truck"]  # debris has no detection class
    assert boxes.class_names == ["car", "pedestrian", "truck"]
    assert boxes.attributes == ["vehicle.moving", "pedestrian.moving", "vehicle.parked"]
    np.testing.assert_array_equal(boxes.visibility, [4, 2, 3])
    np.testing.assert_array_equal(boxes.num_lidar_pts, [120, 15, 300])
    np.testing.assert_allclose(boxes.size, [[4.5, 1.9, 1.6], [0.8, 0.7, 1.8], [8.0, 2.5, 3.2]])
    for i, inst in enumerate(boxes.instance_tokens):
        x, y, yaw = in_ego(k, *W.AGENTS[inst]["pose"](k))
        np.testing.assert_allclose(boxes.center[i], [x, y, W.AGENT_Z], atol=TOL)
        assert abs((boxes.yaw[i] - yaw + math.pi) % (2 * math.pi) - math.pi) < TOL
    # absolute velocities rotated into the ego frame: car 6 m/s along +x, pedestrian 1.2 m/s along +y, truck parked
    np.testing.assert_allclose(boxes.velocity, [rot_to_ego(k, 6.0, 0.0), rot_to_ego(k, 0.0, 1.2), (0.0, 0.0)], atol=TOL)
    if k == 2:  # by hand: car at x = 10 + 6 - 5 = 11, y = 3.5
        np.testing.assert_allclose(boxes.center[0], [11.0, 3.5, 1.0], atol=TOL)


def test_future_boxes(root):
    r = NuScenesReader(root, W.VERSION, delta_keyframes=2)
    _, t = r[3]
    assert t.future_token == W.sample_token(5)
    gx, gy, _ = W.to_global(*W.ego_local_pose(5))
    np.testing.assert_allclose(t.future_ego_pose.translation[:2], [gx, gy], atol=TOL)
    # in the ego frame AT keyframe 5: car x = 10 + 15 - 12.5
    np.testing.assert_allclose(t.future_boxes.center[0], [12.5, 3.5, 1.0], atol=TOL)
    _, last = r[W.N_KEYFRAMES - 2]
    assert last.future_boxes is None and last.future_token is None and last.future_ego_pose is None


def test_future_trajectory_on_straight(reader):
    _, t = reader[0]
    traj = t.trajectory
    assert traj.poses.shape == (8, 3) and traj.valid.all() and traj.dt == 0.5
    np.testing.assert_allclose(traj.poses[:7], [[2.5 * j, 0.0, 0.0] for j in range(1, 8)], atol=TOL)
    th = 2.5 / W.TURN_RADIUS_M  # keyframe 8 is 2.5 m into the arc
    np.testing.assert_allclose(traj.poses[7], [17.5 + 10 * math.sin(th), 10 * (1 - math.cos(th)), th], atol=TOL)


def test_future_trajectory_at_turn_is_padded(reader):
    _, t = reader[7]  # start of the arc; 4 keyframes left
    traj = t.trajectory
    np.testing.assert_array_equal(traj.valid, [True] * 4 + [False] * 4)
    r = W.TURN_RADIUS_M
    exp = [[r * math.sin(0.25 * j), r * (1 - math.cos(0.25 * j)), 0.25 * j] for j in range(1, 5)]
    np.testing.assert_allclose(traj.poses[:4], exp, atol=TOL)
    np.testing.assert_allclose(traj.poses[4:], [exp[-1]] * 4, atol=TOL)
    _, end = reader[W.N_KEYFRAMES - 1]
    assert not end.trajectory.valid.any()
    np.testing.assert_allclose(end.trajectory.poses, 0.0, atol=TOL)


def test_command(reader):
    # keyframe 0: 6th waypoint = keyframe 6, still on the straight (y = 0)
    assert reader[0][0].command_name == "straight"
    # keyframe 4 (straight, before the turn): 6th waypoint = keyframe 10, y = 10 (1 - cos 0.75) = 2.68 m >= 2
    assert reader[4][0].command_name == "left"
    # keyframe 7: last valid waypoint keyframe 11, y = 10 (1 - cos 1) = 4.6 m
    assert reader[7][0].command_name == "left"
    right = Trajectory(np.array([[float(j), -0.5 * j, 0.0] for j in range(1, 9)]), np.ones(8, bool))
    assert COMMANDS[navigation_command(right)] == "right"  # y6 = -3


@pytest.mark.parametrize("k", [0, 5, 11])
def test_kinematics_from_can_bus(reader, k):
    kin = reader[k][0].kinematics
    vel, acc, rr = W.can_velocity(k)
    assert kin.source == "can_bus"
    np.testing.assert_allclose(kin.velocity, vel[:2])
    np.testing.assert_allclose(kin.acceleration, acc[:2])
    assert kin.yaw_rate == pytest.approx(rr[2])


def test_kinematics_from_ego_poses(tmp_path):
    root = W.build_real_layout(tmp_path / "nocan", can_bus=False)
    r = NuScenesReader(root, W.VERSION)
    kin = r[3][0].kinematics
    assert kin.source == "ego_pose"
    np.testing.assert_allclose(kin.velocity, [5.0, 0.0], atol=TOL)  # central difference on the straight
    np.testing.assert_allclose(kin.acceleration, [0.0, 0.0], atol=TOL)
    assert kin.yaw_rate == pytest.approx(0.0, abs=TOL)
    # in the turn: (p10 - p8) / 1.0 s, rotated into the ego frame at keyframe 9
    p8, p10 = W.ego_local_pose(8), W.ego_local_pose(10)
    kin9 = r[9][0].kinematics
    np.testing.assert_allclose(kin9.velocity, rot_to_ego(9, p10[0] - p8[0], p10[1] - p8[1]), atol=TOL)
    assert kin9.yaw_rate == pytest.approx(p10[2] - p8[2], abs=TOL)
    # one-sided at the first keyframe
    np.testing.assert_allclose(r[0][0].kinematics.velocity, [5.0, 0.0], atol=TOL)


def test_can_bus_folder_without_scene_falls_back(fresh_root):
    os.remove(os.path.join(fresh_root, "can_bus", f"{W.SCENE_NAME}_pose.json"))
    kin = NuScenesReader(fresh_root, W.VERSION)[3][0].kinematics
    assert kin.source == "ego_pose"
    np.testing.assert_allclose(kin.velocity, [5.0, 0.0], atol=TOL)


# --- map, lights, labels, BEV ---

def test_map_crop_in_ego_frame(reader):
    _, t = reader[0]
    vm = t.vector_map
    lanes = {e.token: e.points for e in vm.lanes}
    assert set(lanes) == {"lane-ego", "lane-left", "lc-left-turn"}
    ego_lane = lanes["lane-ego"]  # the ego drives on it: y = 0, heading 0, from x = -20 to 17.5
    np.testing.assert_allclose(ego_lane[:, 1:], 0.0, atol=TOL)
    assert ego_lane[0, 0] == pytest.approx(-20.0) and ego_lane[-1, 0] == pytest.approx(17.5)
    assert np.all(np.diff(ego_lane[:, 0]) > 0)
    np.testing.assert_allclose(lanes["lane-left"][:, 1], 3.5, atol=TOL)
    turn = lanes["lc-left-turn"]
    np.testing.assert_allclose(turn[0], [17.5, 0.0, 0.0], atol=TOL)
    np.testing.assert_allclose(turn[-1], [27.5, 10.0, math.pi / 2], atol=TOL)
    (pc,) = vm.ped_crossing
    assert pc.token == "pc-1"
    np.testing.assert_allclose(np.sort(np.unique(np.round(pc.points[:, 0], 6))), [24.0, 27.0], atol=TOL)
    assert [e.token for e in vm.drivable_area] == ["da-1"] and [e.token for e in vm.stop_line] == ["sl-1"]
    assert [e.token for e in vm.lane_divider] == ["ld-1"] and [e.token for e in vm.road_divider] == ["rd-1"]
    np.testing.assert_allclose(vm.traffic_lights, [[18.0, -5.0, -math.pi]], atol=TOL)
    assert vm.light_states == ["unknown"]


def test_map_crop_radius_excludes_far_elements(root):
    r = NuScenesReader(root, W.VERSION, map_radius_m=3.0)
    vm = r[0][1].vector_map
    assert {e.token for e in vm.lanes} == {"lane-ego", "lane-left"}
    assert vm.ped_crossing == [] and len(vm.traffic_lights) == 0
    # the drivable polygon is clipped to the global-axis-aligned 3 m square around the ego
    (da,) = vm.drivable_area
    assert len(da.points) == 4 and np.linalg.norm(da.points, axis=1).max() == pytest.approx(3.0 * math.sqrt(2))


def test_drivable_union_holds_ego_and_map_cache(root):
    path = os.path.join(root, "maps", "expansion", f"{W.LOCATION}.json")
    emap = load_expansion_map(path)
    assert load_expansion_map(path) is emap
    assert isinstance(emap, ExpansionMap) and emap.location == W.LOCATION
    union = emap.drivable_union
    assert len(union.interiors) == 1  # the hole survived
    for k in range(W.N_KEYFRAMES):
        x, y, yaw = W.to_global(*W.ego_local_pose(k))
        for cx, cy in ego_footprint(x, y, yaw):
            assert union.contains(Point(cx, cy)), (k, cx, cy)
    centre = W.to_global(18.0, -5.0)[:2]
    assert emap.crop_light_tokens(centre, 2.0) == ["tl-1"]
    assert emap.crop(centre, 2.0, {"tl-1": "green"}).light_states == ["green"]


def test_light_states_from_sidecar(fresh_root):
    sidecar = {"format": "tpsdrive.traffic_light_states/1",
               "scenes": {W.SCENE_NAME: {"tl-1": [[W.T0_US + 3_000_000, "green"], [W.T0_US + 1_000_000, "red"]]}}}
    with open(os.path.join(fresh_root, W.VERSION, "traffic_light_states.json"), "w") as f:
        json.dump(sidecar, f)
    r = NuScenesReader(fresh_root, W.VERSION)
    states = [r[k][1].vector_map.light_states for k in (0, 1, 2, 5, 6, 8)]
    assert states == [["unknown"], ["unknown"], ["red"], ["red"], ["green"], ["green"]]


def test_missing_map_gives_empty_map_and_one_warning(fresh_root):
    os.remove(os.path.join(fresh_root, "maps", "expansion", f"{W.LOCATION}.json"))
    r = NuScenesReader(fresh_root, W.VERSION)
    with pytest.warns(UserWarning, match="map-expansion file not found") as rec:
        vm = r[0][1].vector_map
        r[1]
    assert len([w for w in rec if "map-expansion" in str(w.message)]) == 1
    assert isinstance(vm, VectorMap) and vm.lanes == [] and len(vm.traffic_lights) == 0


def test_scene_labels(reader, tmp_path):
    assert reader[0][1].scene_labels == {"lighting": "day", "weather": "clear", "location": W.LOCATION}
    root = W.build_real_layout(tmp_path / "night", description="Night, rain, peds crossing, wet road")
    assert NuScenesReader(root, W.VERSION)[0][1].scene_labels == {"lighting": "night", "weather": "rain", "location": W.LOCATION}


class _RecordingBev:
    def __init__(self):
        self.calls = []

    def render(self, vector_map, boxes, rng):
        self.calls.append((vector_map, boxes))
        return rng.standard_normal((2, 4, 4))


def test_bev_source_is_called_deterministically(root):
    bev = _RecordingBev()
    r = NuScenesReader(root, W.VERSION, bev_source=bev, seed=7)
    s0, t0 = r[0]
    assert s0.bev.shape == (2, 4, 4) and s0.bev.dtype == np.float32
    vm, boxes = bev.calls[0]
    assert vm is t0.vector_map and boxes is t0.boxes  # ego-frame map and boxes at t
    np.testing.assert_array_equal(r[0][0].bev, s0.bev)
    assert not np.array_equal(r[1][0].bev, s0.bev)
    assert not np.array_equal(NuScenesReader(root, W.VERSION, bev_source=bev, seed=8)[0][0].bev, s0.bev)
    assert NuScenesReader(root, W.VERSION)[0][0].bev is None


# --- bad input: one-line DatasetError naming the file ---

def _assert_one_line(err: pytest.ExceptionInfo, path: str) -> None:
    msg = str(err.value)
    assert "\n" not in msg and path in msg, msg


def test_missing_table(fresh_root):
    path = os.path.join(fresh_root, W.VERSION, "instance.json")
    os.remove(path)
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, W.VERSION)
    _assert_one_line(err, path)
    assert "expected a JSON list of instance records" in str(err.value)


def test_truncated_table(fresh_root):
    path = os.path.join(fresh_root, W.VERSION, "sample_annotation.json")
    text = open(path).read()
    with open(path, "w") as f:
        f.write(text[: len(text) // 2])
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, W.VERSION)
    _assert_one_line(err, path)
    assert isinstance(err.value, ValueError)


def test_table_not_a_list(fresh_root):
    path = os.path.join(fresh_root, W.VERSION, "scene.json")
    with open(path, "w") as f:
        json.dump({"token": "x"}, f)
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, W.VERSION)
    _assert_one_line(err, path)


def test_missing_version_folder(fresh_root):
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, "v1.0-trainval")
    _assert_one_line(err, os.path.join(fresh_root, "v1.0-trainval"))


def test_missing_image(fresh_root):
    r = NuScenesReader(fresh_root, W.VERSION)
    sd = r.nusc.get("sample_data", W.sd_token("CAM_BACK_LEFT", 4))
    path = os.path.join(fresh_root, sd["filename"])
    os.remove(path)
    r[3]  # other keyframes still load
    with pytest.raises(DatasetError) as err:
        r[4]
    _assert_one_line(err, path)


def test_nan_ego_pose(fresh_root):
    path = os.path.join(fresh_root, W.VERSION, "ego_pose.json")
    poses = json.load(open(path))
    for p in poses:
        if p["token"] == "ep-LIDAR_TOP-06":
            p["translation"][0] = float("nan")
    with open(path, "w") as f:
        json.dump(poses, f)  # Python's json writes NaN
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, W.VERSION)
    _assert_one_line(err, W.sd_token("LIDAR_TOP", 6))


def test_copy_of_dataset_elsewhere_reads_the_same(root, tmp_path):
    dst = shutil.copytree(root, tmp_path / "copy")
    a, b = NuScenesReader(root, W.VERSION)[4], NuScenesReader(str(dst), W.VERSION)[4]
    np.testing.assert_allclose(a[1].boxes.center, b[1].boxes.center)
    assert a[0].command == b[0].command
