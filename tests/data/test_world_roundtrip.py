"""Round trip: what `NuScenesReader` returns from the written dataroot equals the simulator's state.

The generator keeps its own ground truth in memory (`SceneResult.captures`, `Scenario.history`);
these tests read the dataroot back (tpsdrive reader and the devkit) and compare.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
from PIL import Image
from pyquaternion import Quaternion

from tpsdrive.constants import CAMERA_CHANNELS, NAVSIM_FUTURE_STEPS, STEPS_PER_KEYFRAME
from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.data.world.capture import capture_keyframe, ground_raster
from tpsdrive.data.world.generate import scene_name
from tpsdrive.data.world.sensors import camera_rig
from tpsdrive.data.world.writer import VERSION, token
from tpsdrive.frames import Pose, wrap_angle
from tpsdrive.types import Boxes


ROUNDTRIP_SCENES = (0, 7, 9, 19)  # T, 4-way (2 lanes), corridor, last scene (indices into world.results)
CAMERA_KEYFRAMES = {0: (4, 20), 7: (10, 30), 9: (6, 30), 14: (10, 25)}  # scene index -> keyframes re-rendered
MIN_BOX_PX = 4.0  # boxes smaller than this in the image are not resolved well enough to test
POS_TOL_M = 1e-4
YAW_TOL_RAD = 1e-4


@pytest.fixture(scope="module")
def reader(world) -> NuScenesReader:
    return NuScenesReader(world.dataroot, VERSION, split="synthetic_all")


def _history_pose(scenario, step: int) -> Pose:
    h = scenario.history
    return Pose.from_xy_yaw(float(h.x[step, 0]), float(h.y[step, 0]), float(h.yaw[step, 0]))


def _assert_boxes_equal(got: Boxes, want: Boxes, want_ids: np.ndarray, name: str, where: str) -> None:
    """`got` (reader: instance-table tokens) equals `want` (capture: simulator ids) box by box, matched by instance."""
    index = {token(name, "instance", int(a)): m for m, a in enumerate(want_ids)}
    assert sorted(got.instance_tokens) == sorted(index), f"{where}: annotated instances differ"
    order = np.array([index[t] for t in got.instance_tokens], dtype=int)
    np.testing.assert_allclose(got.center, want.center[order], atol=POS_TOL_M, rtol=0, err_msg=where)
    dyaw = np.abs(wrap_angle(got.yaw - want.yaw[order]))
    assert dyaw.max(initial=0.0) < YAW_TOL_RAD, f"{where}: yaw differs by {dyaw.max()} rad"
    np.testing.assert_allclose(got.size, want.size[order], atol=1e-9, rtol=0, err_msg=f"{where}: size (l, w, h)")
    np.testing.assert_array_equal(got.class_index, want.class_index[order], err_msg=f"{where}: class")
    assert got.attributes == [want.attributes[m] for m in order], f"{where}: attributes"
    np.testing.assert_array_equal(got.num_lidar_pts, want.num_lidar_pts[order], err_msg=f"{where}: num_lidar_pts")


@pytest.mark.parametrize("scene", ROUNDTRIP_SCENES)
def test_reader_matches_simulator(world, reader, scene):
    res = world.results[scene]
    name, h = scene_name(res.index), res.scenario.history
    n_kf = len(res.captures)
    for k, cap in enumerate(res.captures):
        where = f"{name} keyframe {k}"
        sample, targets = reader[reader.index_of(token(name, "sample", k))]
        np.testing.assert_allclose(sample.ego_pose.translation, cap.ego_pose.translation, atol=POS_TOL_M, err_msg=where)
        _assert_boxes_equal(targets.boxes, cap.boxes, cap.agent_ids, name, where)

        # Future trajectory: the simulator's ego poses at the next 8 keyframes, in the current ego frame.
        now_inv = _history_pose(res.scenario, cap.step).inverse()
        traj = targets.trajectory
        want_valid = np.array([k + j < n_kf for j in range(1, NAVSIM_FUTURE_STEPS + 1)])
        np.testing.assert_array_equal(traj.valid, want_valid, err_msg=where)
        for j in np.flatnonzero(want_valid):
            rel = now_inv.compose(_history_pose(res.scenario, (k + j + 1) * STEPS_PER_KEYFRAME))
            np.testing.assert_allclose(traj.poses[j, :2], rel.translation[:2], atol=POS_TOL_M, err_msg=f"{where} waypoint {j}")
            assert abs(wrap_angle(traj.poses[j, 2] - rel.yaw)) < YAW_TOL_RAD, f"{where} waypoint {j} heading"

        # Future boxes (Δt = 1 keyframe): the next capture's boxes in ITS ego frame.
        if k + 1 < n_kf:
            nxt = res.captures[k + 1]
            assert targets.future_token == token(name, "sample", k + 1)
            _assert_boxes_equal(targets.future_boxes, nxt.boxes, nxt.agent_ids, name, f"{where} future")
        else:
            assert targets.future_boxes is None and targets.future_token is None

        assert sample.kinematics.source == "can_bus", where
        assert abs(sample.kinematics.velocity[0] - h.speed[cap.step, 0]) < 1e-6, where


def _box_in_camera(nusc, ann_token: str, ego_rec: dict, cs_rec: dict):
    """The annotation's box moved global -> ego -> camera, as the devkit tutorials do."""
    box = nusc.get_box(ann_token)
    box.translate(-np.array(ego_rec["translation"]))
    box.rotate(Quaternion(ego_rec["rotation"]).inverse)
    box.translate(-np.array(cs_rec["translation"]))
    box.rotate(Quaternion(cs_rec["rotation"]).inverse)
    return box


