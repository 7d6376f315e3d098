"""The PDM rule profiles (eval/pdm/rules.py): one case per switch where the project's rule and navsim's part,
each asserting both sides, so a profile with that rule swapped fails.

Road and helpers: tests/pdm_scenes.py (ego lane on y = 0 driving +x, on route; oncoming lane on y = 3.5 m).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from pdm_scenes import LIMIT, agent, cruise, make_scene, rect, stop_at

from tpsdrive.cli import main
from tpsdrive.eval.pdm.comfort import COMFORT_CHECKS, comfort_checks, comfort_ok
from tpsdrive.eval.pdm.evaluate import scene_reference, score_scene, simulate
from tpsdrive.eval.pdm.rules import RULE_PROFILES, check_rules_version, rules_config
from tpsdrive.eval.pdm.scene import PDM_STEPS, PDMLane
from tpsdrive.eval.pdm.scorer import SceneGeometry, ego_areas, score_proposals
from tpsdrive.eval.pdm.tracker import STATE_DIM, StateIndex, initial_state
from tpsdrive.vehicle import PACIFICA

NAVSIM = ("navsim-v1", "navsim-v2")
T = np.arange(PDM_STEPS + 1) * 0.1


def _states(x: np.ndarray, y: np.ndarray, speed: float = LIMIT) -> np.ndarray:
    """(1, 41, STATE_DIM) rear-axle states along given positions, heading 0, constant speed."""
    s = np.zeros((1, PDM_STEPS + 1, STATE_DIM))
    s[0, :, StateIndex.X], s[0, :, StateIndex.Y], s[0, :, StateIndex.VX] = x, y, speed
    return s


def _raw(scene, states, profile: str):
    """The raw sub-scores (no EP normalisation, no human filter) of states under a profile's scorer."""
    return score_proposals(SceneGeometry(scene), states, rules_config(profile).scorer)


def _scored(scene, plan, profile: str, version: str) -> dict:
    cfg = rules_config(profile)
    geom = SceneGeometry(scene)
    return score_scene(scene, plan, None, version, scene_reference(scene, geom, None, cfg), cfg, geom)


def test_the_project_profile_is_the_default_config():
    from tpsdrive.eval.pdm.evaluate import PDMEvalConfig

    assert rules_config("project") == PDMEvalConfig()
    assert set(RULE_PROFILES) == {"project", *NAVSIM}


def test_initial_steering_is_zero_in_navsim_and_from_the_yaw_rate_in_the_project():
    ego = make_scene().ego
    ego.yaw_rate = 0.2
    want = math.atan(ego.vehicle.wheelbase * 0.2 / LIMIT)
    assert initial_state(ego, rules_config("project").tracker)[StateIndex.STEER] == pytest.approx(want)
    for name in NAVSIM:
        assert initial_state(ego, rules_config(name).tracker)[StateIndex.STEER] == 0.0


def test_simulated_lateral_acceleration_is_zero_in_navsim():
    plan = cruise()
    plan[:, 1] = 0.08 * plan[:, 0] ** 2 / 40  # a gentle left curve
    plan[:, 2] = np.arctan(0.16 * plan[:, 0] / 40)
    project = simulate(plan[None], make_scene().ego, rules_config("project").tracker)[0, 1:, StateIndex.AY]
    assert np.abs(project).max() > 0.1
    for name in NAVSIM:
        assert np.all(simulate(plan[None], make_scene().ego, rules_config(name).tracker)[0, 1:, StateIndex.AY] == 0.0)


def test_navsim_v2_comfort_takes_the_longitudinal_acceleration_at_the_box_centre():
    # 2.0 m/s^2 at the rear axle while turning at 0.6 rad/s: at the Pacifica's centre 2.0 + 1.461 * 0.36 = 2.53 > 2.40
    s = _states(np.zeros(41), np.zeros(41))
    s[0, :, StateIndex.AX], s[0, :, StateIndex.YAW_RATE], s[0, :, StateIndex.YAW] = 2.0, 0.6, 0.6 * T
    kw = dict(rear_axle_to_centre=PACIFICA.rear_axle_to_centre)
    assert not comfort_ok(s, rules=rules_config("navsim-v2").comfort, **kw)[0]
    assert comfort_ok(s, rules=rules_config("navsim-v1").comfort, **kw)[0]
    assert comfort_ok(s, rules=rules_config("project").comfort, **kw)[0]


