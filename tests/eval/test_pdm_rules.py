"""PDM scorer: one hand-built scene per rule of docs/metrics.md §3, each with its expected sub-score.

The road (ego frame at t, x forward, y left): a straight two-lane road along x in [-60, 160] m;
the ego's lane centred on y = 0 (driving +x, on the route), the oncoming lane on y = 3.5 m
(driving -x, off the route), lanes 3.5 m wide, the drivable area y in [-1.75, 5.25] m (the
kerb at y = -1.75). Speed limit 10 m/s. Every plan is 8 poses at 0.5 s.
"""

from __future__ import annotations

import numpy as np
import pytest
from pdm_scenes import CFG, LIMIT, PLAN_T, agent, cruise, line, make_scene, rect, score, stop_at

from tpsdrive.eval.pdm.evaluate import scene_reference, simulate
from tpsdrive.eval.pdm.scene import PDM_STEPS, PDMLane
from tpsdrive.eval.pdm.scorer import SceneGeometry, score_proposals


def test_empty_road_at_the_speed_limit_scores_one():
    scene = make_scene()
    for version, name in (("v1", "pdms"), ("v2", "epdms")):
        r = score(scene, cruise(), version, previous_plan=None)
        assert r[name] == pytest.approx(1.0), r


def test_through_a_stopped_car_ahead_is_an_at_fault_collision():
    scene = make_scene(agents=[agent("parked", 20.0, 0.0, 0.0)], human=stop_at(12.0))
    r = score(scene, cruise())
    assert r["nc"] == 0.0 and r["pdms"] == 0.0
    assert score(scene, stop_at(12.0))["nc"] == 1.0  # stopping behind it is fine


def test_rear_ended_while_stopped_is_not_at_fault():
    # the ego stands still; a car from behind at 8 m/s runs into it
    scene = make_scene(v0=0.0, agents=[agent("tailgater", -15.0, 0.0, 8.0)], human=np.zeros((8, 3)))
    r = score(scene, np.zeros((8, 3)))
    assert r["nc"] == 1.0, r


def test_static_object_collision_scores_half():
    scene = make_scene(agents=[agent("cone", 25.0, 0.0, 0.0, category="static", length=0.5, width=0.5)],
                       human=stop_at(15.0))
    assert score(scene, cruise())["nc"] == 0.5


def test_corner_over_the_kerb_fails_dac():
    drift = cruise()
    drift[:, 1] = -np.linspace(0.2, 2.0, 8)  # toward the kerb at y = -1.75
    r = score(make_scene(), drift)
    assert r["dac"] == 0.0 and r["pdms"] == 0.0
    assert score(make_scene(), cruise())["dac"] == 1.0


def test_running_a_red_light_fails_tlc_and_green_passes():
    connector = PDMLane("junction", line(30, 45, 0.0, 0.0), rect(30, 45, -1.75, 1.75), LIMIT, True, True, light="L")
    for state, expected in (("red", 0.0), ("green", 1.0)):
        scene = make_scene(lights={"L": [state] * (PDM_STEPS + 1)}, extra_lanes=[connector], human=stop_at(25.0))
        r = score(scene, cruise(), "v2")
        assert r["tlc"] == expected, (state, r)


def test_driving_against_the_lane_direction_fails_ddc():
    plan = cruise()
    plan[:, 1] = np.minimum(3.5, 3.5 * PLAN_T / 1.0)  # into the oncoming lane within 1 s, then stay
    r = score(make_scene(), plan, "v2")
    assert r["ddc"] == 0.0 and r["epdms"] == 0.0, r
    # a brief, smooth excursion at 4 m/s: 2..6 m against traffic in the worst 1 s window
    y = 3.5 * np.sin(np.pi * PLAN_T / 4) ** 2
    heading = np.arctan2(3.5 * np.pi / 4 * np.sin(np.pi * PLAN_T / 2), 4.0)
    brief = np.column_stack([4.0 * PLAN_T, y, heading])
    assert score(make_scene(v0=4.0), brief, "v2")["ddc"] == 0.5


def _kinked_centre_line(x0: float, x1: float, dy: float) -> np.ndarray:
    """The ego lane's centre line, shifted sideways by dy on x in [x0, x1] (the ego drives straight at y = 0)."""
    c = line(-60, 160, 0.0, 0.0)
    c[(c[:, 0] >= x0) & (c[:, 0] <= x1), 1] = dy
    return c


@pytest.mark.parametrize("x1, expected", [(25.0, 0.0), (10.0, 1.0)])
def test_off_the_centre_line_for_two_seconds_fails_lk(x1, expected):
    # 0.8 m off the centre line from x = 0 to x1: 2.5 s (LK 0) or 1 s (LK 1) at 10 m/s. The raw
    # sub-score: the human (driving straight too) would make the v2 filter forgive it.
    scene = make_scene()
    scene.lanes[0].centerline = _kinked_centre_line(0.0, x1, -0.8)
    states = simulate(cruise()[None], scene.ego)
    assert score_proposals(SceneGeometry(scene), states).lk[0] == expected


def test_harsh_brake_fails_comfort():
    r = score(make_scene(v0=14.0), stop_at(8.0, v0=14.0))  # about -12 m/s²
    assert r["c"] == 0.0
    assert score(make_scene(), cruise())["c"] == 1.0


def test_jumpy_replan_fails_ec():
    scene = make_scene(previous_pose=np.array([-5.0, 0.0, 0.0]))  # 0.5 s ago, 5 m back, at 10 m/s
    assert score(scene, cruise(), "v2", previous_plan=cruise())["ec"] == 1.0
    assert score(scene, cruise(), "v2", previous_plan=stop_at(6.0))["ec"] == 0.0


def test_tailgating_fails_ttc_without_a_collision():
    scene = make_scene(agents=[agent("lead", 7.5, 0.0, LIMIT)])  # same speed, 5 m bumper gap
    r = score(scene, cruise())
    assert r["nc"] == 1.0 and r["ttc"] == 0.0


def test_progress_is_normalised_by_the_reference():
    scene = make_scene(v0=5.0)
    ref = scene_reference(scene, SceneGeometry(scene), None, CFG)["ref_raw_progress"]["v1"]
    slow = score(scene, cruise(v=5.0))  # the reference speeds up toward the limit: it goes further
    assert ref > slow["progress_m"] > 5.0
    assert slow["ep"] == pytest.approx(slow["progress_m"] / ref, abs=1e-9)
    assert score(scene, cruise(v=9.0))["ep"] == 1.0  # beating the reference: normalised by itself


def test_human_filter_forgives_what_the_human_did_too():
    connector = PDMLane("junction", line(30, 45, 0.0, 0.0), rect(30, 45, -1.75, 1.75), LIMIT, True, True, light="L")
    scene = make_scene(lights={"L": ["red"] * (PDM_STEPS + 1)}, extra_lanes=[connector])  # human cruises through
    r = score(scene, cruise(), "v2")
    assert r["tlc"] == 1.0 and score(scene, cruise(), "v1")["pdms"] == pytest.approx(1.0)
