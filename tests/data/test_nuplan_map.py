"""nuPlan's GeoPackage maps (data/nuplan_map.py) on a map written in the documented layout with known UTM geometry
(tests/fixtures/nuplan_map_layout.py, stored as lon / lat): the GeoPackage geometry header, the projection back to
UTM, the crop in the ego frame, the traffic lights on their connectors, the NAVSIM reader's vector map, and errors."""

from __future__ import annotations

import sqlite3
import struct

import numpy as np
import pytest
import shapely

from fixtures import navsim_layout as nl
from fixtures import nuplan_map_layout as ml
from tpsdrive.data.navsim import NavsimReader
from tpsdrive.data.navsim_logs import SceneFilter
from tpsdrive.data.nuplan_map import GeoPackage, NuPlanMap, gpkg_geometry
from tpsdrive.errors import DatasetError
from tpsdrive.frames import Pose


@pytest.fixture(scope="module")
def maps(tmp_path_factory):
    root = tmp_path_factory.mktemp("maps")
    ml.write_nuplan_maps(root)
    return root


def test_the_geopackage_geometry_header_with_and_without_an_envelope():
    line = shapely.LineString([(1.0, 2.0), (3.0, 5.0)])
    for envelope in (True, False):
        assert gpkg_geometry(ml._blob(line, 4326, envelope)).equals(line)
    empty = b"GP" + bytes([0, 0b10001]) + struct.pack("<i", 4326) + shapely.to_wkb(shapely.Point(), byte_order=1)
    assert gpkg_geometry(empty) is None
    with pytest.raises(ValueError, match="not a GeoPackage geometry"):
        gpkg_geometry(b"XX" + bytes(20))


def test_layers_come_back_in_utm_to_the_millimetre(maps):
    gpkg = GeoPackage(maps / ml.LOCATION / ml.VERSION / "map.gpkg")
    assert gpkg.target_crs == ml.CRS
    lanes = gpkg.layer("baseline_paths", ("lane_fid", "lane_connector_fid"))
    assert lanes.fids == ["1", "2", "3", "4"] and lanes.columns["lane_fid"] == [1, None, 2, None]
    assert lanes.columns["lane_connector_fid"] == [None, ml.CONNECTOR, None, ml.OFF_ROUTE]
    want = ml.LAYERS["baseline_paths"][0][0]
    np.testing.assert_allclose(np.asarray(lanes.geometries[0].coords), np.asarray(want.coords), atol=1e-3)


def test_the_crop_in_the_ego_frame(maps):
    m = NuPlanMap(maps, ml.LOCATION)
    yaw = np.pi / 2  # the ego at ORIGIN heading +y (map north): map +x is the ego's -y (its right)
    vmap = m.crop(Pose.from_xy_yaw(*ml.ORIGIN, yaw), 110.0, traffic_lights=[(ml.CONNECTOR, True), (999, False)])
    lane = next(e for e in vmap.lanes if e.token == "baseline_paths/1")
    np.testing.assert_allclose(lane.points[0], [-1.75, 20.0, -np.pi / 2], atol=2e-3)  # (x, y) = (-1.75, 20)
    np.testing.assert_allclose(lane.points[-1, :2], [-1.75, -100.0], atol=2e-3)
    # kept whole when they touch the 220-m square; the intersection 2 km away is not
    assert {e.token.split("/")[0] for e in vmap.drivable_area} == {"road_segments", "generic_drivable_areas",
                                                                   "carpark_areas", "intersections"}
    assert "intersections/1" not in {e.token for e in vmap.drivable_area}  # the one 2 km away
    assert len(vmap.ped_crossing) == 1 and len(vmap.walkway) == 1 and len(vmap.stop_line) == 1
    assert len(vmap.lane_divider) == 2 and vmap.road_divider == []
    # the light of connector 7 at the connector's first vertex (100 m along map +x), facing back along it;
    # connector 999 is not on this map
    assert vmap.light_states == ["red"]
    first = np.array([10.0, 2.75])  # the connector's first segment in map metres
    facing = np.arctan2(first[1], first[0]) + np.pi - yaw
    np.testing.assert_allclose(vmap.traffic_lights[0, :2], [-1.75, -100.0], atol=2e-3)
    assert np.cos(vmap.traffic_lights[0, 2] - facing) == pytest.approx(1.0, abs=1e-6)
    small = m.crop(Pose.from_xy_yaw(*ml.ORIGIN, yaw), 60.0, traffic_lights=[(ml.CONNECTOR, True)])
    assert "generic_drivable_areas" not in {e.token.split("/")[0] for e in small.drivable_area}  # 100 m east: out
    assert small.light_states == [] and small.stop_line == []


