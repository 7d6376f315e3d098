"""Sensor simulation: camera rig, ground raster, rendering, ray casting, lidar, visibility."""

from __future__ import annotations

import numpy as np
import pytest
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import view_points
from pyquaternion import Quaternion
from shapely.geometry import LineString, Polygon, box

from tpsdrive.constants import CAMERA_CHANNELS, DETECTION_CLASSES
from tpsdrive.data.world.raycast import (
    BoxArrays,
    box_visibility,
    ray_box_intersections,
    simulate_lidar,
    visible_samples,
    visibility_level,
    visibility_levels,
)
from tpsdrive.data.world.render import (
    CROSSWALK,
    LANE_MARKING,
    OFFROAD,
    ROAD,
    SIDEWALK,
    Conditions,
    rasterize_ground,
    render_camera,
)
from tpsdrive.data.world.sensors import (
    CAMERA_MOUNTS,
    CameraRigConfig,
    LidarConfig,
    camera_rig,
    lidar_mount,
)
from tpsdrive.frames import Pose

CAR = DETECTION_CLASSES.index("car")
CAR_SIZE = (4.5, 1.9, 1.6)


@pytest.fixture(scope="module")
def rig():
    return {s.channel: s for s in camera_rig()}


@pytest.fixture(scope="module")
def ground():
    """A straight road along global x with a centre line at y = 0, grass beyond the sidewalks."""
    layers = [
        (ROAD, box(-200, -6, 200, 6)),
        (SIDEWALK, box(-200, 6, 200, 9)),
        (SIDEWALK, box(-200, -9, 200, -6)),
        (LANE_MARKING, LineString([(-200, 0), (200, 0)]), 0.15),
    ]
    return rasterize_ground(layers, (-200, -80, 200, 80), resolution=0.1)


def cars_ego(ego: Pose, centers_ego) -> BoxArrays:
    """Cars at ego-frame centres (x, y) (resting on the ground), heading along the ego, as GLOBAL boxes."""
    c = np.asarray(centers_ego, dtype=np.float64).reshape(-1, 2)
    m = len(c)
    center = ego.apply(np.column_stack([c, np.full(m, CAR_SIZE[2] / 2)]))
    return BoxArrays(center, np.tile(CAR_SIZE, (m, 1)), np.full(m, ego.yaw), np.full(m, CAR))


# --- Rig ---------------------------------------------------------------------------------


def test_rig_channels_intrinsics_extrinsics():
    specs = camera_rig(CameraRigConfig())
    assert tuple(s.channel for s in specs) == CAMERA_CHANNELS
    for s in specs:
        r = s.sensor_to_ego.rotation
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        k = s.intrinsic
        assert k.shape == (3, 3) and k.dtype == np.float64
        assert (s.width, s.height) == (256, 144)
        assert k[0, 2] == pytest.approx(s.width / 2) and k[1, 2] == pytest.approx(s.height / 2)
        assert k[0, 0] == pytest.approx(k[1, 1])
        (x, y, z), yaw_deg = CAMERA_MOUNTS[s.channel]
        np.testing.assert_allclose(s.sensor_to_ego.translation, [x, y, z])
        yaw = np.deg2rad(yaw_deg)
        np.testing.assert_allclose(r[:, 2], [np.cos(yaw), np.sin(yaw), 0.0], atol=1e-12)  # optical axis
        np.testing.assert_allclose(r[:, 1], [0.0, 0.0, -1.0], atol=1e-12)  # image down = ego down
        np.testing.assert_allclose(r[:, 0], [np.sin(yaw), -np.cos(yaw), 0.0], atol=1e-12)  # image right
    front, back = specs[0], specs[3]
    fov = lambda s: np.rad2deg(2 * np.arctan(s.width / 2 / s.intrinsic[0, 0]))  # noqa: E731
    assert fov(front) == pytest.approx(70.0) and fov(back) == pytest.approx(110.0)
    np.testing.assert_allclose(lidar_mount(LidarConfig()).translation, [0.94, 0.0, 1.84])
    with pytest.raises(ValueError, match="image_width"):
        CameraRigConfig(image_width=0)
    with pytest.raises(ValueError, match="max_range_m"):
        LidarConfig(max_range_m=-1.0)


