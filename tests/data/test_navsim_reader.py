"""The NAVSIM / OpenScene reader on a dataset in the documented layout with closed-form ground truth
(tests/fixtures/navsim_layout.py): navsim's scene windows and filters, the frames of poses, boxes, kinematics and
cameras computed by hand, and a one-line error for each kind of bad input."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from fixtures import navsim_layout as nl
from tpsdrive.constants import COMMANDS, DETECTION_CLASSES, NAVSIM_CAMERA_CHANNELS
from tpsdrive.data.navsim import NavsimReader
from tpsdrive.data.navsim_logs import SceneFilter, load_log, load_scene_filter
from tpsdrive.errors import DatasetError


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    path = tmp_path_factory.mktemp("openscene")
    nl.write_navsim_root(path)
    return path


@pytest.fixture(scope="module")
def every_frame(root):
    return NavsimReader(root, "mini", SceneFilter(frame_interval=1))


def test_scene_windows_follow_navsims_filter(root):
    # all_scenes: windows of 14 frames that do not overlap; 20 frames -> one per log (the 6-frame rest dropped)
    plain = NavsimReader(root, "mini", images=False)
    assert len(plain) == 2 and all(len(w) == 14 for w in plain.scenes.values())
    # every frame: starts 0..6, current frame start + 3; those whose current frame has no route (5, 6) dropped
    every = NavsimReader(root, "mini", SceneFilter(frame_interval=1), images=False)
    currents = sorted(int(t[2:], 16) for t in every.sample_tokens if t.startswith("00"))
    assert currents == [3, 4, 7, 8, 9] and len(every) == 10
    assert len(NavsimReader(root, "mini", SceneFilter(frame_interval=1, has_route=False), images=False)) == 14
    chosen = NavsimReader(root, "mini", SceneFilter(frame_interval=1, tokens=(every.sample_tokens[3],)), images=False)
    assert chosen.sample_tokens == [every.sample_tokens[3]]
    logs = sorted({w[0]["log_name"] for w in every.scenes.values()})
    one = NavsimReader(root, "mini", SceneFilter(frame_interval=1, log_names=(logs[1],), max_scenes=2), images=False)
    assert len(one) == 2 and all(w[0]["log_name"] == logs[1] for w in one.scenes.values())


def test_the_current_frames_pose_trajectory_and_kinematics_by_hand(every_frame):
    for token in (every_frame.sample_tokens[0], every_frame.sample_tokens[-1]):  # log 0 has the CAN bus, log 1 not
        sample, targets = every_frame[every_frame.index_of(token)]
        k = int(token[2:], 16)
        x, y, yaw = nl.ego_state(k)
        np.testing.assert_allclose([*sample.ego_pose.translation[:2], sample.ego_pose.yaw], [x, y, yaw], atol=1e-9)
        # the next 8 frames relative to this one: on a left circle, after angle d: (R sin d, R (1 - cos d)), heading d
        d = nl.SPEED / nl.RADIUS * nl.DT * np.arange(1, 9)
        want = np.stack([nl.RADIUS * np.sin(d), nl.RADIUS * (1 - np.cos(d)), d], axis=1)
        np.testing.assert_allclose(targets.trajectory.poses, want, atol=1e-6)
        assert targets.trajectory.all_valid and targets.trajectory.dt == 0.5
        kin = sample.kinematics
        np.testing.assert_allclose(kin.velocity, [nl.SPEED, 0.0])
        np.testing.assert_allclose(kin.acceleration, [0.0, nl.SPEED ** 2 / nl.RADIUS])
        assert kin.yaw_rate == pytest.approx(nl.SPEED / nl.RADIUS, abs=1e-9)  # CAN bus, or the heading change
        assert sample.command == COMMANDS.index(("left", "straight", "right", "straight")[k % 4])
        assert sample.timestamp_us == 1_620_000_000_000_000 + k * 500_000 and sample.bev is None


def test_boxes_in_the_ego_frame_classes_mapped_and_the_future_frame(every_frame):
    sample, targets = every_frame[1]
    k = int(every_frame.sample_tokens[1][2:], 16)
    assert targets.boxes.class_names == ["car", "car"]  # the construction sign has no detection class
    assert targets.boxes.instance_tokens == ["track-car", "track-mover"]
    mover = targets.boxes.select(np.array([False, True]))
    c, s = np.cos(nl.ego_state(k)[2]), np.sin(nl.ego_state(k)[2])
    np.testing.assert_allclose(mover.velocity[0], [nl.MOVER_SPEED * c, -nl.MOVER_SPEED * s])  # annotated, ego frame
    boxes = targets.boxes.select(np.array([True, False]))
    cx, cy, cyaw = nl.to_ego(k, *nl.CAR_GLOBAL)
    np.testing.assert_allclose(boxes.center[0], [cx, cy, 0.8], atol=1e-9)
    np.testing.assert_allclose(boxes.size[0], [4.5, 1.9, 1.6])
    assert boxes.yaw[0] == pytest.approx(cyaw) and -np.pi <= boxes.yaw[0] < np.pi  # the +2 pi is wrapped away
    assert boxes.instance_tokens == ["track-car"]
    # the pose is planar (navsim's SE2): the 60-m height and the 1-degree pitch of the fixture's ego do not move it
    np.testing.assert_allclose(sample.ego_pose.apply(boxes.center[:1])[0, :2], nl.CAR_GLOBAL[:2], atol=1e-9)
    # the same parked car seen from the frame 0.5 s later, in that frame's ego frame
    fx, fy, _ = nl.to_ego(k + 1, *nl.CAR_GLOBAL)
    np.testing.assert_allclose(targets.future_boxes.center[0, :2], [fx, fy], atol=1e-9)
    assert targets.future_token == f"00{k + 1:014x}"
    global_car = targets.future_ego_pose.apply(targets.future_boxes.center[:1])[0, :2]
    np.testing.assert_allclose(global_car, nl.CAR_GLOBAL[:2], atol=1e-6)
    assert targets.scene_labels["location"] == "us-nv-las-vegas-strip" and not targets.vector_map.lanes
    assert DETECTION_CLASSES[boxes.class_index[0]] == "car"


def test_the_eight_cameras_and_their_extrinsics(every_frame):
    sample, _ = every_frame[0]  # log 0 names a lidar 1.8 m above the rear axle: navsim does not read it, nor do we
    assert tuple(sample.cameras) == NAVSIM_CAMERA_CHANNELS
    front = sample.cameras["CAM_F0"]
    assert front.image.shape == (16, 32, 3) and front.image.dtype == np.uint8
    # 10 m along the camera's optical axis (+z) is 10 m ahead of the camera, mounted 1.5 m ahead and 1.6 m up
    np.testing.assert_allclose(front.sensor_to_ego.apply(np.array([[0.0, 0.0, 10.0]]))[0], [11.5, 0.0, 1.6])
    s1, _ = every_frame[len(every_frame) - 1]  # log 1 names no lidar2ego: the same extrinsics
    np.testing.assert_allclose(s1.cameras["CAM_F0"].sensor_to_ego.translation, [1.5, 0.0, 1.6])


def test_a_scene_filter_yaml_as_navsim_writes_them(tmp_path):
    path = tmp_path / "navtest.yaml"
    path.write_text("_target_: navsim.common.dataclasses.SceneFilter\n_convert_: 'all'\nnum_history_frames: 4\n"
                    "num_future_frames: 10\nframe_interval: 1\nhas_route: true\nmax_scenes: null\n"
                    "log_names:\n  - logA\n  - logB\ntokens:\n  - 0000000000000003\n  - 1_234\n  - abc\n")
    f = load_scene_filter(path)
    # tokens stay the strings written (YAML 1.1 would read the first as the octal int 3, the second as 1234)
    assert f == SceneFilter(4, 10, 1, True, None, ("logA", "logB"), ("0000000000000003", "1_234", "abc"))
    bad = tmp_path / "bad.yaml"
    bad.write_text("num_history_frame: 4\n")
    with pytest.raises(DatasetError, match="bad.yaml: unknown scene-filter key 'num_history_frame'"):
        load_scene_filter(bad)
    bad.write_text("include_synthetic_scenes: true\n")
    with pytest.raises(DatasetError, match="synthetic"):
        load_scene_filter(bad)


def _rewrite(path, change):
    frames = pickle.loads(path.read_bytes())
    change(frames)
    path.write_bytes(pickle.dumps(frames))


@pytest.mark.parametrize("change, match", [
    (lambda fr: fr[2].pop("ego_dynamic_state"), r"frame 2 \(.*\): missing key\(s\) \['ego_dynamic_state'\]"),
    (lambda fr: fr[4].__setitem__("ego2global_translation", np.array([np.nan, 0.0, 0.0])),
     "frame 4 .*ego2global_translation=.*expected 3 finite numbers"),
    (lambda fr: fr[1]["anns"].__setitem__("track_tokens", ["only-one"]), "frame 1 .*anns fields have lengths"),
    (lambda fr: fr[0]["cams"]["CAM_L0"].pop("cam_intrinsic"), r"cams\[CAM_L0\] lacks \['cam_intrinsic'\]"),
])
def test_a_bad_log_is_one_line_naming_the_file_and_the_frame(tmp_path, change, match):
    names = nl.write_navsim_root(tmp_path, n_logs=1, images=False)
    path = tmp_path / "navsim_logs" / "mini" / f"{names[0]}.pkl"
    _rewrite(path, change)
    with pytest.raises(DatasetError, match=match) as info:
        NavsimReader(tmp_path, "mini", images=False)
    assert str(path) in str(info.value) and "\n" not in str(info.value)


def test_missing_and_truncated_files(tmp_path):
    with pytest.raises(DatasetError, match="navsim_logs/mini: no such directory"):
        NavsimReader(tmp_path, "mini")
    names = nl.write_navsim_root(tmp_path, n_logs=1)
    path = tmp_path / "navsim_logs" / "mini" / f"{names[0]}.pkl"
    good = path.read_bytes()
    path.write_bytes(good[: len(good) // 2])
    with pytest.raises(DatasetError, match="not a readable NAVSIM log pickle"):
        load_log(path)
    path.write_bytes(good)
    reader = NavsimReader(tmp_path, "mini")
    image = tmp_path / "sensor_blobs" / "mini" / reader.scenes[reader.sample_tokens[0]][3]["cams"]["CAM_R2"]["data_path"]
    image.unlink()
    with pytest.raises(DatasetError, match=f"{image}: missing camera image"):
        reader[0]
    assert NavsimReader(tmp_path, "mini", images=False)[0][0].cameras["CAM_R2"].image.shape == (0, 0, 3)