def test_the_navsim_reader_gives_each_scene_its_map_and_lights(tmp_path, maps):
    nl.write_navsim_root(tmp_path, n_logs=1, images=False)
    reader = NavsimReader(tmp_path, "mini", SceneFilter(frame_interval=1), images=False, maps_root=maps,
                          map_radius_m=60.0)
    sample, targets = reader[0]
    assert targets.vector_map.lanes and targets.vector_map.drivable_area
    # the frames report connectors 7 (on this map, ~90 m away: outside the 60-m crop), 8 (red, in it) and 102 (on no
    # map): the vector map has every light of the crop, on the route or not
    assert targets.vector_map.light_states == ["red"]
    np.testing.assert_allclose(sample.ego_pose.apply(targets.vector_map.traffic_lights[:, :2])[0],
                               ml.ORIGIN + [60.0, 1.75], atol=2e-3)
    lane = next(e for e in targets.vector_map.lanes if e.token == "baseline_paths/1")
    back = sample.ego_pose.apply(lane.points[:, :2])
    np.testing.assert_allclose(back[0], ml.ORIGIN + [-20.0, -1.75], atol=2e-3)


def test_missing_maps_and_layers_are_one_line(tmp_path, maps):
    with pytest.raises(DatasetError, match="nuplan-maps-v1.0.json: no such nuPlan map index"):
        NuPlanMap(tmp_path, ml.LOCATION)
    with pytest.raises(DatasetError, match="no map version for location 'sg-one-north'"):
        NuPlanMap(maps, "sg-one-north")
    broken = tmp_path / "broken"
    ml.write_nuplan_maps(broken, skip_layers=("crosswalks",))
    m = NuPlanMap(broken, ml.LOCATION)
    with pytest.raises(DatasetError, match="map.gpkg: no feature layer 'crosswalks'"):
        m.crop(Pose.from_xy_yaw(*ml.ORIGIN, 0.0), 50.0)
    junk = tmp_path / "junk.gpkg"
    junk.write_bytes(b"not sqlite at all" * 10)
    with pytest.raises(DatasetError, match="junk.gpkg: not a GeoPackage"):
        GeoPackage(junk)
    assert sqlite3.sqlite_version  # (the reader needs nothing but the standard library's sqlite3)


def test_a_navsim_scene_gets_the_temporal_raster_bev_and_backward_velocities(tmp_path, maps):
    """The demo preset's BEV source on a NAVSIM scene: the raster from the nuPlan map and the boxes, with the history
    frames of the window; the parked car (still in the map frame) has zero backward-difference velocity, where a
    difference taken in the moving ego frame would read minus the ego's 5 m/s."""
    from tpsdrive.config import load_config
    from tpsdrive.data.bev import xy_to_cell
    from tpsdrive.data.datasets import make_bev_source
    from tpsdrive.data.navsim import _boxes

    cfg = load_config("configs/demo.yaml", ["bev.noise.enabled=false"])
    source = make_bev_source(cfg.bev)
    nl.write_navsim_root(tmp_path, n_logs=1, images=False)
    reader = NavsimReader(tmp_path, "mini", SceneFilter(frame_interval=1), images=False, maps_root=maps,
                          bev_source=source)
    sample, targets = reader[0]
    names = list(source.channel_names)
    assert sample.bev.shape[0] == len(names) and sample.bev.dtype == np.float32
    row, col = (int(np.floor(v[0] + 0.5)) for v in xy_to_cell(targets.boxes.center[:1, :2], cfg.bev.grid))
    assert sample.bev[names.index("occ_car"), row, col] > 0.5
    assert sample.bev[names.index("drivable_area")].sum() > 0  # the nuPlan road under the ego
    assert sample.bev[names.index("hist1_occ_car")].sum() > 0  # frame 2 of the window, warped to t
    window = reader.scenes[reader.sample_tokens[0]]
    perceived = _boxes(window[3], "here", previous=window[2])
    np.testing.assert_allclose(perceived.velocity[0], 0.0, atol=1e-6)  # the parked car
    np.testing.assert_allclose(perceived.velocity[1], targets.boxes.velocity[1], atol=1e-6)  # the mover: its 3 m/s