# --- Ground raster -----------------------------------------------------------------------


def test_ground_raster_orientation_holes_lines_zebra():
    ring = Polygon([(0, 0), (10, 0), (10, 10), (0, 10)], holes=[[(4, 4), (6, 4), (6, 6), (4, 6)]])
    layers = [
        (ROAD, box(-5, -5, 15, 15)),
        (SIDEWALK, ring),  # the hole keeps the road beneath
        (LANE_MARKING, LineString([(-5, -3), (15, -3)]), 0.3),
        (CROSSWALK, box(0, 11, 10, 14)),  # long axis along x: bars alternate along x
    ]
    g = rasterize_ground(layers, (-10, -20, 20, 20), resolution=0.1)
    assert g.labels.shape == (400, 300)
    np.testing.assert_allclose(g.origin_xy, (-9.95, -19.95))
    # Row increases with y, column with x: cell (row, col) centre = origin + (col, row) * res.
    row, col = int(round((2.0 - g.origin_xy[1]) / 0.1)), int(round((8.0 - g.origin_xy[0]) / 0.1))
    assert g.labels[row, col] == SIDEWALK
    assert g.lookup(np.array([[8.0, 2.0]]))[0] == SIDEWALK
    pts = np.array([[5.0, 5.0], [-7.0, 0.0], [0.0, -3.0], [0.0, -3.3], [100.0, 0.0]])
    np.testing.assert_array_equal(g.lookup(pts), [ROAD, OFFROAD, LANE_MARKING, ROAD, OFFROAD])
    # A row asymmetric in y: (x=8, y=-2) is road, (x=8, y=2) sidewalk -> flipping rows would fail.
    assert g.lookup(np.array([[8.0, -2.0]]))[0] == ROAD
    bars = g.lookup_zebra(np.column_stack([np.arange(0.5, 10, 0.5), np.full(19, 12.5)]))
    assert bars.any() and not bars.all()
    assert not g.lookup_zebra(np.array([[2.0, 2.0]])).any()
    with pytest.raises(ValueError, match="line width"):
        rasterize_ground([(LANE_MARKING, LineString([(0, 0), (1, 1)]))], (-1, -1, 2, 2))


# --- Cameras -----------------------------------------------------------------------------


def devkit_project(ego: Pose, spec, center_global, size_lwh, yaw_global, wlh_factor=1.0) -> np.ndarray:
    """The devkit's path (as nuScenes' render code): global box -> ego -> camera -> view_points (2, 9)."""
    b = Box(list(center_global), [size_lwh[1], size_lwh[0], size_lwh[2]], Quaternion(axis=[0, 0, 1], angle=yaw_global))
    b.translate(-ego.translation)
    b.rotate(Quaternion(matrix=ego.rotation).inverse)
    cs = spec.sensor_to_ego  # calibrated_sensor: camera -> ego
    b.translate(-cs.translation)
    b.rotate(Quaternion(matrix=cs.rotation).inverse)
    pts = np.concatenate([b.corners(wlh_factor), b.center[:, None]], axis=1)  # (3, 9)
    assert (pts[2] > 0).all()
    return view_points(pts, spec.intrinsic, normalize=True)[:2]