def test_navsim_v1_comfort_pre_smooths_the_jerk_over_eight_rows():
    # an acceleration step: the whole-sequence fit (metrics.md) keeps |lon jerk| under 4.13, navsim v1's 8-row
    # pre-smoothing before the same whole-sequence derivative does not
    s = _states(np.zeros(41), np.zeros(41))
    s[0, :, StateIndex.AX] = np.where(T < 2.0, 0.0, -9.5)
    col = COMFORT_CHECKS.index("lon_jerk")
    assert comfort_checks(s, rules=rules_config("project").comfort)[0, col]
    assert not comfort_checks(s, rules=rules_config("navsim-v1").comfort)[0, col]


def test_passing_into_the_next_lane_is_multiple_lanes_in_navsim_only():
    # the ego lane split at x = 20 into two consecutive lane polygons; the box spans x = 20 at step ~17
    scene = make_scene()
    first = PDMLane("a", scene.lanes[0].centerline[scene.lanes[0].centerline[:, 0] <= 20], rect(-60, 20, -1.75, 1.75),
                    LIMIT, True, False)
    second = PDMLane("b", scene.lanes[0].centerline[scene.lanes[0].centerline[:, 0] >= 20], rect(20, 160, -1.75, 1.75),
                     LIMIT, True, False)
    scene.lanes[0:1] = [first, second]
    states = _states(LIMIT * T, np.zeros(41))
    geom = SceneGeometry(scene)
    assert not ego_areas(geom, states, rules_config("project").scorer.multiple_lanes).multiple_lanes.any()
    for name in NAVSIM:
        flags = ego_areas(geom, states, rules_config(name).scorer.multiple_lanes).multiple_lanes[0]
        assert flags.any() and not flags[0] and not flags[-1]


def test_against_traffic_inside_an_intersection_counts_in_navsim_v1_only():
    scene = make_scene()
    scene.intersections = [rect(-60, 160, -1.75, 5.25)]  # everything is an intersection
    states = _states(LIMIT * T, np.full(41, 3.5))  # the oncoming lane, off the route
    assert _raw(scene, states, "navsim-v1").ddc[0] == 0.0
    assert _raw(scene, states, "navsim-v2").ddc[0] == 1.0
    assert _raw(scene, states, "project").ddc[0] == 1.0


def test_navsim_v2_checks_ttc_up_to_step_31():
    # a parked car whose rear is reached by the 0.9-s projection from step 38 on, never by the ego itself
    ego_front = LIMIT * 4.0 + make_scene().ego.vehicle.front
    scene = make_scene(agents=[agent("parked", ego_front + 8.5 + 2.25, 0.0, 0.0)])
    states = simulate(cruise()[None], scene.ego)
    assert _raw(scene, states, "project").nc[0] == 1.0
    assert _raw(scene, states, "project").ttc[0] == 0.0
    assert _raw(scene, states, "navsim-v1").ttc[0] == 0.0
    assert _raw(scene, states, "navsim-v2").ttc[0] == 1.0


def test_navsim_lane_keeping_measures_from_the_route():
    # centred on a third lane (same direction, off the route) at y = -3.5 for the whole horizon
    scene = make_scene()
    scene.lanes.append(PDMLane("right", scene.lanes[0].centerline - [0.0, 3.5, 0.0], rect(-60, 160, -5.25, -1.75),
                               LIMIT, False, False))
    states = _states(LIMIT * T, np.full(41, -3.5))
    assert _raw(scene, states, "project").lk[0] == 1.0
    assert _raw(scene, states, "navsim-v2").lk[0] == 0.0


def test_navsim_lane_keeping_skips_intersection_steps_instead_of_restarting():
    # 0.8 m off the centre line throughout; the box centre is in an intersection at steps 19-21 only: 19 deviating
    # steps before, 19 after (each run < 20: LK 1 when the intersection restarts the run, 38 >= 20 when it is skipped)
    scene = make_scene()
    c = scene.ego.vehicle.rear_axle_to_centre
    scene.intersections = [rect(c + 18.5, c + 21.5, -1.75, 5.25)]
    states = _states(LIMIT * T, np.full(41, 0.8))
    assert _raw(scene, states, "project").lk[0] == 1.0
    assert _raw(scene, states, "navsim-v2").lk[0] == 0.0


def test_progress_of_a_colliding_plan_counts_in_navsim_v2_only():
    # cruising into a parked car 38 m ahead; the human and PDM-Closed stop behind it (28.6 m of progress)
    scene = make_scene(agents=[agent("parked", 38.0, 0.0, 0.0)], human=stop_at(28.0))
    for name, version, want_positive in (("project", "v2", False), ("project", "v1", False),
                                         ("navsim-v1", "v1", False), ("navsim-v2", "v2", True)):
        r = _scored(scene, cruise(), name, version)
        assert r["nc"] == 0.0 and r["pdms" if version == "v1" else "epdms"] == 0.0
        assert (r["ep"] > 0.5) == want_positive, (name, version, r["ep"])


