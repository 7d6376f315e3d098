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
from tpsdrive.data.bev import PerceptionNoiseConfig, RasterBEVSource
from tpsdrive.data.map_expansion import ExpansionMap, load_expansion_map
from tpsdrive.data.nuscenes import NuScenesReader, ego_pose_kinematics, navigation_command
from tpsdrive.errors import DatasetError
from tpsdrive.frames import Pose, ego_footprint, wrap_angle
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
    return (c * dx + s * dy, -s * dx + c * dy, float(wrap_angle(yaw - eyaw)))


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


def test_fingerprint_is_the_data_not_its_path(root, reader, tmp_path):
    """`fingerprint`: what a training run records of its data. A copy elsewhere keeps it; one moved ego pose or
    another split changes it."""
    fp = reader.fingerprint
    assert len(fp) == 64 and reader.dataset_id == {"version": W.VERSION, "split": None,
                                                   "keyframes": W.N_KEYFRAMES, "sha256": fp}
    copy = shutil.copytree(root, tmp_path / "copy")
    assert NuScenesReader(copy, W.VERSION).fingerprint == fp
    W.edit_table(copy, "ego_pose", lambda recs: W.record(recs, "ep-LIDAR_TOP-03")["translation"].__setitem__(1, 0.5))
    moved = NuScenesReader(copy, W.VERSION).fingerprint
    assert moved != fp
    with open(os.path.join(copy, W.VERSION, "splits.json"), "w") as f:
        json.dump({"mine": [W.SCENE_NAME]}, f)
    split = NuScenesReader(copy, W.VERSION, split="mine")
    assert split.dataset_id["split"] == "mine" and split.fingerprint not in (fp, moved)


def test_custom_split(fresh_root):
    with open(os.path.join(fresh_root, W.VERSION, "splits.json"), "w") as f:
        json.dump({"my_split": [W.SCENE_NAME], "other": []}, f)
    assert len(NuScenesReader(fresh_root, W.VERSION, split="my_split")) == W.N_KEYFRAMES
    with pytest.raises(DatasetError, match="no keyframes"):
        NuScenesReader(fresh_root, W.VERSION, split="other")
    with pytest.raises(DatasetError, match="splits.json"):
        NuScenesReader(fresh_root, W.VERSION, split="missing_split")


def test_splits_json_wins_over_devkit_split(fresh_root):
    # scene-0061 is in the devkit's mini_train, not its mini_val; splits.json redefines mini_val
    with open(os.path.join(fresh_root, W.VERSION, "splits.json"), "w") as f:
        json.dump({"mini_val": [W.SCENE_NAME], "mini_train": []}, f)
    assert len(NuScenesReader(fresh_root, W.VERSION, split="mini_val")) == W.N_KEYFRAMES
    with pytest.raises(DatasetError, match="no keyframes"):
        NuScenesReader(fresh_root, W.VERSION, split="mini_train")
    # a name splits.json lacks still resolves to the devkit's split
    with open(os.path.join(fresh_root, W.VERSION, "splits.json"), "w") as f:
        json.dump({"other": []}, f)
    assert len(NuScenesReader(fresh_root, W.VERSION, split="mini_train")) == W.N_KEYFRAMES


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
        # keyframe 3 is on the straight: the camera fired offset later, V * offset further along +x
        offset_m = W.V_MPS * W.CAMERA_OFFSETS_US[ch] * 1e-6
        np.testing.assert_allclose(cam.sensor_to_ego.translation, np.add(W.CAMERA_TRANSLATION, [offset_m, 0.0, 0.0]), atol=TOL)
        # optical axis (camera z) points along the camera's yaw in the ego frame
        axis = cam.sensor_to_ego.rotation[:, 2]
        np.testing.assert_allclose(axis, [math.cos(W.CAMERA_YAWS[ch]), math.sin(W.CAMERA_YAWS[ch]), 0.0], atol=TOL)


