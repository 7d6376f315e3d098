"""PDM scene export (`tpsdrive.eval.pdm.export`) from the session's synthetic world on disk.

The exported scenes are checked against independent sources: the nuScenes reader (expert
trajectory, GT boxes, CAN kinematics), the generator's own road map and ego route (lights,
route lanes, roadblock-like on-route set) and the traffic-light sidecar parsed here.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString, Point, Polygon

from tpsdrive.constants import LIGHT_STATES_FILE, NAVSIM_FUTURE_STEPS
from tpsdrive.data import map_matching as mm
from tpsdrive.data.nuscenes import NuScenesReader
from tpsdrive.data.world import world_states as wst
from tpsdrive.data.world.writer import VERSION
from tpsdrive.errors import DatasetError
from tpsdrive.eval.pdm import export as ex
from tpsdrive.eval.pdm.scene import PDM_STEPS, load_scenes, save_scenes
from tpsdrive.frames import wrap_angle

SPLIT = "synthetic_val"


@pytest.fixture(scope="module")
def reader(world) -> NuScenesReader:
    return NuScenesReader(world.dataroot, VERSION, split=SPLIT)


@pytest.fixture(scope="module")
def exported(world):
    t0 = time.perf_counter()
    scenes = ex.export_scenes(world.dataroot, SPLIT)
    seconds = time.perf_counter() - t0
    print(f"\nPDM export of {SPLIT}: {len(scenes)} scenes in {seconds:.2f} s "
          f"({len(scenes) / seconds:.0f} scenes/s, reader construction included)")
    return scenes


@pytest.fixture(scope="module")
def reader_items(reader, exported):
    """token -> (Sample, Targets) of the exported keyframes."""
    return {s.token: reader[reader.index_of(s.token)] for s in exported}


@pytest.fixture(scope="module")
def scenarios(world, reader):
    """sample token -> the generator's Scenario of its scene."""
    by_name = {r.scenario.name: r.scenario for r in world.results}
    return {tok: by_name[sc.name] for sc in reader._scenes for tok in sc.sample_tokens}


def _light_changes(world) -> dict:
    with open(os.path.join(world.dataroot, VERSION, LIGHT_STATES_FILE)) as f:
        return json.load(f)["scenes"]


def _state_at(changes: list, t_us: int) -> str:
    before = [s for t, s in sorted(changes) if t <= t_us]
    return before[-1] if before else "unknown"


def test_exports_keyframes_with_full_future(reader, exported):
    want = [tok for sc in reader._scenes for tok in sc.sample_tokens[: len(sc.sample_tokens) - NAVSIM_FUTURE_STEPS]]
    assert [s.token for s in exported] == want
    assert len(exported) == 4 * 32  # 4 val scenes of 40 keyframes, the last 8 lack a 4 s future


def test_human_equals_reader_trajectory(exported, reader_items):
    for s in exported:
        traj = reader_items[s.token][1].trajectory
        assert traj.valid.all()
        np.testing.assert_allclose(s.human[:, :2], traj.poses[:, :2], atol=1e-4, rtol=0, err_msg=s.token)
        assert np.abs(wrap_angle(s.human[:, 2] - traj.poses[:, 2])).max() < 1e-4


def test_agents_at_t_equal_reader_boxes(exported, reader_items):
    matched = 0
    for s in exported:
        boxes = reader_items[s.token][1].boxes
        agents = {a.token: a for a in s.agents}
        assert len(agents) == len(s.agents), "agent tokens are unique"
        for m, tok in enumerate(boxes.instance_tokens):
            assert tok in agents, f"{s.token}: annotated instance {tok} not exported"
            a = agents[tok]
            np.testing.assert_allclose(a.states[0, :2], boxes.center[m, :2], atol=1e-3, rtol=0)
            assert abs(wrap_angle(a.states[0, 2] - boxes.yaw[m])) < 1e-3
            np.testing.assert_allclose([a.length, a.width], boxes.size[m, :2], atol=1e-9)
            matched += 1
        for a in s.agents:
            assert a.states.shape == (PDM_STEPS + 1, 5) and a.present.any()
            speed = np.hypot(a.states[a.present, 3], a.states[a.present, 4])
            assert np.all(speed < 30.0)
    assert matched > 500
    cats = {a.category for s in exported for a in s.agents}
    assert cats == {"vehicle", "pedestrian", "bicycle", "static"}