def test_box_ahead_painted_where_devkit_projects(rig, ground):
    ego = Pose.from_xy_yaw(37.0, -2.0, 0.4)
    boxes = cars_ego(ego, [(1.70 + 10.0, 0.8)])
    spec = rig["CAM_FRONT"]
    rgb, mask = render_camera(spec, ego, ground, boxes, Conditions(), np.random.default_rng(0))
    assert rgb.shape == (144, 256, 3) and rgb.dtype == np.uint8
    assert mask.shape == (144, 256) and mask.dtype == np.int32
    inset = devkit_project(ego, spec, boxes.center[0], boxes.size[0], boxes.yaw[0], wlh_factor=0.8)
    for u, v in inset.T:
        assert mask[int(np.floor(v)), int(np.floor(u))] == 0, (u, v)
    # The painted silhouette's extent equals the projected corners' extent (to a pixel).
    full = devkit_project(ego, spec, boxes.center[0], boxes.size[0], boxes.yaw[0])[:, :8]
    rows, cols = np.nonzero(mask == 0)
    assert abs(cols.min() - full[0].min()) <= 1.0 and abs(cols.max() + 1 - full[0].max()) <= 1.0
    assert abs(rows.min() - full[1].min()) <= 1.0 and abs(rows.max() + 1 - full[1].max()) <= 1.0
    assert set(np.unique(mask)) == {-1, 0}
    # The painted pixels really differ from the empty world there.
    empty, _ = render_camera(spec, ego, ground, None, Conditions(), np.random.default_rng(0))
    diff = np.abs(rgb.astype(int) - empty.astype(int)).sum(-1)
    assert diff[mask == 0].mean() > 30 and diff[mask == -1].max() == 0


def test_box_behind_in_back_camera_only(rig, ground):
    ego = Pose.from_xy_yaw(0.0, 0.0, -1.2)
    boxes = cars_ego(ego, [(-12.0, 0.0)])
    masks = {ch: render_camera(s, ego, ground, boxes, Conditions(), np.random.default_rng(0))[1] for ch, s in rig.items()}
    assert (masks["CAM_BACK"] == 0).sum() > 50
    assert not (masks["CAM_FRONT"] == 0).any()
    assert not (masks["CAM_FRONT_LEFT"] == 0).any() and not (masks["CAM_FRONT_RIGHT"] == 0).any()


def test_near_plane_clipping_box_straddling_camera(rig, ground):
    ego = Pose.from_xy_yaw(5.0, 1.0, 0.0)
    spec = rig["CAM_FRONT"]
    # A low box from 1 m behind the front camera to 3 m ahead of it, below the camera.
    boxes = BoxArrays(ego.apply(np.array([[1.70 + 1.0, 0.0, 0.5]])), np.array([[4.0, 2.0, 1.0]]), [0.0], [CAR])
    rgb, mask = render_camera(spec, ego, ground, boxes, Conditions(), np.random.default_rng(0))
    assert (mask[-1, 100:156] == 0).all()  # the bottom of the image is the box's top face
    assert (mask[0] == -1).all()  # the sky is not
    # A car alongside, on the left, straddling the camera plane: its right face is clipped at
    # the near plane and fills the lower-left of the image; nothing wraps to the right side
    # (vertices behind the camera projected without clipping would land there, mirrored).
    beside = BoxArrays(ego.apply(np.array([[1.70 + 0.5, 2.0, 0.8]])), np.array([CAR_SIZE]), [0.0], [CAR])
    _, mask_beside = render_camera(spec, ego, ground, beside, Conditions(), np.random.default_rng(0))
    assert (mask_beside[70:144, 0:40] == 0).all()
    assert not (mask_beside[:, 128:] == 0).any()


def test_painter_nearer_box_wins(rig, ground):
    ego = Pose.from_xy_yaw(0.0, 0.0, 0.0)
    near_far = cars_ego(ego, [(12.0, 0.0), (22.0, 0.5)])
    bus = BoxArrays(near_far.center + [[0, 0, 0], [0, 0, 0.7]], [CAR_SIZE, (11.0, 2.9, 3.0)], [0.0, 0.0], [CAR, 2])
    spec = rig["CAM_FRONT"]
    _, mask = render_camera(spec, ego, ground, bus, Conditions(), np.random.default_rng(0))
    uv = devkit_project(ego, spec, bus.center[0], bus.size[0], bus.yaw[0], wlh_factor=0.8)
    for u, v in uv.T:
        assert mask[int(v), int(u)] == 0  # the near car covers the bus behind it
    assert (mask == 1).sum() > 100  # the bus shows above and beside it