def _rz(a: float) -> np.ndarray:
    return np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])


@pytest.mark.parametrize("k", [3, 8, 10])
def test_camera_sensor_to_ego_uses_camera_ego_pose(reader, k):
    """inv(ego_lidar) ∘ ego_cam ∘ calibrated_sensor, by hand in the path frame (cameras fire 20-40 ms after the lidar)."""
    xl, yl, thl = W.ego_local_pose(k)
    cams = reader[k][0].cameras
    for ch in CAMERA_CHANNELS:
        xc, yc, thc = W.camera_ego_local_pose(ch, k)
        assert math.hypot(xc - xl, yc - yl) > 0.09  # the ego moved 0.1-0.2 m in between
        c, s = math.cos(thl), math.sin(thl)
        rel_xy = [c * (xc - xl) + s * (yc - yl), -s * (xc - xl) + c * (yc - yl)]
        rel_rot = _rz(thc - thl)  # camera-time ego frame in the lidar-time ego frame
        cam_in_ego = _rz(W.CAMERA_YAWS[ch]) @ np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        want_rot = rel_rot @ cam_in_ego
        want_t = np.array([*rel_xy, 0.0]) + rel_rot @ np.array(W.CAMERA_TRANSLATION)
        got = cams[ch].sensor_to_ego
        np.testing.assert_allclose(got.rotation, want_rot, atol=TOL, err_msg=ch)
        np.testing.assert_allclose(got.translation, want_t, atol=TOL, err_msg=ch)
        if k >= 8:  # in the turn the camera frame is also rotated w.r.t. the calibrated_sensor pose
            assert abs(thc - thl) > 1e-3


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
        assert abs(wrap_angle(boxes.yaw[i] - yaw)) < TOL
    # absolute velocities rotated into the ego frame: car 6 m/s along +x, pedestrian 1.2 m/s along +y, truck parked
    np.testing.assert_allclose(boxes.velocity, [rot_to_ego(k, 6.0, 0.0), rot_to_ego(k, 0.0, 1.2), (0.0, 0.0)], atol=TOL)
    if k == 2:  # by hand: car at x = 10 + 6 - 5 = 11, y = 3.5
        np.testing.assert_allclose(boxes.center[0], [11.0, 3.5, 1.0], atol=TOL)


def test_size_order_devkit_wlh_vs_reader_lwh(reader):
    _, targets = reader[3]
    for i, inst in enumerate(targets.boxes.instance_tokens):
        w, l, h = W.AGENTS[inst]["size_wlh"]
        box = reader.nusc.get_box(f"ann-{inst}-03")
        np.testing.assert_allclose(box.wlh, [w, l, h])  # what the fixture wrote, in the devkit's order
        np.testing.assert_allclose(targets.boxes.size[i], [l, w, h])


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


def _vel(a, b):
    """Path-frame backward velocity between path-frame poses a (earlier) and b, 0.5 s apart."""
    return ((b[0] - a[0]) / 0.5, (b[1] - a[1]) / 0.5)