def test_agent_velocity_in_ego_frame(exported):
    """Moving vehicles' velocity points along their yaw (both in the frame at t) and matches their displacement."""
    for s in exported[::7]:
        for a in s.agents:
            both = a.present[:-1] & a.present[1:]
            st = a.states
            disp = (st[1:, :2] - st[:-1, :2])[both] / 0.1
            fast = np.hypot(st[:-1, 3], st[:-1, 4])[both] > 2.0
            if a.category == "vehicle" and fast.any():
                np.testing.assert_allclose(disp[fast], st[:-1][both][fast, 3:5], atol=1.5)


def test_ego_kinematics_and_past(reader, exported, reader_items):
    for s in exported:
        kin = reader_items[s.token][0].kinematics
        assert kin.source == "can_bus"
        np.testing.assert_allclose(s.ego.velocity, kin.velocity, atol=1e-6)
        assert abs(s.ego.acceleration[0] - kin.acceleration[0]) < 1e-6
        assert abs(s.ego.yaw_rate - kin.yaw_rate) < 0.1  # backward difference vs the simulator's v * curvature
        k = reader._index[reader.index_of(s.token)][1]  # keyframe index in its scene (keyframe step = 5 k)
        past = s.ego.past
        assert len(past) == min(ex.PAST_STEPS, 5 * k)
        np.testing.assert_allclose(past[:, 0], -0.1 * np.arange(len(past), 0, -1), atol=1e-9)
        if len(past) >= 2:  # past velocities are in each row's own frame: rotated by its yaw they match the displacements
            c, sn = np.cos(past[:-1, 3]), np.sin(past[:-1, 3])
            v_at_t = np.column_stack([c * past[:-1, 4] - sn * past[:-1, 5], sn * past[:-1, 4] + c * past[:-1, 5]])
            np.testing.assert_allclose(np.diff(past[:, 1:3], axis=0) / 0.1, v_at_t, atol=0.6)
            np.testing.assert_allclose(past[:, 5], 0.0, atol=1e-9)  # kinematic ego: no lateral velocity of its own
        if k == 0:
            assert s.previous_token is None and s.previous_pose is None
            continue
        row = past[np.argmin(np.abs(past[:, 0] + 0.5))]  # 0.5 s ago = the previous keyframe
        np.testing.assert_allclose(row[1:3], s.previous_pose[:2], atol=1e-4)
        assert abs(wrap_angle(row[3] - s.previous_pose[2])) < 1e-4
        assert row[1] <= 1e-6  # the ego drives forward: 0.5 s ago it was behind


def test_previous_is_the_sample_before(reader, exported):
    prev = {s.token: s.previous_token for s in exported}
    for s in exported:
        sample = reader.nusc.get("sample", s.token)
        assert prev[s.token] == (sample["prev"] or None)


def test_ego_in_on_route_lane_and_drivable(exported):
    origin = Point(0.0, 0.0)
    for s in exported:
        lanes = [ln for ln in s.lanes if Polygon(ln.polygon).buffer(1e-6).contains(origin)]
        assert any(ln.on_route for ln in lanes), f"{s.token}: ego in lanes {[ln.token for ln in lanes]}, none on route"
        areas = [Polygon(ext, holes) for ext, holes in s.drivable_area]
        assert any(p.contains(origin) for p in areas), s.token


def test_route_centerline_follows_human(exported):
    for s in exported:
        line = LineString(s.route_centerline[:, :2])
        d = shapely.distance(line, shapely.points(s.human[:, :2]))
        assert d.max() < 0.3, f"{s.token}: human {d.max():.2f} m from the route centre line"
        assert shapely.distance(line, Point(0, 0)) < 0.3


@pytest.fixture(scope="module")
def routes(world, reader) -> dict[str, list[str]]:
    """scene name -> the lane tokens the ego traverses (``route_lanes`` on the world states)."""
    return {sc.name: [r.token for r in mm.route_lanes(*_map_and_ego_poses(world, sc))] for sc in reader._scenes}