def test_navsim_scores_the_human_alone_so_its_past_is_never_forgiven():
    # a swerve in the ego's past (-1.5 .. -0.8 s): every plan's HC fails, the human's too when it is scored with
    # its past (project: forgiven, HC 1); navsim scores the human without a past (HC 1, nothing to forgive)
    scene = make_scene()
    past = scene.ego.past
    swerve = (past[:, 0] >= -1.5) & (past[:, 0] <= -0.8)
    past[swerve, 3] = 0.3 * np.sin(2 * np.pi * (past[swerve, 0] + 1.5) / 0.7)
    assert _scored(scene, cruise(), "project", "v2")["hc"] == 1.0
    assert _scored(scene, cruise(), "navsim-v2", "v2")["hc"] == 0.0


def test_a_profile_scores_its_own_version_only():
    check_rules_version("project", "v1")
    check_rules_version("navsim-v2", "v2")
    with pytest.raises(ValueError, match="navsim-v1 scores --version v1"):
        check_rules_version("navsim-v1", "v2")
    with pytest.raises(ValueError, match="--rules 'navsim-v3'"):
        rules_config("navsim-v3")


def test_eval_pdm_cli_refuses_a_profile_with_the_other_version(tmp_path, capsys):
    rc = main(["eval", "pdm", "--scenes", str(tmp_path / "s.json"), "--trajectories", str(tmp_path / "t.json"),
               "--version", "v1", "--rules", "navsim-v2"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc != 0 and len(err) == 1 and "--rules navsim-v2 scores --version v2" in err[0]


def test_navsim_never_forgives_hc_even_when_the_human_is_uncomfortable():
    # the human brakes harshly (its own comfort fails); navsim scores it without a past, so its HC is 1 and the
    # agent's (the same brake) is not forgiven; the project scores the human's HC on the past too and forgives it
    scene = make_scene(v0=14.0, human=stop_at(8.0, v0=14.0))
    plan = stop_at(8.0, v0=14.0)
    assert _scored(scene, plan, "project", "v2")["hc"] == 1.0
    assert _scored(scene, plan, "navsim-v2", "v2")["hc"] == 0.0


def test_navsim_history_rows_run_to_the_current_frame_minus_one_sample():
    from tpsdrive.eval.pdm.comfort import navsim_history_rows

    times = np.round(np.arange(-20, 0) * 0.1, 1)  # -2.0 .. -0.1 s
    rows = navsim_history_rows(times)
    assert times[rows].tolist() == np.round(np.arange(-15, -1) * 0.1, 1).tolist()  # -1.5 .. -0.2 s, 14 rows


def test_navsim_ddc_window_holds_eleven_displacements():
    # 1.9 m/s along the oncoming lane for the whole horizon: 10 steps of it are 1.9 m (< 2: DDC 1), 11 are 2.09 m
    states = _states(1.9 * T, np.full(41, 3.5), speed=1.9)
    assert _raw(make_scene(), states, "project").ddc[0] == 1.0
    assert _raw(make_scene(), states, "navsim-v2").ddc[0] == 0.5


def _truck_beside():
    """A truck across the road 5.5 m ahead and 3.5 m left of the rear axle (its near side overlaps the ego's lane):
    the bearing, 32.5 deg, is neither ahead (< 30) nor behind; the ego's box reaches it only when projected 0.3 s
    ahead at 10 m/s. States: the ego held at the origin at 10 m/s (the scorer takes any states)."""
    truck = agent("truck", 5.5, 3.5, 0.0, length=8.0, width=1.9, yaw=np.pi / 2)
    return truck, _states(np.zeros(41), np.zeros(41), speed=10.0)


def test_navsim_tests_ttcs_intersection_at_the_rear_axle():
    truck, states = _truck_beside()
    scene = make_scene(agents=[truck])
    c = scene.ego.vehicle.rear_axle_to_centre
    scene.intersections = [rect(-1.0, c / 2, -1.75, 1.75)]  # holds the rear axle, not the box centre
    assert _raw(scene, states, "project").nc[0] == 1.0
    assert _raw(scene, states, "project").ttc[0] == 1.0  # not "in an intersection": a lateral object is fine
    assert _raw(scene, states, "navsim-v2").ttc[0] == 0.0


def test_navsim_ttc_lets_an_objects_first_hit_decide():
    # first the truck is hit while lateral (no infraction: navsim skips it from then on); from step 20 the ego is
    # turned 0.6 rad toward it, so the projected hits are ahead: an infraction for the project
    truck, states = _truck_beside()
    states[0, 20:, StateIndex.YAW] = 0.6
    scene = make_scene(agents=[truck])
    assert _raw(scene, states, "project").ttc[0] == 0.0
    assert _raw(scene, states, "navsim-v2").ttc[0] == 1.0