def test_kinematics_from_ego_poses(tmp_path):
    root = W.build_real_layout(tmp_path / "nocan", can_bus=False)
    r = NuScenesReader(root, W.VERSION)
    kin = r[3][0].kinematics
    assert kin.source == "ego_pose"
    np.testing.assert_allclose(kin.velocity, [5.0, 0.0], atol=TOL)  # (p3 - p2) / 0.5 s on the straight
    np.testing.assert_allclose(kin.acceleration, [0.0, 0.0], atol=TOL)
    assert kin.yaw_rate == pytest.approx(0.0, abs=TOL)
    # in the turn: backward differences only, rotated into the ego frame at keyframe 9
    p7, p8, p9 = (W.ego_local_pose(k) for k in (7, 8, 9))
    kin9 = r[9][0].kinematics
    v9, v8 = _vel(p8, p9), _vel(p7, p8)
    np.testing.assert_allclose(kin9.velocity, rot_to_ego(9, *v9), atol=TOL)
    np.testing.assert_allclose(kin9.acceleration, rot_to_ego(9, (v9[0] - v8[0]) / 0.5, (v9[1] - v8[1]) / 0.5), atol=TOL)
    assert kin9.yaw_rate == pytest.approx((p9[2] - p8[2]) / 0.5, abs=TOL)
    # k = 0: no past pose, everything 0 (no forward difference); k = 1: velocity, but no acceleration yet
    k0 = r[0][0].kinematics
    np.testing.assert_allclose([*k0.velocity, *k0.acceleration, k0.yaw_rate], 0.0, atol=TOL)
    k1 = r[1][0].kinematics
    np.testing.assert_allclose(k1.velocity, [5.0, 0.0], atol=TOL)
    np.testing.assert_allclose(k1.acceleration, [0.0, 0.0], atol=TOL)


def test_ego_pose_kinematics_never_read_the_next_keyframe(tmp_path):
    root = W.build_real_layout(tmp_path / "nocan", can_bus=False)
    before = NuScenesReader(root, W.VERSION)
    W.edit_table(root, "ego_pose", lambda recs: W.record(recs, "ep-LIDAR_TOP-04")["translation"].__setitem__(0, 0.0))
    after = NuScenesReader(root, W.VERSION)
    for k in (2, 3):
        a, b = before[k][0].kinematics, after[k][0].kinematics
        np.testing.assert_array_equal([*a.velocity, *a.acceleration, a.yaw_rate], [*b.velocity, *b.acceleration, b.yaw_rate])
    assert not np.allclose(before[4][0].kinematics.velocity, after[4][0].kinematics.velocity)  # the edit is seen at 4


