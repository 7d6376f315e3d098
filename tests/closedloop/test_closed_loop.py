"""The closed loop (tpsdrive.closedloop): the expert drives itself, braking and blind planners are scored as they
must be, the referee's rules on hand-built cases, determinism, and `tpsdrive eval closed-loop` end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from tpsdrive.cli import main
from tpsdrive.closedloop.loop import AgentPlanner, run_closed_loop
from tpsdrive.closedloop.metrics import PENALTIES, Referee, driving_score
from tpsdrive.closedloop.planners import ExpertPlanner, RoutePlanner, StopPlanner
from tpsdrive.closedloop.scenarios import ScenarioSpec, initial_state, standard_scenarios
from tpsdrive.closedloop.world import AgentBoxes, EgoState
from tpsdrive.constants import EGO_ORIGIN_TO_BOX_CENTRE_M
from tpsdrive.eval.baselines import ConstantVelocityAgent

# named cases at scene indices known to suit them (closedloop/scenarios.py `named_scenarios` finds these)
RED = ScenarioSpec("cl-red_light", (2000, 0), "left", case="red_light")
STOPPED = ScenarioSpec("cl-stopped_vehicle", (2000, 10), "straight", case="stopped_vehicle")
UNPROTECTED = ScenarioSpec("cl-unprotected_left", (2000, 24), "left", case="unprotected_left")
CUT_IN = ScenarioSpec("cl-cut_in", (2000, 25), "straight", case="cut_in")


def added_by_the_case(start) -> list[int]:
    """Ids of the agents the case put into the scene (appended after the generator's own, before any spawn)."""
    spec = start.spec
    plain = initial_state(spec.name, np.random.default_rng([*spec.seeds, start.scenario.attempt]), spec.layout,
                          spec.scenario, spec.turn)
    fresh = ScenarioSpec(spec.name, spec.seeds, spec.turn, spec.layout, spec.scenario, spec.case)
    return list(range(len(plain.sim.agents), len(fresh.build().sim.agents)))


@pytest.fixture(scope="module")
def standard():
    return standard_scenarios(2)


def deviation(rollout) -> np.ndarray:
    return np.hypot(*(rollout.ego[:, :2] - rollout.expert[:, :2]).T)


# -- the expert ---------------------------------------------------------------------------------

def test_the_expert_replays_its_own_log_through_the_tracker(standard):
    """Log replay: the expert's plans are its logged future; driven by the tracker from 0.5-s replans, the ego
    stays within 1.6 m of the log (the tracker's lag, along the track) and commits no infraction."""
    for spec in standard:
        r = run_closed_loop(spec.build(), ExpertPlanner(), "log_replay")
        d = deviation(r)
        assert d.max() < 1.6 and d.mean() < 0.8, (spec.name, d.max(), d.mean())
        m = r.metrics
        assert sum(m.collisions.values()) == 0 and m.red_lights == 0 and m.off_road_s == 0 and m.wrong_way_s == 0
        assert m.route_completion > 0.98 and m.driving_score == m.route_completion


def test_the_expert_drives_the_reactive_world_without_infraction(standard):
    r = run_closed_loop(standard[0].build(), ExpertPlanner(), "reactive", n_steps=100)
    m = r.metrics
    assert sum(m.collisions.values()) == 0 and m.red_lights == 0 and m.off_road_s == 0
    assert m.route_completion > 0.97 and deviation(r).max() < 1.6


@pytest.mark.slow
@pytest.mark.parametrize("case", [RED, STOPPED, UNPROTECTED, CUT_IN])
def test_the_expert_handles_the_named_cases_in_the_reactive_world(case):
    m = run_closed_loop(case.build(), ExpertPlanner(), "reactive").metrics
    assert sum(m.collisions.values()) == 0 and m.red_lights == 0 and m.off_road_s == 0
    assert m.route_completion > 0.95


# -- planners that must be punished ------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["reactive", "log_replay"])
def test_a_planner_that_always_brakes_completes_nothing_and_is_never_at_fault(standard, mode):
    r = run_closed_loop(standard[0].build(), StopPlanner(), mode)
    m = r.metrics
    assert m.route_completion < 0.1 and sum(m.collisions.values()) == 0 and m.red_lights == 0
    assert r.ego[-20:, 3].max() < 0.05  # standing still at the end
    assert m.driving_score == pytest.approx(m.route_completion)


def test_driving_through_a_red_light_is_penalised_and_the_expert_waits():
    blind = run_closed_loop(RED.build(), RoutePlanner(), "log_replay").metrics
    assert blind.red_lights >= 1
    assert any(e["type"] == "red_light" for e in blind.events)
    assert blind.driving_score <= blind.route_completion * PENALTIES["red_light"] + 1e-9
    expert = run_closed_loop(RED.build(), ExpertPlanner(), "log_replay").metrics
    assert expert.red_lights == 0 and expert.route_completion > 0.98


def test_a_planner_that_ignores_a_stopped_car_ahead_collides_with_it():
    start = STOPPED.build()
    parked = next(a.id for a in start.scenario.agents if a.kind == "static" and a.cls == "car" and not a.parked)
    blind = run_closed_loop(start, RoutePlanner(), "log_replay").metrics
    hits = [e for e in blind.events if e["type"] == "collision_vehicle" and e["agent"] == parked]
    assert hits and hits[0]["at_fault"] and blind.collisions["vehicle"] >= 1
    assert blind.driving_score <= blind.route_completion * PENALTIES["collision_vehicle"] + 1e-9
    expert = run_closed_loop(STOPPED.build(), ExpertPlanner(), "log_replay").metrics
    assert sum(expert.collisions.values()) == 0


def test_a_car_cuts_in_a_blind_planner_hits_it_and_the_expert_gives_way():
    start = CUT_IN.build()
    (car,) = added_by_the_case(start)
    ego_route, cut_in = start.sim.agents[0].route, start.sim.agents[car]
    # it starts a lane beside the ego's route and ends on it, 24 m on (4 m run-in, 20 m merge)
    for s, want in ((0.0, start.scenario.road.lane_width), (24.0, 0.0), (40.0, 0.0)):
        xy = np.array(cut_in.route.pose(s)[:2])
        assert abs(np.linalg.norm(ego_route.xy - xy, axis=1).min() - want) < 0.3, (s, want)
    for mode in ("log_replay", "reactive"):
        blind = run_closed_loop(CUT_IN.build(), RoutePlanner(8.0), mode).metrics
        hits = [e for e in blind.events if e["type"] == "collision_vehicle" and e["agent"] == car]
        assert hits and hits[0]["at_fault"], mode
    expert = run_closed_loop(CUT_IN.build(), ExpertPlanner(), "log_replay")
    assert sum(expert.metrics.collisions.values()) == 0 and expert.metrics.route_completion > 0.98
    v = expert.ego[:40, 3]
    assert v.max() - v[v.argmax():].min() > 1.0  # it brakes for the car as it merges


def test_the_unprotected_left_turn_waits_for_oncoming_traffic_and_a_blind_turn_is_hit():
    start = UNPROTECTED.build()
    added = set(added_by_the_case(start))
    h, ego = start.scenario.history, start.scenario.agents[0]
    line = ego.route.stops[0]
    k_cross = int(np.flatnonzero(h.front_s[:, 0] >= line.s)[0])
    green = h.light_states[line.light] == "green"
    assert (green[:k_cross] & (h.speed[:k_cross, 0] < 1.0)).any()  # the expert stood at its line on green
    passed = [a for a in added if (h.front_s[:k_cross, a] >= start.scenario.agents[a].route.stops[0].s).any()]
    assert passed  # ... while an oncoming car went through first
    blind = run_closed_loop(UNPROTECTED.build(), RoutePlanner(8.0), "log_replay").metrics
    hits = [e for e in blind.events if e["type"] == "collision_vehicle" and e["agent"] in added]
    assert hits and hits[0]["at_fault"]
    expert = run_closed_loop(UNPROTECTED.build(), ExpertPlanner(), "log_replay").metrics
    assert sum(expert.collisions.values()) == 0 and expert.red_lights == 0


def test_named_cases_are_chosen_by_name_and_a_wrong_name_is_refused():
    from tpsdrive.closedloop.evaluate import scenario_set

    assert scenario_set("cut_in") == [CUT_IN]
    with pytest.raises(ValueError, match="'cut_inn'.*named cases"):
        scenario_set("cut_inn")


def test_the_same_scene_and_planner_give_the_same_rollout(standard):
    planner = AgentPlanner(ConstantVelocityAgent(yaw_rate=True))
    a = run_closed_loop(standard[1].build(), planner, "reactive", n_steps=80)
    b = run_closed_loop(standard[1].build(), planner, "reactive", n_steps=80)
    assert np.array_equal(a.ego, b.ego) and a.metrics.to_dict() == b.metrics.to_dict()


def test_the_reactive_world_replays_the_log_when_the_ego_drives_it_exactly(standard):
    """Nothing but the ego's driver changes: with the ego set to its logged states every step, the other agents
    follow their logged paths to the last digit (the same rng stream, the same decisions)."""
    from tpsdrive.closedloop.world import LogReplayWorld, ReactiveWorld

    start = standard[0].build()
    world, log = ReactiveWorld(start.scenario, start.sim, start.rng), LogReplayWorld(start.scenario)
    for k in range(60):
        world.set_ego(log.logged_ego(k))
        got, want = world.boxes(), log.boxes()
        common = np.intersect1d(got.ids, want.ids)
        gi, wi = np.searchsorted(got.ids, common), np.searchsorted(want.ids, common)
        np.testing.assert_allclose(got.xy[gi], want.xy[wi], atol=1e-9)
        world.step()
        log.step()


# -- the referee on hand-built cases ----------------------------------------------------------------------

class _Road:
    """A straight two-lane road along x: drivable |y| <= 4, lanes at y = -1.75 (east) and +1.75 (west)."""

    def __init__(self):
        from tpsdrive.data.world.geometry import Path, Segment
        from tpsdrive.data.world.layout import Lane

        self.drivable = shapely.box(-100, -4, 300, 4)
        self.lanes = {"east": Lane("east", Path((-100.0, -1.75, 0.0), [Segment(400.0)]), 3.5, False),
                      "west": Lane("west", Path((300.0, 1.75, np.pi), [Segment(400.0)]), 3.5, False)}


def _boxes(xy, yaw=0.0, kind="vehicle", cls="car", speed=0.0) -> AgentBoxes:
    return AgentBoxes(np.array([7]), np.array([xy], float), np.array([yaw]), np.array([4.5]), np.array([1.9]),
                      np.array([speed]), np.array([kind], dtype=object), np.array([cls], dtype=object), np.array([1.5]))


def _referee(road=None):
    from tpsdrive.data.world.traffic import Route

    route = Route.from_polyline(np.array([[-100.0, -1.75], [300.0, -1.75]]))
    return Referee(road or _Road(), route, expert_progress_m=100.0), route


def test_collision_fault_kinds_and_penalties_on_hand_built_contacts():
    ego = EgoState(0.0, -1.75, 0.0, 5.0)
    centre = EGO_ORIGIN_TO_BOX_CENTRE_M
    ref, _ = _referee()
    ref.observe(0.0, ego, 100.0, _boxes((centre + 4.0, -1.75)), lambda t: "green")  # a car just ahead: at fault
    assert ref.collisions == {"pedestrian": 0, "vehicle": 1, "static": 0}
    ref.observe(0.1, ego, 100.0, _boxes((centre + 4.0, -1.75)), lambda t: "green")
    assert ref.collisions["vehicle"] == 1  # the same object counts once
    ref, _ = _referee()
    ref.observe(0.0, ego, 100.0, _boxes((centre - 4.0, -1.75)), lambda t: "green")  # hit from behind
    ref.observe(0.0, EgoState(0.0, -1.75, 0.0, 0.0), 100.0, _boxes((centre + 4.0, -1.75), cls="pedestrian",
                                                                    kind="pedestrian"), lambda t: "green")
    assert sum(ref.collisions.values()) == 0 and ref.not_at_fault == 1  # (ids equal: the pedestrian is the same id)
    ref, _ = _referee()
    ref.observe(0.0, ego, 100.0, _boxes((centre + 3.0, -1.75), cls="traffic_cone", kind="static"), lambda t: "green")
    assert ref.collisions["static"] == 1
    assert driving_score(0.8, {"collision_pedestrian": 1, "collision_vehicle": 2, "collision_static": 0,
                               "red_light": 1}) == pytest.approx(0.8 * 0.5 * 0.6 ** 2 * 0.7)


def test_progress_counts_only_on_the_road_and_a_red_crossing_is_an_infraction():
    from tpsdrive.data.world.traffic import Stop

    ref, route = _referee()
    route.stops = [Stop(s=110.0, connector="c", conn_s0=110.0, conn_s1=130.0, light="L", turn="straight")]
    for k, s in enumerate(np.arange(100.0, 110.0, 1.0)):
        ref.observe(k / 10, EgoState(s - 100.0, -1.75, 0.0, 10.0), s, _boxes((500.0, 0.0)), lambda t: "red")
    # the front bumper (rear axle + 0.5 + 2.04 m) crossed s = 110 at red
    assert ref.red_lights == 1
    before = ref.progress
    ref.observe(1.0, EgoState(10.0, 6.0, 0.0, 10.0), 111.0, _boxes((500.0, 0.0)), lambda t: "green")  # off the road
    assert ref.off_road_steps == 1 and ref.progress == before
    m = ref.result()
    assert m.route_completion == pytest.approx(before / 100.0) and m.driving_score == pytest.approx(
        m.route_completion * PENALTIES["red_light"])


# -- the command ---------------------------------------------------------------------------------------------

def test_eval_closed_loop_writes_the_json_the_table_and_a_picture(tmp_path, capsys):
    out = tmp_path / "cl"
    assert main(["eval", "closed-loop", "--planner", "cv_yaw", "--scenarios", "standard", "--n-standard", "1",
                 "--duration", "8", "--mode", "log_replay", "--out", str(out), "--gif"]) == 0
    doc = json.loads((out / "results.json").read_text())
    assert doc["planner_key"] == "cv_yaw" and doc["mode"] == "log_replay" and len(doc["rollouts"]) == 1
    row = doc["rollouts"][0]
    for k in ("driving_score", "route_completion", "collisions", "red_lights", "off_road_s", "wrong_way_s", "timeout",
              "max_jerk", "max_lateral_accel", "events", "seeds"):
        assert k in row, k
    assert doc["aggregate"]["driving_score"] == pytest.approx(row["driving_score"])
    assert "| cl-1000-000 |" in (out / "table.md").read_text()
    assert (out / f"{row['scene']}.png").stat().st_size > 10_000
    from PIL import Image

    with Image.open(out / f"{row['scene']}.gif") as gif:  # a frame every 0.5 s of the 8-s scene, and the last step
        assert gif.n_frames == 17 and gif.size[0] > 300
    for bad, match in ((["--planner", "tps_drive"], "--checkpoint"), (["--planner", "bicycle"], "expected one of"),
                       (["--planner", "ego_mlp"], "pass --dataroot"), (["--planner", "cv", "--mode", "open"], "mode"),
                       (["--planner", "cv", "--scenarios", "hard"], "--scenarios")):
        capsys.readouterr()
        assert main(["eval", "closed-loop", *bad, "--n-standard", "1", "--out", str(tmp_path / "x"), "--no-pictures"]) == 2
        err = capsys.readouterr().err
        assert match in err and len(err.strip().splitlines()) == 1, err


def test_driving_against_the_lane_direction_is_wrong_way_time():
    ref, _ = _referee()
    ref.observe(0.0, EgoState(0.0, 1.75, 0.0, 5.0), 100.0, _boxes((500.0, 0.0)), lambda t: "green")  # east on the west lane
    ref.observe(0.1, EgoState(0.5, -1.75, 0.0, 5.0), 100.5, _boxes((500.0, 0.0)), lambda t: "green")  # its own lane
    ref.observe(0.2, EgoState(1.0, -1.75, np.pi, 5.0), 101.0, _boxes((500.0, 0.0)), lambda t: "green")  # reversed
    assert ref.wrong_way_steps == 2 and ref.off_road_steps == 0


# -- TPS-Drive's inputs in the loop ----------------------------------------------------------------------------

def test_the_loops_bev_is_the_readers_bev_of_the_same_state(tmp_path):
    """With the ego on its logged path, the BEV the loop renders from the simulator's state equals the one the
    dataset reader renders from the generated tables (noise off: the same map crop, boxes, backward velocities,
    history warped by the same poses, ego-motion planes); the command and kinematics are the loop's own."""
    from tpsdrive.closedloop.loop import Observation
    from tpsdrive.closedloop.sensing import SimulatedSensing
    from tpsdrive.closedloop.world import LogReplayWorld
    from tpsdrive.configio import to_dict
    from tpsdrive.data.bev import BEVHistoryConfig, PerceptionNoiseConfig
    from tpsdrive.data.configuration import BEVConfig
    from tpsdrive.data.datasets import make_bev_source
    from tpsdrive.data.nuscenes import NuScenesReader
    from tpsdrive.data.world.generate import generate
    from tpsdrive.types import EgoKinematics

    spec = standard_scenarios(1)[0]  # seeds (1000, 0), turn left: what `generate --seed 1000` makes of scene 0
    root = tmp_path / "world"
    generate(str(root), 1, seed=1000, workers=1)
    bev = BEVConfig(noise=PerceptionNoiseConfig(enabled=False),
                    history=BEVHistoryConfig(enabled=True, ego_motion=True))
    reader = NuScenesReader(str(root), "v1.0-synthetic", split="synthetic_all", bev_source=make_bev_source(bev))
    start = spec.build()
    sensing = SimulatedSensing({"bev": to_dict(bev), "data": {}}, start.scenario, tmp_path)
    world = LogReplayWorld(start.scenario)
    for k in range(6):
        world.k = 5 * k
        ego = world.logged_ego(5 * k)
        kin = EgoKinematics(np.array([ego.v, 0.0]), np.zeros(2), 0.0, "can_bus")
        got = sensing.sample(Observation(spec.name, 5 * k, k / 2, ego, kin, 1, world), world)
        want, _ = reader[k]
        assert got.bev.shape == want.bev.shape
        np.testing.assert_allclose(got.bev, want.bev, atol=1e-5, err_msg=f"keyframe {k}")


def test_a_tiny_tps_drive_run_drives_through_the_command(tmp_path, monkeypatch):
    """`eval closed-loop --planner tps_drive --checkpoint RUN`: a tiny random TPS-Drive plans every 0.5 s from the
    loop's samples (its own BEV config, history included); the rollout is scored like any planner's."""
    import torch
    from tiny_tpsdrive import TINY, build_tiny_run

    from tpsdrive.closedloop import evaluate
    from tpsdrive.closedloop.sensing import TPSDrivePlanner
    from tpsdrive.config import load_config

    torch.set_num_threads(1)
    run = build_tiny_run(load_config(None, TINY), tmp_path / "run")
    planner = TPSDrivePlanner(run / "stage2")
    seen = []
    plan = planner.tps.plan

    def spy(samples):
        seen.extend(samples)
        return plan(samples)

    planner.tps.plan = spy
    r = run_closed_loop(standard_scenarios(1)[0].build(), planner, "reactive", n_steps=16)  # 4 plans
    assert len(r.plans) == len(seen) == 3 and all(np.isfinite(p).all() for _, p in r.plans)
    source = planner.sensing.source
    assert seen[0].bev.shape == (len(source.channel_names), *source.grid.shape)
    assert not np.array_equal(seen[1].bev, seen[2].bev)  # the world moved between keyframes
    monkeypatch.setattr(evaluate, "make_planner", lambda name, dataroot=None, checkpoint=None: planner)
    out = tmp_path / "cl"
    assert main(["eval", "closed-loop", "--planner", "tps_drive", "--checkpoint", str(run / "stage2"), "--n-standard",
                 "1", "--duration", "6", "--mode", "log_replay", "--out", str(out), "--no-pictures", "--no-pdm"]) == 0
    assert json.loads((out / "results.json").read_text())["rollouts"][0]["planner"] in ("TPS-Drive", "TPS-Drive*")


# -- NAVSIM's scorer in the loop -------------------------------------------------------------------------------

def test_pdm_scores_along_a_rollout_and_pdm_closed_drives_the_loop(standard, tmp_path):
    """Per-step PDMS / EPDMS: the expert's plans score high and a plan through the verge low in the same scene;
    PDM-Closed, fed the record so far (constant-velocity futures), drives the scene without infraction."""
    from tpsdrive.closedloop.pdm import PDMClosedPlanner, per_step_scores

    expert = run_closed_loop(standard[0].build(), ExpertPlanner(), "log_replay", n_steps=80)
    rows = per_step_scores(expert.scenario, expert.record, expert.lights, expert.plans_local, tmp_path)
    assert [r["step"] for r in rows] == list(range(0, 80 - 40, 5))  # the plans with 4 s of recorded future
    assert min(r["v1_pdms"] for r in rows) > 0.8 and min(r["v2_dac"] for r in rows) == 1.0
    swerve = [(k, plan + np.array([0.0, 1.0, 0.0]) * np.arange(1, 9)[:, None] * 3.0) for k, plan in expert.plans_local]
    bad = per_step_scores(expert.scenario, expert.record, expert.lights, swerve, tmp_path)
    assert sum(r["v1_dac"] == 0.0 for r in bad) >= 0.75 * len(bad)
    assert np.mean([r["v1_pdms"] for r in bad]) < 0.3 < np.mean([r["v1_pdms"] for r in rows]) - 0.5
    m = run_closed_loop(standard[0].build(), PDMClosedPlanner(tmp_path), "reactive", n_steps=100).metrics
    assert sum(m.collisions.values()) == 0 and m.red_lights == 0 and m.off_road_s == 0 and m.route_completion > 0.95
