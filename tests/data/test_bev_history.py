"""Temporal BEV (bev.history): the warp, the ego footprint, the reader's history channels, the config plumbing.

Warp expectations are worked out by hand from the grid convention in tpsdrive.data.bev (cell (i, j)'s
centre at x = x_extent - (i + 0.5) * res, y = y_extent - (j + 0.5) * res). Reader tests use the
hand-built real-layout dataset (tests/fixtures/real_layout.py; 12 keyframes, one scene).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from fixtures import real_layout as W
from tpsdrive.config import BEVConfig, ConfigError, TPSDriveConfig, load_config, to_dict
from tpsdrive.data.bev import (
    CHANNEL_INDEX,
    CHANNELS,
    OCCUPANCY_CHANNELS,
    BEVGridConfig,
    BEVHistoryConfig,
    PerceptionNoiseConfig,
    RasterBEVSource,
    TemporalBEVSource,
    ego_footprint_raster,
    ego_motion_planes,
    warp_to_current,
)
from tpsdrive.data.datasets import make_bev_source
from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.frames import Pose
from tpsdrive.types import Boxes, VectorMap

GRID = BEVGridConfig(x_extent_m=10.0, y_extent_m=10.0, resolution_m=1.0)  # 20 x 20 cells of 1 m
OFF = PerceptionNoiseConfig(enabled=False)
HIST = BEVHistoryConfig(enabled=True, offsets_keyframes=(1, 2), channels=("occupancy",), ego_footprint=True)
N_OCC = len(OCCUPANCY_CHANNELS)


def car(x: float, y: float, size: float) -> Boxes:
    return Boxes(np.array([[x, y, 0.8]]), np.array([[size, size, 1.6]]), np.zeros(1), np.zeros((1, 2)),
                 np.array([0]), np.array([4]), np.array([10]), ["c"], [""])


def past_occ_car(x: float, y: float, size: float) -> np.ndarray:
    return RasterBEVSource(grid=GRID, noise=OFF).render(VectorMap(), car(x, y, size), np.random.default_rng(0))


def cells(mask: np.ndarray) -> set[tuple[int, int]]:
    return {(int(r), int(c)) for r, c in zip(*np.nonzero(mask > 0.5))}


# --- (a) the warp, by hand ---

def test_single_cell_box_moves_to_the_hand_computed_cell():
    # past frame: a 0.8 m box at (4.5, 2.5) = centre of cell (10 - 4.5 - 0.5, 10 - 2.5 - 0.5) = (5, 7)
    past = past_occ_car(4.5, 2.5, 0.8)
    assert cells(past[CHANNEL_INDEX["occ_car"]]) == {(5, 7)}
    source = TemporalBEVSource(RasterBEVSource(grid=GRID, noise=OFF), BEVHistoryConfig(enabled=True, offsets_keyframes=(1,)))
    hist_car = source.channel_names.index("hist1_occ_car")
    # the ego drove 3 m forward: the past ego origin is at (-3, 0) of the current frame, so the box is at
    # (1.5, 2.5) now -> cell (10 - 1.5 - 0.5, 7) = (8, 7)
    bev = source.stack(np.zeros_like(past), [(past, Pose.from_xy_yaw(-3.0, 0.0, 0.0))])
    assert bev.shape == (len(source.channel_names), 20, 20) == (22 + N_OCC + 1, 20, 20)
    assert cells(bev[hist_car]) == {(8, 7)}
    assert cells(bev[22:22 + N_OCC].max(axis=0)) == {(8, 7)}  # only the car's class channel
    # the ego turned: past x axis = current y axis (yaw +90 deg): (4.5, 2.5) -> (-2.5, 4.5) -> cell (12, 5)
    bev = source.stack(np.zeros_like(past), [(past, Pose.from_xy_yaw(0.0, 0.0, math.pi / 2))])
    assert cells(bev[hist_car]) == {(12, 5)}
    # ego footprint of the translation case: box centre 0.5 m ahead of (-3, 0), 4.084 x 1.85 m ->
    # x in [-4.542, -0.458] -> rows 10..14; y in [-0.925, 0.925] -> cols 9..10
    bev = source.stack(np.zeros_like(past), [(past, Pose.from_xy_yaw(-3.0, 0.0, 0.0))])
    assert cells(bev[source.channel_names.index("hist1_ego")]) == {(r, c) for r in range(10, 15) for c in (9, 10)}


def test_general_pose_moves_a_box_within_half_a_cell_diagonal():
    past = past_occ_car(4.5, 2.5, 2.8)[CHANNEL_INDEX["occ_car"]][None]  # 3 x 3 cells around (5, 7)
    assert len(cells(past[0])) == 9
    pose = Pose.from_xy_yaw(2.0, -1.0, math.radians(30.0))
    warped = warp_to_current(past, pose, GRID)[0]
    centre_now = pose.apply(np.array([[4.5, 2.5]]))[0]
    r, c = (10.0 - centre_now[0]) - 0.5, (10.0 - centre_now[1]) - 0.5
    assert (int(np.floor(r + 0.5)), int(np.floor(c + 0.5))) in cells(warped)
    for i, j in cells(warped):  # every warped cell centre lies in the moved box, up to half a cell diagonal
        xy_now = np.array([10.0 - (i + 0.5), 10.0 - (j + 0.5)])
        local = pose.inverse().apply(xy_now[None])[0] - np.array([4.5, 2.5])
        assert np.abs(local).max() <= 1.5 + math.sqrt(0.5) + 1e-9
    assert 6 <= len(cells(warped)) <= 12


def test_cells_the_past_grid_did_not_cover_read_zero():
    past = np.ones((1, 20, 20), dtype=np.float32)
    warped = warp_to_current(past, Pose.from_xy_yaw(-3.0, 0.0, 0.0), GRID)[0]  # drove 3 m forward
    assert warped[:3].sum() == 0 and (warped[3:] == 1).all()  # the 3 front rows were beyond the past grid
    with pytest.raises(ValueError, match="expected"):
        warp_to_current(np.ones((1, 10, 20)), Pose.from_xy_yaw(0, 0, 0), GRID)


def test_ego_footprint_at_the_present_pose():
    # identity: x in [-1.542, 2.542] -> rows 7..11 (row 11.04 -> cell 11), y +-0.925 -> cols 9..10
    assert cells(ego_footprint_raster(Pose.from_xy_yaw(0.0, 0.0, 0.0), GRID)) == {(r, c) for r in range(7, 12) for c in (9, 10)}


def test_ego_motion_planes_by_hand():
    # the ego drove 4 m forward, 0.5 m left and turned +0.1 rad in one keyframe (0.5 s): its past origin sits
    # at (-4, -0.5) rotated into the current frame, its past heading at -0.1 rad
    now = Pose.from_xy_yaw(4.0, 0.5, 0.1)
    rel = now.inverse()  # ego(t - h) -> ego(t), the past pose being the origin
    planes = ego_motion_planes(rel, 1, GRID)
    assert planes.shape == (3, *GRID.shape) and planes.dtype == np.float32
    c, s = math.cos(0.1), math.sin(0.1)
    vx, vy = (c * 4.0 + s * 0.5) / 0.5 / 10, (-s * 4.0 + c * 0.5) / 0.5 / 10  # R(-0.1) @ (4, 0.5), / 0.5 s / 10
    np.testing.assert_allclose(planes[:, 3, 7], [vx, vy, 0.1 / 0.5], rtol=1e-5)
    assert (planes == planes[:, :1, :1]).all()  # constant planes
    np.testing.assert_allclose(ego_motion_planes(rel, 2, GRID)[:, 0, 0], [vx / 2, vy / 2, 0.1], rtol=1e-5)
    nan = Pose(np.eye(3), np.array([np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="non-finite ego motion"):
        ego_motion_planes(nan, 1, GRID)


# --- config ---

def test_history_config_errors_are_one_line():
    for kwargs, match in (
        (dict(offsets_keyframes=(0,)), "offsets=.*>= 1"),
        (dict(offsets_keyframes=(1, 1)), "distinct"),
        (dict(channels=("vx",)), "vectors in the past ego frame"),
        (dict(channels=("nope",)), "neither channel names nor groups"),
        (dict(channels=("occupancy", "occ_car")), "each channel once"),
        (dict(missing="last"), "missing"),
    ):
        with pytest.raises(ValueError, match=match) as e:
            BEVHistoryConfig(enabled=True, **kwargs)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="history.enabled is False"):
        TemporalBEVSource(RasterBEVSource(grid=GRID), BEVHistoryConfig())


@pytest.mark.parametrize("preset", ["demo", "learn", "ablation", "paper"])
def test_every_preset_has_history_and_derives_the_channel_count(preset):
    cfg = load_config(f"configs/{preset}.yaml")
    assert cfg.bev.history.enabled
    names = make_bev_source(cfg.bev).channel_names
    assert names == cfg.bev.channel_names and names[:22] == CHANNELS
    planes = 3 if preset in ("learn", "ablation") else 0  # learn.yaml (and ablation.yaml on it) add the ego-motion planes
    assert cfg.detector.in_channels == cfg.tokenizer.in_channels == len(names) == 22 + 2 * (N_OCC + 1 + planes)
    assert "hist1_occ_car" in names and "hist2_ego" in names
    # (learn.yaml's L_rec weights name history channels: off, they would match nothing, a config error)
    off = load_config(f"configs/{preset}.yaml", ["bev.history.enabled=false", "stage1.rec_channel_weights={}"])
    assert off.detector.in_channels == off.tokenizer.in_channels == 22
    with pytest.raises(ConfigError, match=f"tokenizer.in_channels=30 differs from the BEV's {len(names)} channels"):
        load_config(f"configs/{preset}.yaml", ["tokenizer.in_channels=30"])


def test_history_changes_the_sft_cache_key_and_old_run_configs_read_without_history():
    on = load_config("configs/demo.yaml")
    off = load_config("configs/demo.yaml", ["bev.history.enabled=false"])
    assert to_dict(on.bev)["history"]["enabled"] and to_dict(on.bev) != to_dict(off.bev)
    saved = to_dict(TPSDriveConfig().bev)
    del saved["history"]  # a run config written before bev.history existed
    from tpsdrive.config import build

    assert not build(BEVConfig, saved).history.enabled


def test_detector_and_tokenizer_run_on_the_wider_bev():
    from tpsdrive.perception.centerpoint import CenterPointHead
    from tpsdrive.tokenizer.model import AgentCentricTokenizer

    cfg = load_config("configs/demo.yaml")
    torch.manual_seed(0)
    bev = torch.rand(1, len(cfg.bev.channel_names), *cfg.bev.grid.shape)  # (1, 44, 100, 100)
    out = CenterPointHead(cfg.detector).eval()(bev)
    assert all(torch.isfinite(v).all() for v in out.values())
    tok = AgentCentricTokenizer(cfg.tokenizer).eval()
    with torch.no_grad():
        dec = tok.decode(tok.encode(bev, levels=1), levels=1)
    assert dec.shape == bev.shape


# --- the reader ---

@pytest.fixture(scope="module")
def root(tmp_path_factory):
    return W.build_real_layout(tmp_path_factory.mktemp("nusc_hist"))


READER_GRID = BEVGridConfig(x_extent_m=40.0, y_extent_m=40.0, resolution_m=1.0)  # holds the fixture's agents


def temporal(noise: PerceptionNoiseConfig = PerceptionNoiseConfig(), **kw) -> TemporalBEVSource:
    hist = BEVHistoryConfig(**{**dict(enabled=True, offsets_keyframes=(1, 2)), **kw})
    return TemporalBEVSource(RasterBEVSource(grid=READER_GRID, noise=noise), hist)


def test_history_off_is_bit_identical_and_the_current_block_too(root):
    plain = RasterBEVSource(grid=READER_GRID)
    assert isinstance(make_bev_source(BEVConfig(grid=READER_GRID)), RasterBEVSource)
    r_plain = NuScenesReader(root, W.VERSION, bev_source=plain, seed=3)
    r_off = NuScenesReader(root, W.VERSION, bev_source=make_bev_source(BEVConfig(grid=READER_GRID)), seed=3)
    r_hist = NuScenesReader(root, W.VERSION, bev_source=temporal(), seed=3)
    for k in (0, 5):
        base = r_plain[k][0].bev
        np.testing.assert_array_equal(r_off[k][0].bev, base)
        np.testing.assert_array_equal(r_hist[k][0].bev[:22], base)


def test_history_is_the_past_keyframes_own_bev_warped(root):
    src = temporal()  # noise on: each keyframe's own rng
    r = NuScenesReader(root, W.VERSION, bev_source=src, seed=3)
    names = src.channel_names
    k = 6
    bev = r[k][0].bev
    poses = r._scenes[0].ego_poses
    for h in (1, 2):
        past = r[k - h][0].bev[:22]  # the BEV the reader returns at t - h
        rel = poses[k].inverse().compose(poses[k - h])
        block = [names.index(f"hist{h}_{n}") for n in OCCUPANCY_CHANNELS]
        expected = warp_to_current(past[[CHANNEL_INDEX[n] for n in OCCUPANCY_CHANNELS]], rel, READER_GRID)
        assert expected.any()  # agents in view at t - h
        np.testing.assert_array_equal(bev[block], expected)
        np.testing.assert_array_equal(bev[names.index(f"hist{h}_ego")], ego_footprint_raster(rel, READER_GRID))
    # the reader's render cache does not change what it returns: a fresh reader read in order agrees
    fresh = NuScenesReader(root, W.VERSION, bev_source=src, seed=3)
    in_order = [fresh[i][0].bev for i in range(k + 1)]
    np.testing.assert_array_equal(in_order[k], bev)
    np.testing.assert_array_equal(in_order[k - 1], r[k - 1][0].bev)
    # the ego drives ~2.5 m per keyframe on the straight: the footprints sit behind the present one
    rows = [np.nonzero(bev[names.index(f"hist{h}_ego")].any(axis=1))[0].mean() for h in (1, 2)]
    now = np.nonzero(ego_footprint_raster(Pose.from_xy_yaw(0, 0, 0), READER_GRID).any(axis=1))[0].mean()
    assert now < rows[0] < rows[1] and rows[1] - now == pytest.approx(5.0, abs=1.0)


def _move(root: str, table: str, token: str, dx: float) -> None:
    W.edit_table(root, table, lambda recs: W.record(recs, token)["translation"].__setitem__(
        0, W.record(recs, token)["translation"][0] + dx))


def test_history_uses_nothing_after_t(tmp_path):
    root = W.build_real_layout(tmp_path / "nusc")
    src = temporal()
    k = 4

    def bev():
        return NuScenesReader(root, W.VERSION, bev_source=src)[k][0].bev

    base = bev()
    _move(root, "sample_annotation", f"ann-inst-car-{k + 1:02d}", 2.0)  # a future annotation
    _move(root, "ego_pose", f"ep-LIDAR_TOP-{k + 1:02d}", 1.0)  # a future ego pose
    np.testing.assert_array_equal(bev(), base)
    _move(root, "ego_pose", f"ep-LIDAR_TOP-{k - 1:02d}", 1.0)  # a past ego pose moves the history
    moved = bev()
    np.testing.assert_array_equal(moved[:22], base[:22])
    assert not np.array_equal(moved[22:], base[22:])


def test_reader_ego_motion_planes_follow_the_fixture_poses(root):
    src = temporal(ego_motion=True)
    names = src.channel_names
    assert names[-3:] == ("hist2_ego_vx", "hist2_ego_vy", "hist2_ego_yaw_rate")
    assert len(names) == 22 + 2 * (N_OCC + 1 + 3)
    r = NuScenesReader(root, W.VERSION, bev_source=src, seed=3)
    poses = r._scenes[0].ego_poses
    k = 6
    bev = r[k][0].bev
    for h in (1, 2):
        moved = poses[k - h].inverse().compose(poses[k]).translation  # ego(t) in the frame of ego(t - h)
        got = bev[names.index(f"hist{h}_ego_vx")]
        assert got.min() == got.max() == pytest.approx(moved[0] / (0.5 * h) / 10, rel=1e-4)
        assert 0.3 < got.max() < 0.7  # the fixture's ego drives ~5 m/s on the straight
    start = r[0][0].bev  # scene start: no keyframe t - h, the planes read 0 (no motion)
    assert not start[[names.index(f"hist{h}_ego_{q}") for h in (1, 2) for q in ("vx", "vy", "yaw_rate")]].any()


@pytest.mark.parametrize("missing", ["zeros", "current"])
def test_scene_start(root, missing):
    src = temporal(missing=missing)
    r = NuScenesReader(root, W.VERSION, bev_source=src)
    names = src.channel_names
    occ = [CHANNEL_INDEX[n] for n in OCCUPANCY_CHANNELS]
    still = ego_footprint_raster(Pose.from_xy_yaw(0.0, 0.0, 0.0), READER_GRID)
    for k, missing_offsets in ((0, (1, 2)), (1, (2,))):
        bev = r[k][0].bev
        for h in missing_offsets:
            block = bev[[names.index(f"hist{h}_{n}") for n in OCCUPANCY_CHANNELS]]
            ego = bev[names.index(f"hist{h}_ego")]
            if missing == "zeros":
                assert not block.any() and not ego.any()
            else:
                np.testing.assert_array_equal(block, bev[occ])
                np.testing.assert_array_equal(ego, still)
    # at k = 1 the offset 1 exists: keyframe 0, ~2.5 m behind
    ego1 = r[1][0].bev[names.index("hist1_ego")]
    assert ego1.any() and not np.array_equal(ego1, still)