def test_conditions_visible_and_deterministic(rig, ground):
    ego = Pose.from_xy_yaw(0.0, 0.0, 0.0)
    boxes = cars_ego(ego, [(12.0, 0.0), (25.0, -3.0), (18.0, 3.5)])
    spec = rig["CAM_FRONT"]

    def render(cond, seed):
        return render_camera(spec, ego, ground, boxes, cond, np.random.default_rng(seed))

    day, m_day = render(Conditions("day", "clear"), 0)
    night, m_night = render(Conditions("night", "clear"), 0)
    rain, m_rain = render(Conditions("day", "rain"), 0)
    assert night.mean() < 0.5 * day.mean()
    np.testing.assert_array_equal(m_day, m_night)  # conditions change colours, not geometry
    np.testing.assert_array_equal(m_day, m_rain)
    assert np.abs(rain.astype(int) - day.astype(int)).mean() > 10
    sat = lambda im: (im.max(-1).astype(int) - im.min(-1)).mean()  # noqa: E731
    assert sat(rain) < sat(day)  # desaturated
    assert rain.std() < day.std()  # lower contrast
    # Night: lit boxes fall off with distance (the near car is brighter than the far one).
    assert night[m_night == 0].mean() > night[m_night == 1].mean()
    # Same rng state -> identical image; another seed -> different noise / streaks.
    for cond in (Conditions("day", "clear"), Conditions("night", "rain")):
        a, ma = render(cond, 7)
        b, mb = render(cond, 7)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(ma, mb)
        assert not np.array_equal(a, render(cond, 8)[0])


def test_ground_projection_lane_marking_and_sky(rig, ground):
    ego = Pose.from_xy_yaw(0.0, 0.0, 0.0)
    rgb, _ = render_camera(rig["CAM_FRONT"], ego, ground, None, Conditions(), np.random.default_rng(0))
    rgb = rgb.astype(int)
    # The centre line y = 0 projects to column W / 2 (camera at y = 0): brightest there, asphalt beside.
    lower = rgb[100:144].sum(-1)  # (44, W)
    bright = lower > 3 * 205  # (44, W) the paint (sidewalk concrete is ~175)
    cols = np.arange(256) + 0.5
    centre = (bright * cols).sum(1) / bright.sum(1)
    assert bright.sum(1).min() >= 1 and (np.abs(centre - 128) <= 1.0).all()
    assert not bright[:, :110].any() and not bright[:, 146:].any()
    assert (lower[:, 126:131].max(1) > lower[:, 150] + 3 * 60).all()
    # A transverse white strip 10..11 m ahead of the camera lands on the rows a pinhole predicts.
    strip = rasterize_ground([(ROAD, box(-50, -20, 50, 20)), (LANE_MARKING, box(1.70 + 10, -20, 1.70 + 11, 20))],
                             (-50, -20, 50, 20))
    rgb3, _ = render_camera(rig["CAM_FRONT"], ego, strip, None, Conditions(), np.random.default_rng(0))
    col_sum = rgb3[:, 60:200].astype(int).sum(-1).mean(1)  # (H,)
    fy = rig["CAM_FRONT"].intrinsic[1, 1]
    v_far, v_near = 72 + fy * 1.51 / 11.0, 72 + fy * 1.51 / 10.0  # 97.1, 99.6
    assert (col_sum[int(np.ceil(v_far)) : int(v_near)] > 3 * 200).all()
    assert col_sum[int(v_far) - 2] < 3 * 120 and col_sum[int(v_near) + 2] < 3 * 120
    # Sidewalks at |y| > 6 m, on the correct sides: left part of the image shows y > 0.
    ego_flip = Pose.from_xy_yaw(0.0, 4.0, 0.0)  # 2 m from the left sidewalk, 10 m from the right one
    rgb2, _ = render_camera(rig["CAM_FRONT"], ego_flip, ground, None, Conditions(), np.random.default_rng(0))
    u_left = int(128 - 182.8 * 2.5 / 8.0)  # ray hitting y = 6.5 at 8 m ahead of the camera
    v_row = int(72 + 182.8 * 1.51 / 8.0)
    assert rgb2[v_row, u_left].astype(int).sum() > 3 * 150  # light grey sidewalk
    assert rgb2[v_row, 255 - u_left + 128 - 128].astype(int).sum() < 3 * 120  # asphalt on the right
    # The horizon is the middle row (level camera): sky above is blue, ground below is not.
    assert (rgb[:60, :, 2] > rgb[:60, :, 0] + 20).all()
    assert (rgb[80:, 140, 2] < rgb[80:, 140, 0] + 20).all()


