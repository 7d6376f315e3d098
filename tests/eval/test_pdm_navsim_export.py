"""PDM scenes of NAVSIM scenes (eval/pdm/navsim_export.py) on the NAVSIM and nuPlan-map fixtures in the documented
layouts: the Pacifica's state and past, tracks interpolated from 2 Hz, the route from the roadblock ids, the lights
of the frames, and the project's scorer run on the result."""

from __future__ import annotations

import numpy as np
import pytest

from fixtures import navsim_layout as nl
from fixtures import nuplan_map_layout as ml
from pdm_scenes import score
from tpsdrive.data.navsim import NavsimReader
from tpsdrive.data.navsim_logs import SceneFilter
from tpsdrive.errors import DatasetError
from tpsdrive.data.nuplan_map import NuPlanMaps
from tpsdrive.eval.pdm.navsim_export import export_navsim_scenes, navsim_pdm_scene
from tpsdrive.eval.pdm.scene import PDMScene
from tpsdrive.vehicle import PACIFICA


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("navsim")
    nl.write_navsim_root(root / "data", n_logs=1, images=False)
    ml.write_nuplan_maps(root / "maps")
    reader = NavsimReader(root / "data", "mini", SceneFilter(frame_interval=1), images=False)
    return reader, NuPlanMaps(root / "maps")


def test_the_ego_is_the_pacifica_with_its_past_every_tenth_of_a_second(setup):
    reader, maps = setup
    scene = navsim_pdm_scene(reader, 0, maps)
    k = int(reader.sample_tokens[0][2:], 16)
    assert scene.ego.vehicle == PACIFICA
    np.testing.assert_allclose(scene.ego.velocity, [nl.SPEED, 0.0])
    assert scene.ego.yaw_rate == pytest.approx(nl.SPEED / nl.RADIUS)
    past = scene.ego.past
    np.testing.assert_allclose(past[:, 0], np.arange(-15, 0) * 0.1, atol=1e-12)
    for row in (past[0], past[-1]):  # on the circle, in the frame at t (chords: within the 1.6-cm sagitta)
        d = nl.SPEED / nl.RADIUS * row[0]
        np.testing.assert_allclose(row[1:4], [nl.RADIUS * np.sin(d), nl.RADIUS * (1 - np.cos(d)), d], atol=0.02)
        np.testing.assert_allclose(row[4:8], [nl.SPEED, 0.0, 0.0, nl.SPEED ** 2 / nl.RADIUS])
    np.testing.assert_allclose(scene.previous_pose, past[-5, 1:4], atol=1e-9)
    assert scene.previous_token == f"00{k - 1:014x}"