def _map_and_ego_poses(world, scene) -> tuple[mm.MapInfo, np.ndarray]:
    """The scene's MapInfo and its (T, 3) global ego states x, y, yaw from the world-state sidecar."""
    ws = wst.load_world_states(os.path.join(world.dataroot, VERSION, "world_states", f"{scene.name}.npz"))
    info = mm.map_info(os.path.join(world.dataroot, "maps", "expansion", f"{scene.location}.json"))
    return info, wst.ego_series(ws)[:, :3].copy()


def test_route_lanes_follow_generator_route(world, routes):
    """The traversed lanes are a contiguous piece of the generator's ego route, from the ego's start to its end lane."""
    for name, got in routes.items():
        scenario = next(r.scenario for r in world.results if r.scenario.name == name)
        gt = list(scenario.agents[0].route.lanes)
        i = gt.index(got[0])
        assert got == gt[i: i + len(got)], name
        info = mm.map_info(os.path.join(world.dataroot, "maps", "expansion", f"synthetic-{name}.json"))
        h = scenario.history
        for step, lane in ((0, got[0]), (-1, got[-1])):
            assert info.lanes[info.index[lane]].polygon.buffer(1e-6).contains(Point(h.x[step, 0], h.y[step, 0])), name


def _in_roadblock(road, token: str, blocks: set, turns: set) -> bool:
    ln = road.lanes[token]
    return (ln.from_arm, ln.to_arm) in turns if ln.is_connector else (ln.arm, ln.inbound) in blocks


def test_on_route_is_the_roadblocks_of_the_route(exported, scenarios, routes):
    """on_route = the lanes of the same arm and direction as a traversed lane, and the connectors joining the
    same two arms as a traversed connector (the generator's roadblocks)."""
    for s in exported[::4]:
        scenario = scenarios[s.token]
        road = scenario.road
        route = [road.lanes[t] for t in routes[scenario.name]]
        blocks = {(ln.arm, ln.inbound) for ln in route if not ln.is_connector}
        turns = {(ln.from_arm, ln.to_arm) for ln in route if ln.is_connector}
        want = {ln.token for ln in s.lanes if _in_roadblock(road, ln.token, blocks, turns)}
        assert {ln.token for ln in s.lanes if ln.on_route} == want, s.token


def test_connector_lights_and_states(world, reader, exported, scenarios):
    """A connector's light is the light of its entry arm's stop line (generator truth); its states follow the sidecar."""
    changes = _light_changes(world)
    checked = 0
    for s in exported:
        road = scenarios[s.token].road
        for ln in s.lanes:
            gt = road.lanes[ln.token]
            light = road.light_of_arm(gt.from_arm) if gt.is_connector else None
            assert ln.light == (light.token if light else None), f"{s.token}: lane {ln.token} light {ln.light}"
        t_us = int(reader.nusc.get("sample", s.token)["timestamp"])
        for tok in {ln.light for ln in s.lanes if ln.light}:
            for k in (0, 17, PDM_STEPS):
                want = _state_at(changes[scenarios[s.token].name][tok], t_us + k * 100_000)
                assert s.lights[tok][k] == want, (s.token, tok, k)
            checked += 1
    assert checked > 100


def test_intersections_cover_connectors(exported):
    for s in exported[::5]:
        hulls = [Polygon(p) for p in s.intersections]
        for ln in s.lanes:
            if ln.is_connector:
                assert any(h.buffer(1e-6).contains(Polygon(ln.polygon)) for h in hulls), (s.token, ln.token)
        assert bool(hulls) == any(ln.is_connector for ln in s.lanes)


def test_json_round_trip(exported, tmp_path):
    """save_scenes / load_scenes reproduce the scenes (2 keyframes of each scene: the JSON is ~170 kB a scene)."""
    some = exported[::16]
    path = str(tmp_path / "scenes.json")
    save_scenes(some, path)
    loaded = load_scenes(path)
    assert [s.to_json() for s in loaded] == [s.to_json() for s in some]
    np.testing.assert_array_equal(loaded[3].agents[0].present, some[3].agents[0].present)