def test_ego_pose_kinematics_rotate_with_the_full_3d_rotation():
    # driving down a 0.3 rad slope along the ego's own x axis at 4 m/s: ego-frame velocity is (4, 0) exactly
    p = 0.3
    ry = np.array([[math.cos(p), 0.0, math.sin(p)], [0.0, 1.0, 0.0], [-math.sin(p), 0.0, math.cos(p)]])
    poses = [Pose(ry, ry @ np.array([2.0 * j, 0.0, 0.0])) for j in range(3)]
    kin = ego_pose_kinematics(poses, np.array([0, 500_000, 1_000_000]), 2)
    np.testing.assert_allclose(kin.velocity, [4.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(kin.acceleration, [0.0, 0.0], atol=1e-12)


def test_can_bus_folder_without_scene_falls_back(fresh_root):
    os.remove(os.path.join(fresh_root, "can_bus", f"{W.SCENE_NAME}_pose.json"))
    kin = NuScenesReader(fresh_root, W.VERSION)[3][0].kinematics
    assert kin.source == "ego_pose"
    np.testing.assert_allclose(kin.velocity, [5.0, 0.0], atol=TOL)


def test_can_bus_ignores_messages_after_the_keyframe(fresh_root):
    # drop keyframe 0's real message (20 ms before it): only the future decoy (10 ms after) is near
    path = os.path.join(fresh_root, "can_bus", f"{W.SCENE_NAME}_pose.json")
    msgs = [m for m in json.load(open(path)) if m["utime"] != W.T0_US - 20_000]
    with open(path, "w") as f:
        json.dump(msgs, f)
    r = NuScenesReader(fresh_root, W.VERSION)
    assert r[0][0].kinematics.source == "ego_pose"
    kin1 = r[1][0].kinematics  # the last message before keyframe 1 is its real one, not keyframe 0's decoy
    assert kin1.source == "can_bus"
    np.testing.assert_allclose(kin1.velocity, W.can_velocity(1)[0][:2])


def test_can_bus_gap_rule(fresh_root):
    # real messages only up to keyframe 1 (1.02 s before keyframe 3) plus one 0.1 s AFTER keyframe 3
    path = os.path.join(fresh_root, "can_bus", f"{W.SCENE_NAME}_pose.json")
    real = [m for m in json.load(open(path)) if m["vel"][0] < 90]
    t3 = W.T0_US + 3 * W.DT_US
    msgs = [m for m in real if m["utime"] < W.T0_US + W.DT_US] + [dict(real[3], utime=t3 + 100_000)]
    with open(path, "w") as f:
        json.dump(msgs, f)
    r = NuScenesReader(fresh_root, W.VERSION)
    assert r[3][0].kinematics.source == "ego_pose"
    assert r[1][0].kinematics.source == "can_bus"  # 20 ms old: within CAN_MAX_GAP_S
    assert r[2][0].kinematics.source == "ego_pose"  # 520 ms old


def _break_can(path: str, how: str) -> None:
    text = open(path).read()
    msgs = json.loads(text)
    if how == "truncated":
        with open(path, "w") as f:
            f.write(text[: len(text) // 2])
        return
    if how == "missing_vel":
        del msgs[5]["vel"]
    elif how == "nan_accel":
        msgs[5]["accel"][0] = float("nan")
    elif how == "not_a_list":
        msgs = {"utime": 1}
    with open(path, "w") as f:
        json.dump(msgs, f)


@pytest.mark.parametrize("how,expect", [("truncated", "not valid JSON"), ("missing_vel", "'vel'"), ("nan_accel", "'accel'"),
                                        ("not_a_list", "JSON list")])
def test_corrupt_can_file_raises(fresh_root, how, expect):
    path = os.path.join(fresh_root, "can_bus", f"{W.SCENE_NAME}_pose.json")
    _break_can(path, how)
    r = NuScenesReader(fresh_root, W.VERSION)
    with pytest.raises(DatasetError) as err:
        r[3]
    _assert_one_line(err, path)
    assert expect in str(err.value)
    if how in ("missing_vel", "nan_accel"):
        assert "message 5" in str(err.value)


def test_can_blacklisted_scene_falls_back(fresh_root):
    # scene-0161 has no CAN data in real nuScenes (devkit blacklist): its file, even a broken one, is not read
    W.edit_table(fresh_root, "scene", lambda recs: recs[0].__setitem__("name", "scene-0161"))
    with open(os.path.join(fresh_root, "can_bus", "scene-0161_pose.json"), "w") as f:
        f.write("[{")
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


def test_missing_map_is_an_error_unless_the_data_has_none(fresh_root):
    path = os.path.join(fresh_root, "maps", "expansion", f"{W.LOCATION}.json")
    os.remove(path)
    with pytest.raises(DatasetError, match="map-expansion file not found.*data.require_maps=false") as e:
        NuScenesReader(fresh_root, W.VERSION)  # when the reader is made, before any BEV is rendered
    assert path in str(e.value) and "\n" not in str(e.value)
    r = NuScenesReader(fresh_root, W.VERSION, require_maps=False)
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
    assert vm is t0.vector_map  # ego-frame map at t
    # the perception copy of the boxes at t: the GT boxes except for the velocity
    for name in ("center", "size", "yaw", "class_index", "visibility", "num_lidar_pts"):
        np.testing.assert_array_equal(getattr(boxes, name), getattr(t0.boxes, name))
    assert boxes.instance_tokens == t0.boxes.instance_tokens and boxes.attributes == t0.boxes.attributes
    np.testing.assert_array_equal(r[0][0].bev, s0.bev)
    assert not np.array_equal(r[1][0].bev, s0.bev)
    assert not np.array_equal(NuScenesReader(root, W.VERSION, bev_source=bev, seed=8)[0][0].bev, s0.bev)
    assert NuScenesReader(root, W.VERSION)[0][0].bev is None


def _move_annotation(root: str, token: str, dx: float) -> None:
    W.edit_table(root, "sample_annotation", lambda recs: W.record(recs, token)["translation"].__setitem__(0, W.record(recs, token)["translation"][0] + dx))


def _bev_boxes(root: str, k: int):
    bev = _RecordingBev()
    sample, targets = NuScenesReader(root, W.VERSION, bev_source=bev)[k]
    return bev.calls[-1][1], targets.boxes


def test_bev_boxes_do_not_see_the_next_annotation(fresh_root):
    base, base_gt = _bev_boxes(fresh_root, 3)
    _move_annotation(fresh_root, "ann-inst-car-04", 2.0)  # the car's NEXT annotation
    moved, moved_gt = _bev_boxes(fresh_root, 3)
    np.testing.assert_array_equal(moved.velocity, base.velocity)
    np.testing.assert_array_equal(moved.center, base.center)
    assert not np.allclose(moved_gt.velocity[0], base_gt.velocity[0])  # the GT (devkit central difference) does
    _move_annotation(fresh_root, "ann-inst-car-02", 2.0)  # the car's PREVIOUS annotation
    moved_prev, _ = _bev_boxes(fresh_root, 3)
    assert not np.allclose(moved_prev.velocity[0], base.velocity[0])
    np.testing.assert_array_equal(moved_prev.velocity[1:], base.velocity[1:])


def test_raster_bev_does_not_see_the_next_annotation(fresh_root):
    src = RasterBEVSource(noise=PerceptionNoiseConfig(enabled=False))
    base = NuScenesReader(fresh_root, W.VERSION, bev_source=src)[3][0].bev
    _move_annotation(fresh_root, "ann-inst-car-04", 2.0)
    np.testing.assert_array_equal(NuScenesReader(fresh_root, W.VERSION, bev_source=src)[3][0].bev, base)
    _move_annotation(fresh_root, "ann-inst-car-02", 2.0)
    assert not np.array_equal(NuScenesReader(fresh_root, W.VERSION, bev_source=src)[3][0].bev, base)


@pytest.mark.parametrize("k", [0, 3, 9])
def test_bev_box_velocity_is_a_backward_difference(root, k):
    boxes, _ = _bev_boxes(root, k)
    if k == 0:  # no previous annotation
        np.testing.assert_allclose(boxes.velocity, 0.0, atol=TOL)
        return
    np.testing.assert_allclose(boxes.velocity, [rot_to_ego(k, 6.0, 0.0), rot_to_ego(k, 0.0, 1.2), (0.0, 0.0)], atol=TOL)


def test_bev_box_velocity_zero_after_a_long_gap(fresh_root):
    # keyframes 4.. 2 s later: the gap 3 -> 4 is 2.5 s > 1.5 s
    W.edit_table(fresh_root, "sample", lambda recs: [r.__setitem__("timestamp", r["timestamp"] + 2_000_000)
                                                    for r in recs if int(r["token"][-2:]) >= 4])
    np.testing.assert_allclose(_bev_boxes(fresh_root, 4)[0].velocity, 0.0, atol=TOL)
    np.testing.assert_allclose(_bev_boxes(fresh_root, 5)[0].velocity[0], rot_to_ego(5, 6.0, 0.0), atol=TOL)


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


NAN, INF = float("nan"), float("inf")
DELETE = object()


@pytest.mark.parametrize("table,token,field,value,expect", [
    ("ego_pose", "ep-LIDAR_TOP-06", "translation", [NAN, 0.0, 0.0], "nan"),
    ("ego_pose", "ep-CAM_FRONT-02", "rotation", [INF, 0.0, 0.0, 0.0], "inf"),
    ("ego_pose", "ep-CAM_BACK-07", "rotation", [0.0, 0.0, 0.0, 0.0], "zero-norm"),
    ("ego_pose", "ep-LIDAR_TOP-01", "translation", DELETE, "missing"),
    ("calibrated_sensor", "cs-CAM_FRONT", "rotation", [0.0, 0.0, 0.0, 0.0], "zero-norm"),
    ("calibrated_sensor", "cs-LIDAR_TOP", "translation", [0.94, NAN, 1.84], "nan"),
    ("calibrated_sensor", "cs-CAM_BACK", "camera_intrinsic", [[20.0, 0.0, 16.0], [0.0, INF, 9.0], [0.0, 0.0, 1.0]], "inf"),
    ("calibrated_sensor", "cs-CAM_BACK", "camera_intrinsic", DELETE, "missing"),
    ("calibrated_sensor", "cs-CAM_FRONT_LEFT", "camera_intrinsic", [], "(3, 3)"),
    ("sample_annotation", "ann-inst-car-03", "size", [1.9, NAN, 1.6], "nan"),
    ("sample_annotation", "ann-inst-ped-00", "rotation", [0.0, 0.0, 0.0, 0.0], "zero-norm"),
    ("sample_annotation", "ann-inst-truck-05", "translation", DELETE, "missing"),
    ("sample_annotation", "ann-inst-truck-05", "translation", [1.0, 2.0], "[1.0, 2.0]"),
])
def test_bad_record_raises_naming_file_token_field_value(fresh_root, table, token, field, value, expect):
    def edit(recs):
        rec = W.record(recs, token)
        if value is DELETE:
            del rec[field]
        else:
            rec[field] = value

    W.edit_table(fresh_root, table, edit)  # Python's json writes NaN / Infinity
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, W.VERSION)
    _assert_one_line(err, os.path.join(fresh_root, W.VERSION, f"{table}.json"))
    msg = str(err.value)
    assert repr(token) in msg and repr(field) in msg and expect in msg.lower(), msg


def _set(token: str, field: str, value):
    return lambda recs: W.record(recs, token).__setitem__(field, value)


@pytest.mark.parametrize("table,edit,token,field,expect", [
    ("sample", _set(W.sample_token(5), "next", "sample-nope"), W.sample_token(5), "next", "sample-nope"),
    ("sample", _set(W.sample_token(5), "next", W.sample_token(2)), W.sample_token(5), "next", "cycle"),
    ("sample", _set(W.sample_token(11), "next", W.sample_token(0)), W.sample_token(11), "next", "cycle"),
    ("sample", _set(W.sample_token(6), "timestamp", W.T0_US + 5 * W.DT_US), W.sample_token(6), "timestamp", str(W.T0_US + 5 * W.DT_US)),
    ("sample", _set(W.sample_token(6), "timestamp", W.T0_US), W.sample_token(6), "timestamp", str(W.T0_US)),
    ("scene", _set(W.SCENE_TOKEN, "nbr_samples", 5), W.SCENE_TOKEN, "nbr_samples", "continues past"),
    ("scene", _set(W.SCENE_TOKEN, "nbr_samples", 13), W.SCENE_TOKEN, "nbr_samples", "holds 12"),
    ("scene", _set(W.SCENE_TOKEN, "first_sample_token", "sample-nope"), W.SCENE_TOKEN, "first_sample_token", "sample-nope"),
])
def test_bad_sample_chain_raises(fresh_root, table, edit, token, field, expect):
    W.edit_table(fresh_root, table, edit)
    with pytest.raises(DatasetError) as err:
        NuScenesReader(fresh_root, W.VERSION)
    _assert_one_line(err, os.path.join(fresh_root, W.VERSION, f"{table}.json"))
    msg = str(err.value)
    assert repr(token) in msg and repr(field) in msg and expect in msg, msg


def test_copy_of_dataset_elsewhere_reads_the_same(root, tmp_path):
    dst = shutil.copytree(root, tmp_path / "copy")
    a, b = NuScenesReader(root, W.VERSION)[4], NuScenesReader(str(dst), W.VERSION)[4]
    np.testing.assert_allclose(a[1].boxes.center, b[1].boxes.center)
    assert a[0].command == b[0].command