def test_tracks_routes_and_lights(setup):
    reader, maps = setup
    scene = navsim_pdm_scene(reader, 0, maps)
    k = int(reader.sample_tokens[0][2:], 16)
    car = next(a for a in scene.agents if a.token == "track-car")
    sign = next(a for a in scene.agents if a.token == "track-sign")
    assert car.category == "vehicle" and sign.category == "static" and car.length == pytest.approx(4.5)
    want = nl.to_ego(k, *nl.CAR_GLOBAL)
    assert np.isfinite(car.states).all()  # in every frame of the 4 s: every 0.1-s row
    np.testing.assert_allclose(car.states[:, :3] - [want[0], want[1], want[2]], 0.0, atol=1e-6)  # it stands still
    np.testing.assert_allclose(car.states[:, 3:5], 0.0, atol=1e-6)
    # the mover: positions interpolated, its annotated velocity rotated into the frame at t
    mover = next(a for a in scene.agents if a.token == "track-mover")
    for i in (0, 7, 40):
        x, y, _ = nl.to_ego(k, *nl.mover_global(k + i / 5))
        np.testing.assert_allclose(mover.states[i, :2], [x, y], atol=1e-6)
        c, s = np.cos(nl.ego_state(k)[2]), np.sin(nl.ego_state(k)[2])
        np.testing.assert_allclose(mover.states[i, 3:5], [nl.MOVER_SPEED * c, -nl.MOVER_SPEED * s], atol=1e-6)
    lanes = {ln.token: ln for ln in scene.lanes}
    assert lanes["lane/1"].on_route and lanes[f"lane_connector/{ml.CONNECTOR}"].on_route
    # connector 8 is red in every frame but not on the route: navsim makes no red-light obstacle of it
    assert not lanes[f"lane_connector/{ml.OFF_ROUTE}"].on_route and lanes[f"lane_connector/{ml.OFF_ROUTE}"].light is None
    assert not lanes["lane/2"].on_route and lanes["lane/1"].speed_limit == 15.0
    # the light on connector 7: at step i the state of frame k + i // 5 (red when its index % 4 < 2)
    light = lanes[f"lane_connector/{ml.CONNECTOR}"].light
    want = ["red" if (k + i // 5) % 4 < 2 else "green" for i in range(41)]
    assert scene.lights[light] == want
    # the route: lane 1 from its start, then the connector, in the frame at t
    start = reader[0][0].ego_pose.inverse().apply(np.array([ml.ORIGIN + [-20.0, -1.75]]))[0]
    np.testing.assert_allclose(scene.route_centerline[0, :2], start, atol=2e-3)
    assert len(scene.route_centerline) == 3 + 2  # lane 1's three vertices, the connector's other two
    np.testing.assert_allclose(scene.human, reader[0][1].trajectory.poses)


def test_the_scorer_scores_it_and_the_file_round_trips(setup):
    reader, maps = setup
    scenes = export_navsim_scenes(reader, maps)
    assert len(scenes) == len(reader)
    scene = PDMScene.from_json(scenes[0].to_json())
    assert scene.ego.vehicle == PACIFICA
    row = score(scene, scene.human)
    assert 0.0 <= row["pdms"] <= 1.0 and row["nc"] == 1.0  # the human passes the parked car
    # the drivable area is navsim's: lane groups, intersections, car parks (not the road segment under the crop)
    assert len(scene.drivable_area) >= 1


def test_a_route_that_is_not_on_the_map_is_one_line(setup, tmp_path):
    reader, maps = setup
    names = nl.write_navsim_root(tmp_path, n_logs=1, images=False)
    import pickle

    path = tmp_path / "navsim_logs" / "mini" / f"{names[0]}.pkl"
    frames = pickle.loads(path.read_bytes())
    for fr in frames:
        fr["roadblock_ids"] = ["999"] if fr["roadblock_ids"] else []
    path.write_bytes(pickle.dumps(frames))
    other = NavsimReader(tmp_path, "mini", images=False)
    with pytest.raises(DatasetError, match=r"none of its roadblocks \['999'\] has a lane"):
        navsim_pdm_scene(other, 0, maps)


def test_eval_pdm_export_and_eval_pdm_on_navsim_data(setup, tmp_path, capsys):
    """`tpsdrive eval pdm-export --navsim-root` writes the scenes, `tpsdrive eval pdm` scores plans on them."""
    import json

    from tpsdrive.cli import main

    reader, maps = setup
    filt = tmp_path / "two.yaml"
    filt.write_text("frame_interval: 1\nmax_scenes: 2\n")
    out = tmp_path / "scenes.json"
    assert main(["eval", "pdm-export", "--navsim-root", reader.dataroot, "--maps-root", str(maps.root), "--split",
                 "mini", "--scene-filter", str(filt), "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert [s["token"] for s in doc["scenes"]] == reader.sample_tokens[:2]
    assert doc["scenes"][0]["ego"]["vehicle"] == "pacifica"
    plans = tmp_path / "plans.json"
    plans.write_text(json.dumps({"format": "tpsdrive.pdm_trajectories/1",
                                 "trajectories": {s["token"]: s["human"] for s in doc["scenes"]}}))
    assert main(["eval", "pdm", "--scenes", str(out), "--trajectories", str(plans), "--version", "v2",
                 "--out", str(tmp_path / "res.json")]) == 0
    assert main(["eval", "pdm-export", "--navsim-root", reader.dataroot, "--split", "mini", "--out",
                 str(tmp_path / "x.json")]) == 2
    assert "--maps-root" in capsys.readouterr().err


@pytest.fixture(scope="module")
def lane_scene(tmp_path_factory):
    """The ego driving the map's lane 1 straight at 5 m/s (`path="lane"`): a clean scene."""
    root = tmp_path_factory.mktemp("navsim_lane")
    nl.write_navsim_root(root / "data", n_logs=1, images=False, path="lane")
    ml.write_nuplan_maps(root / "maps")
    reader = NavsimReader(root / "data", "mini", images=False)
    return navsim_pdm_scene(reader, 0, NuPlanMaps(root / "maps"))


def _poses(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    heading = np.arctan2(np.diff(np.concatenate([[0.0], y])), np.diff(np.concatenate([[0.0], x])))
    return np.column_stack([x, y, heading])


@pytest.mark.parametrize("rules", ["project", "navsim-v2"])
def test_navsims_documented_cases_on_a_clean_scene(lane_scene, rules):
    """The human scores 1 on every multiplicative term; a plan into the parked vehicle scores NC 0, one off the
    drivable area DAC 0, one along the oncoming lane DDC 0 (EPDMS under the project's rules and navsim v2.2's)."""
    from tpsdrive.eval.pdm.evaluate import scene_reference, score_scene
    from tpsdrive.eval.pdm.rules import rules_config
    from tpsdrive.eval.pdm.scorer import SceneGeometry

    cfg = rules_config(rules)

    def score(scene, plan, version):
        geom = SceneGeometry(scene)
        return score_scene(scene, plan, None, version, scene_reference(scene, geom, None, cfg), cfg, geom)

    scene = lane_scene
    human = score(scene, scene.human, "v2")
    assert (human["nc"], human["dac"], human["ddc"], human["tlc"]) == (1.0, 1.0, 1.0, 1.0)
    t = np.arange(1, 9) * 0.5
    car = next(a for a in scene.agents if a.token == "track-car").states[0, :2]
    into = _poses(np.linspace(car[0] / 8, car[0], 8), np.linspace(car[1] / 8, car[1], 8))
    assert score(scene, into, "v2")["nc"] == 0.0
    off = _poses(5.0 * t, -10.0 * t / 4.0)  # to 10 m right of the lane group's edge
    assert score(scene, off, "v2")["dac"] == 0.0
    oncoming = _poses(9.0 * t, np.minimum(3.5, 3.5 * t))  # into lane 2 (the other direction), 9 m/s along it
    assert score(scene, oncoming, "v2")["ddc"] == 0.0