def _image_rect(corners: np.ndarray, intrinsic: np.ndarray) -> tuple[float, ...]:
    """(u0, v0, u1, v1, nearest depth) of a camera-frame box (3, 8): empty if it is behind the camera, the
    whole image plane if it straddles the camera plane (conservative)."""
    from nuscenes.utils.geometry_utils import view_points

    near = float(corners[2].min())
    if corners[2].max() <= 0.0:
        return (np.inf, np.inf, -np.inf, -np.inf, near)
    if near <= 0.1:
        return (-np.inf, -np.inf, np.inf, np.inf, near)
    uv = view_points(corners, intrinsic, normalize=True)[:2]
    return (uv[0].min(), uv[1].min(), uv[0].max(), uv[1].max(), near)


def _overlap(a: tuple[float, ...], b: tuple[float, ...], margin_px: float = 1.0) -> bool:
    """Do two image rectangles overlap (or come within margin_px: rasterisation spills about a pixel)?"""
    return a[0] < b[2] + margin_px and b[0] < a[2] + margin_px and a[1] < b[3] + margin_px and b[1] < a[3] + margin_px


def test_annotations_project_onto_instance_masks(world, world_nusc):
    """Box corners projected with the calibration READ BACK from the tables land on that box's rendered
    pixels (aggregated over several keyframes); the JPGs on disk match the re-render."""
    from nuscenes.utils.geometry_utils import view_points

    cfg = world.config.capture
    rig = camera_rig(cfg.cameras)
    hits = total = n_boxes = 0
    jpg_diffs = []
    for scene, keyframes in CAMERA_KEYFRAMES.items():
        res = world.results[scene]
        name = scene_name(res.index)
        ground = ground_raster(res.scenario, cfg.ground_resolution_m)
        for keyframe in keyframes:
            cap = capture_keyframe(res.scenario, keyframe, cfg, ground, rig)
            index = {token(name, "instance", int(a)): m for m, a in enumerate(cap.agent_ids)}
            sample = world_nusc.get("sample", token(name, "sample", keyframe))
            for channel in CAMERA_CHANNELS:
                sd = world_nusc.get("sample_data", sample["data"][channel])
                cs = world_nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                ego = world_nusc.get("ego_pose", sd["ego_pose_token"])
                intrinsic = np.array(cs["camera_intrinsic"])
                mask = cap.instance_masks[channel]  # (H, W) index into cap's boxes, -1 = none
                height, width = mask.shape

                path = os.path.join(world.dataroot, sd["filename"])
                with Image.open(path) as im:
                    jpg = np.asarray(im.convert("RGB"), dtype=np.float64)
                assert jpg.shape == (sd["height"], sd["width"], 3) == (height, width, 3), f"{path}: size"
                diff = np.abs(jpg - cap.images[channel].astype(np.float64)).mean()
                assert diff < 8.0, f"{path}: written JPG differs from the re-render by {diff:.2f} on average"
                jpg_diffs.append(diff)

                boxes = {}  # instance token -> devkit Box in this camera's frame
                for ann_token in sample["anns"]:
                    ann = world_nusc.get("sample_annotation", ann_token)
                    boxes[ann["instance_token"]] = _box_in_camera(world_nusc, ann_token, ego, cs)
                rects = {tok: _image_rect(box.corners(), intrinsic) for tok, box in boxes.items()}
                for tok, box in boxes.items():
                    corners = box.corners()  # (3, 8) camera frame
                    if corners[2].min() <= 2.0:
                        continue
                    u0, v0, u1, v1, _ = rects[tok]
                    if not (u0 >= 3 and u1 <= width - 3 and v0 >= 3 and v1 <= height - 3):
                        continue
                    # Boxes the pixel grid resolves: an inset corner of a box a few pixels wide can fall
                    # on a neighbour's pixel through rasterisation alone.
                    if u1 - u0 < MIN_BOX_PX or v1 - v0 < MIN_BOX_PX:
                        continue
                    # Occlusion is legitimate, so only boxes no nearer box can hide count: no other box
                    # with a corner nearer than this box's farthest corner overlaps its image rectangle.
                    if any(rects[o][4] < corners[2].max() and _overlap(rects[tok], rects[o]) for o in boxes if o != tok):
                        continue
                    inset = box.center[:, None] + 0.9 * (corners - box.center[:, None])  # 10 % toward the centre
                    uv = view_points(inset, intrinsic, normalize=True)[:2]
                    cols, rows = np.floor(uv[0]).astype(int), np.floor(uv[1]).astype(int)
                    hits += int(np.sum(mask[rows, cols] == index[tok]))
                    total += len(cols)
                    n_boxes += 1
    print(f"{hits}/{total} projected corners of {n_boxes} unoccluded boxes on their own mask; "
          f"JPG vs re-render mean |diff| <= {max(jpg_diffs):.2f}")
    assert n_boxes >= 10, f"only {n_boxes} unoccluded boxes in view; pick other keyframes"
    assert hits >= 0.9 * total, f"{hits}/{total} corners on their own mask"
