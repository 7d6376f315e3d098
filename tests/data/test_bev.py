"""Raster BEV source (privileged, simulated perception): grid convention, rasterization, noise model."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from synthetic_sample import make_boxes, make_vector_map, random_boxes
from tpsdrive.constants import DETECTION_CLASSES
from tpsdrive.data.bev import (
    ATTRIBUTE_CHANNELS,
    CHANNEL_INDEX,
    CHANNELS,
    FALSE_POSITIVE_SIZES,
    MAP_CHANNELS,
    OCCUPANCY_CHANNELS,
    BEVGridConfig,
    BEVSource,
    PerceptionNoiseConfig,
    RasterBEVSource,
    cell_to_xy,
    occupancy_fraction,
    simulate_detections,
    xy_to_cell,
)
from tpsdrive.types import Boxes, VectorMap

GRID = BEVGridConfig()
OFF = PerceptionNoiseConfig(enabled=False)


def one_box(x, y, yaw, length, width, height, cls="car", z=None, velocity=(0.0, 0.0), visibility=4) -> Boxes:
    z = height / 2.0 if z is None else z
    return Boxes(
        np.array([[x, y, z]], dtype=np.float64), np.array([[length, width, height]], dtype=np.float64),
        np.array([yaw], dtype=np.float64), np.array([velocity], dtype=np.float64),
        np.array([DETECTION_CLASSES.index(cls)]), np.array([visibility]), np.array([10]), ["a"], [""],
    )


def occupied(bev: np.ndarray, cls: str) -> set[tuple[int, int]]:
    rows, cols = np.nonzero(bev[CHANNEL_INDEX[f"occ_{cls}"]] > 0.5)
    return set(zip(rows.tolist(), cols.tolist()))


# --- grid ---------------------------------------------------------------------------------------


def test_grid_defaults_and_validation():
    assert GRID.shape == (200, 200)
    assert BEVGridConfig(x_extent_m=25.6, y_extent_m=12.8, resolution_m=0.8).shape == (64, 32)
    with pytest.raises(ValueError, match="resolution_m"):
        BEVGridConfig(resolution_m=0.5)  # 102.4 / 0.5 is not an integer
    with pytest.raises(ValueError, match="resolution_m"):
        BEVGridConfig(resolution_m=0.0)


def test_cell_xy_hand_computed():
    half = GRID.resolution_m / 2.0  # 0.256
    row, col = xy_to_cell(np.array([51.2 - half, 51.2 - half]), GRID)  # front-left corner cell's centre
    assert (row, col) == pytest.approx((0.0, 0.0))
    row, col = xy_to_cell(np.array([-51.2 + half, -51.2 + half]), GRID)  # back-right corner cell's centre
    assert (row, col) == pytest.approx((199.0, 199.0))
    row, col = xy_to_cell(np.array([0.0, 0.0]), GRID)  # ego origin: corner of cells 99 / 100
    assert (row, col) == pytest.approx((99.5, 99.5))
    row, col = xy_to_cell(np.array([10.0, 0.0]), GRID)  # forward is up: smaller row, same col
    assert row < 99.5 and col == pytest.approx(99.5)
    row, col = xy_to_cell(np.array([0.0, 10.0]), GRID)  # left is left: smaller col
    assert col < 99.5 and row == pytest.approx(99.5)
    assert cell_to_xy(0, 0, GRID) == pytest.approx([51.2 - half, 51.2 - half])
    assert cell_to_xy(199, 0, GRID) == pytest.approx([-51.2 + half, 51.2 - half])


def test_cell_xy_round_trip():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-60, 60, (1000, 2))
    row, col = xy_to_cell(xy, GRID)
    assert row.shape == col.shape == (1000,)
    np.testing.assert_allclose(cell_to_xy(row, col, GRID), xy, atol=1e-9)
    rc = rng.uniform(-5, 205, (50, 2))
    back = xy_to_cell(cell_to_xy(rc[:, 0], rc[:, 1], GRID), GRID)
    np.testing.assert_allclose(np.stack(back, axis=-1), rc, atol=1e-9)


# --- rasterization ------------------------------------------------------------------------------


def test_interface_and_layout():
    src = RasterBEVSource(noise=OFF)
    assert isinstance(src, BEVSource)
    assert src.channel_names == CHANNELS == MAP_CHANNELS + OCCUPANCY_CHANNELS + ATTRIBUTE_CHANNELS
    assert len(CHANNELS) == 7 + 10 + 5
    bev = src.render(make_vector_map(), Boxes.empty(), np.random.default_rng(0))
    assert bev.shape == (len(CHANNELS), 200, 200) and bev.dtype == np.float32


def test_render_sees_only_the_present():
    params = list(inspect.signature(RasterBEVSource.render).parameters)
    assert params == ["self", "vector_map", "boxes", "rng"]
    assert list(inspect.signature(BEVSource.render).parameters) == params


def test_car_box_occupies_expected_cells():
    # car at (10, -5), yaw 0, 4.5 x 1.9 m: x in [7.75, 12.25], y in [-5.95, -4.05].
    # rows: (51.2 - 12.25) / 0.512 = 76.07 -> cell 76 ... (51.2 - 7.75) / 0.512 = 84.86 -> cell 84
    # cols: (51.2 + 4.05) / 0.512 = 107.91 -> cell 107 ... (51.2 + 5.95) / 0.512 = 111.62 -> cell 111
    # i.e. exactly the cells the footprint overlaps.
    car = one_box(10.0, -5.0, 0.0, 4.5, 1.9, 1.6)
    bev = RasterBEVSource(noise=OFF).render(VectorMap(), car, np.random.default_rng(0))
    expected = {(r, c) for r in range(76, 85) for c in range(107, 112)}
    assert occupied(bev, "car") == expected
    for cls in DETECTION_CLASSES[1:]:
        assert not occupied(bev, cls)
    assert not bev[: len(MAP_CHANNELS)].any()


def test_small_objects_occupy_a_cell():
    bev = RasterBEVSource(noise=OFF).render(
        VectorMap(), one_box(3.1, 2.2, 0.4, 0.3, 0.3, 0.8, cls="traffic_cone"), np.random.default_rng(0)
    )
    cells = occupied(bev, "traffic_cone")
    assert 1 <= len(cells) <= 4
    row, col = xy_to_cell(np.array([3.1, 2.2]), GRID)
    assert (int(np.floor(row + 0.5)), int(np.floor(col + 0.5))) in cells


def test_attribute_channels_hold_box_values():
    box = one_box(-8.0, 6.0, 0.3, 4.5, 1.9, 1.6, z=0.8, velocity=(3.0, -2.0))
    bev = RasterBEVSource(noise=OFF).render(VectorMap(), box, np.random.default_rng(0))
    mask = bev[CHANNEL_INDEX["occ_car"]] > 0.5
    assert mask.sum() > 20
    expected = {"vx": 0.3, "vy": -0.2, "heading_sin": np.sin(0.3), "heading_cos": np.cos(0.3), "height": 0.4}
    for name, value in expected.items():
        ch = bev[CHANNEL_INDEX[name]]
        np.testing.assert_allclose(ch[mask], value, rtol=1e-6, err_msg=name)
        assert not ch[~mask].any(), name


def test_map_layers_drawn_where_the_map_is():
    vm = make_vector_map()
    bev = RasterBEVSource(noise=OFF).render(vm, Boxes.empty(), np.random.default_rng(0))
    for name in MAP_CHANNELS:
        assert bev[CHANNEL_INDEX[name]].any(), name
    da = bev[CHANNEL_INDEX["drivable_area"]]
    on_road = xy_to_cell(np.array([[30.0, 0.0], [0.0, 0.0]]), GRID)
    off_road = xy_to_cell(np.array([[-30.0, 30.0]]), GRID)
    for r, c in zip(*on_road):
        assert da[int(r + 0.5), int(c + 0.5)] == 1.0
    for r, c in zip(*off_road):
        assert da[int(r + 0.5), int(c + 0.5)] == 0.0
    # lane centre lines are ~1 px wide: a cross-section of the x-road hits each of its 4 lanes in 1-2 cells
    lane_col = bev[CHANNEL_INDEX["lane"]][int(xy_to_cell(np.array([-30.0, 0.0]), GRID)[0])]
    assert 4 <= lane_col.sum() <= 8


def test_boxes_off_grid_are_ignored():
    boxes = make_boxes([("car", 80.0, 0.0, 0.0), ("bus", 0.0, -70.0, 1.0)])
    bev = RasterBEVSource(noise=OFF).render(VectorMap(), boxes, np.random.default_rng(0))
    assert not bev.any()


# --- noise model --------------------------------------------------------------------------------


def test_noise_off_ignores_rng():
    vm, boxes = make_vector_map(), random_boxes(40, np.random.default_rng(2))
    src = RasterBEVSource(noise=OFF)
    a = src.render(vm, boxes, np.random.default_rng(0))
    b = src.render(vm, boxes, np.random.default_rng(123))
    np.testing.assert_array_equal(a, b)


def test_noise_on_is_seeded():
    vm, boxes = make_vector_map(), random_boxes(40, np.random.default_rng(2))
    src = RasterBEVSource()  # noise on by default
    assert src.noise.enabled
    a = src.render(vm, boxes, np.random.default_rng(7))
    b = src.render(vm, boxes, np.random.default_rng(7))
    c = src.render(vm, boxes, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    # the noise is more than feature noise: the occupancy itself changes between seeds
    occ = slice(len(MAP_CHANNELS), len(MAP_CHANNELS) + len(OCCUPANCY_CHANNELS))
    assert not np.array_equal(a[occ] > 0.5, c[occ] > 0.5)


def test_miss_probability_one_removes_all_boxes():
    noise = PerceptionNoiseConfig(miss_prob_by_visibility=(1.0,) * 5, false_positive_rate=0.0, feature_noise_std=0.0)
    boxes = random_boxes(50, np.random.default_rng(3))
    bev = RasterBEVSource(noise=noise).render(make_vector_map(), boxes, np.random.default_rng(0))
    assert not bev[len(MAP_CHANNELS) :].any()
    assert bev[CHANNEL_INDEX["drivable_area"]].any()


def test_miss_probability_formula():
    noise = PerceptionNoiseConfig()
    # (class, x, y, yaw, vx, vy, visibility)
    boxes = make_boxes([("car", 10.0, 0, 0, 0, 0, 4), ("car", 10.0, 0, 0, 0, 0, 1), ("car", 50.0, 0, 0, 0, 0, 1)])
    p = noise.miss_probability(boxes)
    base = noise.miss_prob_by_visibility
    assert p == pytest.approx([base[4], base[1], base[1] + noise.miss_prob_per_m * (50.0 - noise.miss_free_range_m)])
    assert p[0] < p[1] < p[2]


def test_false_positives_on_drivable_area():
    noise = PerceptionNoiseConfig(miss_prob_by_visibility=(1.0,) * 5, false_positive_rate=30.0, feature_noise_std=0.0)
    src = RasterBEVSource(noise=noise)
    bev = src.render(make_vector_map(), random_boxes(10, np.random.default_rng(3)), np.random.default_rng(0))
    occ_any = (bev[len(MAP_CHANNELS) : len(MAP_CHANNELS) + len(OCCUPANCY_CHANNELS)] > 0.5).any(axis=0)
    assert occ_any.sum() > 0
    da = bev[CHANNEL_INDEX["drivable_area"]] > 0.5
    assert (occ_any & da).sum() / occ_any.sum() > 0.7  # centres on the road; footprints may stick out
    fp = simulate_detections(Boxes.empty(), noise, np.random.default_rng(1), np.zeros((1, 2)))
    assert len(fp) > 0 and set(fp.instance_tokens) == {"false_positive"}
    assert {DETECTION_CLASSES[k] for k in fp.class_index} <= set(FALSE_POSITIVE_SIZES)
    assert set(FALSE_POSITIVE_SIZES) == {"car", "truck", "bus", "pedestrian", "motorcycle", "bicycle"}


def test_jitter_moves_boxes():
    noise = PerceptionNoiseConfig(miss_prob_by_visibility=(0.0,) * 5, miss_prob_per_m=0.0, false_positive_rate=0.0)
    boxes = random_boxes(30, np.random.default_rng(4))
    seen = simulate_detections(boxes, noise, np.random.default_rng(0))
    assert len(seen) == len(boxes)
    dxy = seen.center[:, :2] - boxes.center[:, :2]
    assert 0.1 < dxy.std() < 0.5  # position_std_m = 0.25
    assert not np.allclose(seen.size, boxes.size) and not np.allclose(seen.velocity, boxes.velocity)
    assert simulate_detections(boxes, OFF, np.random.default_rng(0)) is boxes


def test_lane_divider_dropout():
    vm = make_vector_map()
    full = RasterBEVSource(noise=OFF).render(vm, Boxes.empty(), np.random.default_rng(0))[CHANNEL_INDEX["lane_divider"]]
    all_gone = PerceptionNoiseConfig(lane_divider_dropout_prob=1.0, feature_noise_std=0.0, false_positive_rate=0.0)
    gone = RasterBEVSource(noise=all_gone).render(vm, Boxes.empty(), np.random.default_rng(0))
    assert full.sum() > 0 and gone[CHANNEL_INDEX["lane_divider"]].sum() == 0
    assert gone[CHANNEL_INDEX["road_divider"]].sum() > 0  # only lane dividers drop out
    some = PerceptionNoiseConfig(lane_divider_dropout_prob=0.3, feature_noise_std=0.0, false_positive_rate=0.0)
    part = RasterBEVSource(noise=some).render(vm, Boxes.empty(), np.random.default_rng(0))
    part = part[CHANNEL_INDEX["lane_divider"]]
    assert 0 < part.sum() < full.sum()
    assert not (part > full).any()


def test_static_background_dominates():
    vm, boxes = make_vector_map(), random_boxes(40, np.random.default_rng(5))  # a busy intersection
    for noise in (OFF, PerceptionNoiseConfig()):
        bev = RasterBEVSource(noise=noise).render(vm, boxes, np.random.default_rng(0))
        map_frac, occ_frac = occupancy_fraction(bev)
        assert map_frac > 2 * occ_frac > 0, (noise.enabled, map_frac, occ_frac)
        nonzero_map = (np.abs(bev[: len(MAP_CHANNELS)]) > 0.5).sum()
        nonzero_dyn = (np.abs(bev[len(MAP_CHANNELS) :]) > 0.5).sum()
        assert nonzero_map > nonzero_dyn


def test_noise_config_validation():
    with pytest.raises(ValueError, match="miss_prob_by_visibility"):
        PerceptionNoiseConfig(miss_prob_by_visibility=(0.1, 0.2))
    with pytest.raises(ValueError, match="lane_divider_dropout_prob"):
        PerceptionNoiseConfig(lane_divider_dropout_prob=1.5)
    with pytest.raises(ValueError, match="position_std_m"):
        PerceptionNoiseConfig(position_std_m=-1.0)