# --- Ray casting -------------------------------------------------------------------------


def test_ray_box_intersections_hand_computed():
    centers = np.array([[5.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    sizes = np.array([[2.0, 2.0, 2.0], [4.0, 2.0, 2.0], [2.0, 2.0, 2.0]])
    yaws = np.array([0.0, np.pi / 4, 0.0])
    origins = np.array([[0, 0, 0], [0, 0, 0], [5, 0, 0], [0, 3, 0], [0, 0, 10], [0, 0, 0]], dtype=float)
    dirs = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 0, -1], [2, 0, 0]], dtype=float)
    t = ray_box_intersections(origins, dirs, centers, sizes, yaws)
    assert t.shape == (6, 3)
    # Ray +x from the origin: axis-aligned box entered at x = 4; the 45 deg box (length 4,
    # width 2) through its long side at 10 - 1 / sin(45 deg); the box at the origin: inside.
    np.testing.assert_allclose(t[0], [4.0, 10.0 - np.sqrt(2.0), 0.0])
    np.testing.assert_allclose(t[1], [np.inf, np.inf, 0.0])  # behind: a miss
    np.testing.assert_allclose(t[2], [0.0, np.inf, np.inf])  # starts inside box 0; parallel miss of box 1
    assert np.isinf(t[3]).all()  # parallel to x, 3 m to the side: misses every box
    np.testing.assert_allclose(t[4], [np.inf, np.inf, 8.0])  # straight down onto the top at z = 2
    np.testing.assert_allclose(t[5], t[0] / 2.0)  # t is in units of |dir|
    # A ray grazing just outside the rotated box's corner misses; just inside hits.
    corner_x = 10.0 + 2.0 * np.cos(np.pi / 4) + 1.0 * np.sin(np.pi / 4)  # the +x-most corner, at y = 2 cos - 1 sin
    corner_y = 2.0 * np.sin(np.pi / 4) - 1.0 * np.cos(np.pi / 4)
    hit = ray_box_intersections(np.array([[corner_x - 1e-3, -20, 0], [corner_x + 1e-3, -20, 0]]),
                                np.array([[0, 1.0, 0], [0, 1.0, 0]]), centers[1:2], sizes[1:2], yaws[1:2])
    assert np.isfinite(hit[0, 0]) and hit[0, 0] == pytest.approx(20 + corner_y, abs=0.01) and np.isinf(hit[1, 0])