def test_export_scenes_file(world, exported, tmp_path, monkeypatch):
    calls = []

    def fake_export(dataroot, split, **kwargs):
        calls.append((dataroot, split, kwargs))
        return exported[:3]

    monkeypatch.setattr(ex, "export_scenes", fake_export)
    path = str(tmp_path / "out" / "scenes.json")
    assert ex.export_scenes_file(world.dataroot, SPLIT, path, radius_m=50.0) == 3
    assert calls == [(world.dataroot, SPLIT, {"radius_m": 50.0})]
    assert [s.token for s in load_scenes(path)] == [s.token for s in exported[:3]]


def _mirror_without_world_states(world, tmp_path) -> str:
    """A dataroot that links the world's tables and maps but lacks the world-state sidecar folder."""
    root = tmp_path / "no_world_states"
    (root / VERSION).mkdir(parents=True)
    for name in os.listdir(os.path.join(world.dataroot, VERSION)):
        if name.endswith(".json"):
            os.symlink(os.path.join(world.dataroot, VERSION, name), root / VERSION / name)
    os.symlink(os.path.join(world.dataroot, "maps"), root / "maps")
    return str(root)


def test_without_the_sidecar_the_scenes_come_from_the_annotations(world, tmp_path, exported):
    """Real nuScenes has no sidecar: the export then reads the 2 Hz annotations (`data.annotation_states`). On the
    synthetic world both exist, so the two exports are compared: the same keyframes, expert, map and route; agents
    at t the annotated subset of the sidecar's; the expert and constant velocity score alike on both."""
    from tpsdrive.eval.pdm.evaluate import score_scenes

    root = _mirror_without_world_states(world, tmp_path)
    approx = ex.export_scenes(root, SPLIT)
    assert [s.token for s in approx] == [s.token for s in exported]
    for a, b in zip(approx, exported):
        assert np.allclose(a.human, b.human, atol=1e-6)
        assert [ln.token for ln in a.lanes] == [ln.token for ln in b.lanes] and a.lights == b.lights
        assert np.allclose(a.ego.velocity, b.ego.velocity, atol=0.5)  # central vs backward difference of speed
        sidecar_at_t = {g.token: g.states[0] for g in b.agents if np.isfinite(g.states[0]).all()}
        for g in a.agents:
            if np.isfinite(g.states[0]).all():
                assert np.allclose(g.states[0][:2], sidecar_at_t[g.token][:2], atol=1e-3)  # annotations: mm rounding
    results = {}
    for name, scenes in (("sidecar", exported), ("annotations", approx)):
        plans_cv = {s.token: np.column_stack([np.hypot(*s.ego.velocity) * 0.5 * np.arange(1, 9), np.zeros((8, 2))])
                    for s in scenes}
        results[name] = [score_scenes(scenes, plans, "v2")["epdms"] for plans in
                         ({s.token: s.human for s in scenes}, plans_cv)]
    print(f"\nEPDMS (expert, CV) with the sidecar {results['sidecar']}, from the annotations {results['annotations']}")
    assert np.allclose(results["annotations"], results["sidecar"], atol=0.05), results


def test_malformed_sidecar_is_one_line_error(tmp_path):
    path = str(tmp_path / "bad.npz")
    np.savez(path, x=np.zeros((3, 2)))
    with pytest.raises(DatasetError, match="lacks arrays") as e:
        wst.load_world_states(path)
    assert "\n" not in str(e.value) and path in str(e.value)
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(DatasetError, match="cannot read"):
        wst.load_world_states(str(tmp_path / "junk.npz"))


def test_route_lanes_robust_to_position_noise(world, reader, routes):
    """Map matching is a path through the lane graph: 0.4 m lateral noise on the ego states changes nothing."""
    rng = np.random.default_rng(0)
    for sc in reader._scenes:
        info, poses = _map_and_ego_poses(world, sc)
        lateral = rng.uniform(-0.4, 0.4, len(poses))
        poses[:, 0] -= lateral * np.sin(poses[:, 2])
        poses[:, 1] += lateral * np.cos(poses[:, 2])
        assert [r.token for r in mm.route_lanes(info, poses)] == routes[sc.name], sc.name