def test_lidar_empty_world_ground_only():
    cfg = LidarConfig()
    ego = Pose.from_xy_yaw(12.0, -3.0, 0.8)
    points, hits = simulate_lidar(ego.compose(lidar_mount(cfg)), None, cfg)
    assert points.dtype == np.float32 and points.shape[1] == 5 and hits.shape == (0,)
    np.testing.assert_allclose(points[:, 2], -1.84, atol=1e-4)
    rng_xy = np.linalg.norm(points[:, :3], axis=1)
    assert rng_xy.max() <= cfg.max_range_m + 1e-4
    elev = np.linspace(-30, 10, 32)
    reachable = elev < 0
    reachable &= 1.84 / np.sin(np.deg2rad(-np.minimum(elev, -1e-9))) <= cfg.max_range_m
    assert len(points) == reachable.sum() * cfg.num_azimuth
    assert set(np.unique(points[:, 4]).astype(int)) == set(np.flatnonzero(reachable))
    assert (points[:, 3] >= 0).all() and (points[:, 3] <= 255).all()


def test_lidar_hits_first_box_and_nearer_gets_more():
    cfg = LidarConfig()
    ego = Pose.from_xy_yaw(-4.0, 7.0, 2.5)
    l2g = ego.compose(lidar_mount(cfg))
    counts = []
    for dist in (8.0, 15.0, 30.0):
        boxes = cars_ego(ego, [(0.94 + dist, 2.0)])
        points, hits = simulate_lidar(l2g, boxes, cfg)
        counts.append(int(hits[0]))
        # Every point counted for the box lies on it (global frame).
        local = ego.inverse().apply(l2g.apply(points[:, :3].astype(np.float64)))
        rel = local - np.array([0.94 + dist, 2.0, 0.8])
        on_box = (np.abs(rel) <= np.array(CAR_SIZE) / 2 + 1e-3).all(axis=1)
        assert on_box.sum() == hits[0]
    assert counts[0] > counts[1] > counts[2] > 0
    # Two boxes on one line: the far one is hidden (hits count FIRST hits only).
    boxes = cars_ego(ego, [(0.94 + 10.0, 0.0), (0.94 + 20.0, 0.0)])
    _, hits = simulate_lidar(l2g, boxes, cfg)
    assert hits[0] > 0 and hits[1] < 0.2 * hits[0]


def test_visibility_occluded_box():
    specs = camera_rig()
    ego = Pose.from_xy_yaw(3.0, -8.0, 0.3)
    boxes = cars_ego(ego, [(12.0, 0.0), (22.0, 0.0), (10.0, 9.0)])
    vis = box_visibility(specs, ego, boxes)
    assert vis.shape == (3,)
    assert vis[0] > 0.8  # occluder
    assert vis[1] < 0.4  # occluded, same line of sight
    assert vis[2] > 0.8  # alone, to the front-left
    # Without the occluder the far box is fully visible.
    alone = box_visibility(specs, ego, BoxArrays(boxes.center[1:2], boxes.size[1:2], boxes.yaw[1:2], [CAR]))
    assert alone[0] > 0.8
    np.testing.assert_array_equal(visibility_levels(vis), [visibility_level(f) for f in vis])
    assert visibility_level(vis[0]) == 4 and visibility_level(vis[1]) == 1
    # Self-occlusion: of a lone car ahead (camera tops below its roof) only the rear face
    # (samples 9..17, +-x faces first) faces the rig, and all of it is seen.
    seen, facing = visible_samples(specs, ego, BoxArrays(boxes.center[:1], boxes.size[:1], boxes.yaw[:1], [CAR]))
    expected = np.zeros(45, bool)
    expected[9:18] = True
    np.testing.assert_array_equal(facing[0], expected)
    np.testing.assert_array_equal(seen[0], expected)


def test_visibility_level_bins():
    assert [visibility_level(f) for f in (0.0, 0.39, 0.4, 0.59, 0.6, 0.79, 0.8, 1.0)] == [1, 1, 2, 2, 3, 3, 4, 4]
    np.testing.assert_array_equal(visibility_levels(np.array([0.0, 0.4, 0.6, 0.8, 1.0])), [1, 2, 3, 4, 4])
