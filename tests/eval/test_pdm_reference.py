"""PDM-Closed reference proposals (tpsdrive.eval.pdm.reference) on tiny hand-built scenes.

The road: two straight lanes along +x, 3.5 m wide, the ego lane (on route, 15 m/s) centred on
y = 0 and a faster left lane (20 m/s, not on route) on y = 3.5; the route is the ego lane's
centre line from x = -20 to 200 m. Ego at the origin, heading 0, 8 m/s unless a test says.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from tpsdrive.vehicle import NUSCENES_CAR

from tpsdrive.eval.pdm.reference import (
    PDMClosedConfig,
    ego_lane_speed_limit,
    interp_rows,
    pdm_closed_proposals,
    polyline_arclength,
    poses_at_arclength,
    project_onto_polyline,
    rollout_pdm_closed,
)
from tpsdrive.eval.pdm.scene import PDM_STEPS, PDMAgent, PDMEgo, PDMLane, PDMScene

CFG = PDMClosedConfig()
LIMIT = 15.0
CAR_LENGTH, CAR_WIDTH = 4.5, 1.9


def straight(x0: float, x1: float, y: float = 0.0, step: float = 1.0) -> np.ndarray:
    xs = np.arange(x0, x1 + 1e-9, step)
    return np.stack([xs, np.full_like(xs, y), np.zeros_like(xs)], axis=1)


def lane(token: str, y: float, limit: float, on_route: bool, x0: float = -20.0, x1: float = 200.0,
         light: str | None = None) -> PDMLane:
    h = 1.75
    poly = np.array([[x0, y - h], [x1, y - h], [x1, y + h], [x0, y + h]])
    return PDMLane(token, straight(x0, x1, y), poly, limit, on_route, is_connector=light is not None, light=light)


def car(token: str, x: float, y: float, vx: float = 0.0, category: str = "vehicle") -> PDMAgent:
    states = np.tile([x, y, 0.0, vx, 0.0], (PDM_STEPS + 1, 1)).astype(float)
    states[:, 0] += vx * 0.1 * np.arange(PDM_STEPS + 1)
    return PDMAgent(token, category, CAR_LENGTH, CAR_WIDTH, states)


def make_scene(agents=(), lanes=None, route=None, lights=None, v0: float = 8.0) -> PDMScene:
    lanes = [lane("ego", 0.0, LIMIT, True), lane("left", 3.5, 20.0, False)] if lanes is None else lanes
    return PDMScene(token="t", ego=PDMEgo(np.array([v0, 0.0]), np.zeros(2), 0.0), drivable_area=[], lanes=lanes,
                    intersections=[], route_centerline=straight(-20, 200) if route is None else route,
                    lights={} if lights is None else lights, agents=list(agents), human=np.zeros((8, 3)))


def rows_with(roll, fraction=None, offset=None) -> np.ndarray:
    sel = np.ones(len(roll.speed_fraction), dtype=bool)
    if fraction is not None:
        sel &= np.isclose(roll.speed_fraction, fraction)
    if offset is not None:
        sel &= np.isclose(roll.lateral_offset, offset)
    return np.flatnonzero(sel)


def front_x(roll) -> np.ndarray:
    """(P, T + 1) x of the ego's front bumper (straight road, heading ~ 0)."""
    return roll.poses[..., 0] + NUSCENES_CAR.front * np.cos(roll.poses[..., 2])


# --- config ---
def test_config_defaults_and_validation():
    assert CFG.speed_fractions == (0.2, 0.4, 0.6, 0.8, 1.0) and CFG.lateral_offsets == (0.0, -1.0, 1.0)
    assert (CFG.min_gap_m, CFG.headway_s, CFG.accel_max, CFG.decel_max, CFG.exponent) == (1.0, 1.5, 1.5, 3.0, 10.0)
    cfg = PDMClosedConfig(speed_fractions=[0.5, 1.0], lateral_offsets=[0.0])
    assert cfg.speed_fractions == (0.5, 1.0) and cfg.num_proposals == 2
    table = CFG.proposal_table
    assert table.shape == (15, 2)
    np.testing.assert_allclose(table[:5], np.stack([CFG.speed_fractions, np.zeros(5)], 1))  # offset-major
    np.testing.assert_allclose(table[5:10, 1], -1.0)
    bad = [("speed_fractions", ()), ("speed_fractions", (0.5, -0.1)), ("lateral_offsets", (0.0, 0.0)),
           ("lateral_offsets", (np.nan,)), ("min_gap_m", 0.0), ("headway_s", -1.0), ("exponent", float("inf")),
           ("steps", 0), ("dt_s", 0)]
    for name, value in bad:
        with pytest.raises(ValueError, match=name):
            PDMClosedConfig(**{name: value})


# --- geometry helpers ---
def test_polyline_helpers():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])  # east, then north
    s = polyline_arclength(xy)
    np.testing.assert_allclose(s, [0, 10, 20])
    station, lateral = project_onto_polyline(np.array([[5.0, 1.0], [11.0, 5.0], [-3.0, -2.0], [10.0, 14.0]]), xy, s)
    np.testing.assert_allclose(station, [5.0, 15.0, -3.0, 24.0])  # last two on the end rays
    np.testing.assert_allclose(lateral, [1.0, -1.0, -2.0, 0.0])
    station, _ = project_onto_polyline(np.array([-3.0, -2.0]), xy, s, extend=False)
    assert station == 0.0
    # the windowed search agrees with the full one near a dense, curved polyline
    phi = np.linspace(0, 3, 400)
    arc = np.stack([20 * np.sin(phi), 20 * (1 - np.cos(phi))], 1)
    s_arc = polyline_arclength(arc)
    pts = arc[np.random.default_rng(0).integers(0, 400, 300)] + np.random.default_rng(1).normal(0, 2.0, (300, 2))
    full, fast = project_onto_polyline(pts, arc, s_arc), project_onto_polyline(pts, arc, s_arc, window=8)
    np.testing.assert_allclose(np.stack(fast), np.stack(full), atol=1e-9)
    heading = np.array([0.0, np.pi / 4, np.pi / 2])
    np.testing.assert_allclose(poses_at_arclength(xy, heading, s, np.array([5.0, 15.0, 25.0])),
                               [[5, 0, np.pi / 8], [10, 5, 3 * np.pi / 8], [10, 15, np.pi / 2]])
    out = interp_rows(np.array([[0.5, 3.0], [-1.0, 1.5]]), np.array([[0.0, 1.0, 2.0], [0.0, 2.0, 4.0]]),
                      np.arange(6.0).reshape(2, 3, 1))
    np.testing.assert_allclose(out[..., 0], [[0.5, 2.0], [3.0, 3.75]])


# --- free road ---
def test_shapes_start_pose_and_free_road():
    roll = rollout_pdm_closed(make_scene(v0=5.0))
    poses = pdm_closed_proposals(make_scene(v0=5.0))
    assert poses.shape == (15, PDM_STEPS + 1, 3) == roll.poses.shape
    np.testing.assert_allclose(poses, roll.poses)
    np.testing.assert_allclose(poses[:, 0], 0.0, atol=1e-12)
    assert roll.speed_limit == LIMIT  # the ego lane's, not the faster left lane's
    np.testing.assert_allclose(roll.target_speed, roll.speed_fraction * LIMIT)
    assert (np.diff(roll.progress, axis=1) >= 0).all() and (np.diff(poses[..., 0], axis=1) > 0).all()
    assert (roll.speed >= 0).all()
    np.testing.assert_allclose(np.diff(roll.progress, axis=1), roll.speed[:, :-1] * CFG.dt_s)  # explicit Euler
    fast = rows_with(roll, fraction=1.0)
    assert (np.diff(roll.speed[fast], axis=1) > 0).all()  # accelerates toward the limit ...
    assert (roll.speed[fast] <= LIMIT).all() and roll.speed[fast, -1].min() > 9.0  # ... never above it
    assert (np.diff(roll.speed[fast], axis=1) <= CFG.accel_max * CFG.dt_s + 1e-12).all()
    slow = rows_with(roll, fraction=0.2)  # target 3 m/s < 5 m/s: brakes, at most decel_max, to about 3
    assert (np.diff(roll.speed[slow], axis=1) >= -CFG.decel_max * CFG.dt_s - 1e-12).all()
    np.testing.assert_allclose(roll.speed[slow, -1], 3.0, atol=0.1)
    # the pose spacing is the progress step (straight road, after the blend)
    step = np.linalg.norm(np.diff(poses[:, 25:, :2], axis=1), axis=-1)
    np.testing.assert_allclose(step, np.diff(roll.progress[:, 25:], axis=1), rtol=1e-3, atol=1e-3)


def test_speed_limit_lookup():
    assert ego_lane_speed_limit(make_scene(), 15.0) == LIMIT
    off_lanes = [lane("a", 10.0, 12.0, True), lane("b", 13.5, 18.0, True), lane("c", 17.0, 25.0, False)]
    assert ego_lane_speed_limit(make_scene(lanes=off_lanes), 15.0) == 18.0  # none contains the ego
    assert ego_lane_speed_limit(make_scene(lanes=[lane("c", 17.0, 25.0, False)]), 11.0) == 11.0
    both = [lane("off", 0.0, 9.0, False), lane("on", 0.5, 13.0, True)]  # on-route lane first
    assert ego_lane_speed_limit(make_scene(lanes=both), 15.0) == 13.0


def test_offset_paths_blend_from_an_off_centre_ego():
    # route 0.6 m to the ego's right, rotated by 0.05 rad: the ego starts off the centre line
    yaw = 0.05
    base = straight(-20, 200)
    rot = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    route = np.concatenate([base[:, :2] @ rot.T + [0.0, -0.6], np.full((len(base), 1), yaw)], axis=1)
    roll = rollout_pdm_closed(make_scene(route=route, lanes=[], v0=5.0))
    np.testing.assert_allclose(roll.poses[:, 0], 0.0, atol=1e-9)  # row 0 = the ego pose, heading too
    blend = max(CFG.blend_min_m, CFG.blend_time_s * 5.0)
    done = roll.progress[:, -1] > blend + 1.0
    assert done.sum() >= 10
    rel = roll.poses[done, -1, :2] - [0.0, -0.6]
    lateral = -rel[:, 0] * np.sin(yaw) + rel[:, 1] * np.cos(yaw)
    np.testing.assert_allclose(lateral, roll.lateral_offset[done], atol=0.1)
    np.testing.assert_allclose(roll.poses[done, -1, 2], yaw, atol=1e-3)
    # the blend (1.6 m sideways over 10 m for the -1 m path) keeps the yaw rate under HC's 0.95 rad/s
    assert np.abs(np.diff(roll.poses[..., 2], axis=1)).max() / CFG.dt_s < 0.95


def test_curved_route_heading_matches_tangent():
    radius = 30.0  # left turn about (0, radius), the ego on the circle at the origin
    phi = np.arange(-0.3, 2.5, 0.5 / radius)
    route = np.stack([radius * np.sin(phi), radius * (1 - np.cos(phi)), phi], axis=1)
    roll = rollout_pdm_closed(make_scene(route=route, lanes=[], v0=6.0))
    assert roll.speed_limit == CFG.fallback_speed_limit
    x, y, heading = roll.poses[..., 0], roll.poses[..., 1], roll.poses[..., 2]
    tangent = np.arctan2(x, radius - y)
    r = np.hypot(x, y - radius)
    centre = rows_with(roll, offset=0.0)
    np.testing.assert_allclose(heading[centre], tangent[centre], atol=5e-3)
    np.testing.assert_allclose(r[centre], radius, atol=0.02)
    assert tangent[centre, -1].max() > 1.0  # really around the bend (> 57 deg)
    blend = max(CFG.blend_min_m, CFG.blend_time_s * 6.0)
    after = roll.progress > blend + 1.0
    d = np.broadcast_to(roll.lateral_offset[:, None], r.shape)
    np.testing.assert_allclose(r[after], radius - d[after], atol=0.1)  # left offset = smaller radius
    np.testing.assert_allclose(heading[after], tangent[after], atol=1e-2)


# --- obstacles ---
LONG = PDMClosedConfig(steps=300)  # 30 s: long enough for every proposal to come to rest


def test_stopped_car_in_lane_stops_every_proposal():
    roll = rollout_pdm_closed(make_scene([car("c", 30.0, 0.0)]))
    gap = (30.0 - CAR_LENGTH / 2) - front_x(roll)  # (P, T + 1) bumper to rear bumper
    assert gap.min() >= CFG.min_gap_m - 0.1  # never closer than IDM's standstill gap
    free = rollout_pdm_closed(make_scene())
    assert (roll.speed[:, -1] < free.speed[:, -1]).all() and (roll.speed[:, -1] < 3.0).all()  # braking to rest
    # run on, IDM comes to rest at its standstill gap behind the car
    roll = rollout_pdm_closed(make_scene([car("c", 30.0, 0.0)]), LONG)
    gap = (30.0 - CAR_LENGTH / 2) - front_x(roll)
    assert gap.min() >= CFG.min_gap_m - 0.1
    np.testing.assert_allclose(gap[:, -1], CFG.min_gap_m, atol=0.2)
    assert roll.speed[:, -1].max() < 0.05


def test_partly_blocking_car_stops_only_the_proposals_it_blocks():
    # a stopped car 1.3 m right of the centre line: the centre and -1 m paths hit it (|dy| < 0.925 +
    # 0.95 m); the +1 m path clears it (2.3 m) and drives as on the empty road
    blocked = rollout_pdm_closed(make_scene([car("c", 30.0, -1.3)]))
    free = rollout_pdm_closed(make_scene())
    left = rows_with(blocked, offset=1.0)
    np.testing.assert_allclose(blocked.poses[left], free.poses[left])
    assert front_x(blocked)[left].max() > 40.0
    others = np.setdiff1d(np.arange(15), left)
    assert ((30.0 - CAR_LENGTH / 2) - front_x(blocked)[others]).min() >= CFG.min_gap_m - 0.1


def test_objects_are_forecast_at_constant_velocity_from_k0():
    stopped_now = car("c", 30.0, 0.0)
    stopped_now.states[1:, 1] = 20.0  # its ground-truth future leaves the road: not read
    absent_now = car("d", 25.0, 0.0)
    absent_now.states[0] = np.nan  # appears later: unknown to the planner
    roll = rollout_pdm_closed(make_scene([stopped_now]), LONG)
    assert front_x(roll).max() < 30.0 - CAR_LENGTH / 2 and roll.speed[:, -1].max() < 0.05
    roll = rollout_pdm_closed(make_scene([absent_now]))
    free = rollout_pdm_closed(make_scene())
    np.testing.assert_allclose(roll.poses, free.poses)
    # a leader at the ego's speed, 25 m ahead: followed at no less than the minimum gap, not stopped for
    roll = rollout_pdm_closed(make_scene([car("lead", 25.0, 0.0, vx=8.0)]))
    lead_rear = 25.0 + 8.0 * CFG.dt_s * np.arange(PDM_STEPS + 1) - CAR_LENGTH / 2
    assert (lead_rear - front_x(roll)).min() > CFG.min_gap_m
    assert roll.speed[rows_with(roll, fraction=1.0), -1].min() > 6.0


def test_object_overlapping_the_ego_at_k0_is_ignored():
    roll = rollout_pdm_closed(make_scene([car("on_us", 1.0, 0.0)]))
    np.testing.assert_allclose(roll.poses, rollout_pdm_closed(make_scene()).poses)


def lit_scene(states, connector_from=(20.0, 0.0), connector_to=(40.0, 0.0), **kw) -> PDMScene:
    (x0, y0), (x1, y1) = connector_from, connector_to
    n = 21
    cl = np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n), np.full(n, np.arctan2(y1 - y0, x1 - x0))], 1)
    poly = np.array([[min(x0, x1) - 1.75, min(y0, y1) - 1.75], [max(x0, x1) + 1.75, min(y0, y1) - 1.75],
                     [max(x0, x1) + 1.75, max(y0, y1) + 1.75], [min(x0, x1) - 1.75, max(y0, y1) + 1.75]])
    conn = PDMLane("conn", cl, poly, LIMIT, True, True, light="L")
    return make_scene(lanes=[lane("ego", 0.0, LIMIT, True, x1=20.0), conn, lane("next", 0.0, LIMIT, True, x0=40.0)],
                      lights={"L": list(states)}, **kw)


def test_red_light_stops_before_the_connector_and_green_goes():
    red = rollout_pdm_closed(lit_scene(["red"] * 41))
    assert front_x(red).max() <= 20.0 - CFG.min_gap_m + 0.1  # stops before the entry
    red = rollout_pdm_closed(lit_scene(["red"] * 41), LONG)  # the last state is held beyond 4 s
    np.testing.assert_allclose(front_x(red)[:, -1], 20.0 - CFG.min_gap_m, atol=0.2)
    assert red.speed[:, -1].max() < 0.05
    for go in ("green", "yellow", "unknown"):  # only red stops
        roll = rollout_pdm_closed(lit_scene([go] * 41))
        np.testing.assert_allclose(roll.poses, rollout_pdm_closed(make_scene()).poses)
        assert front_x(roll)[rows_with(roll, fraction=1.0)].min(axis=0)[-1] > 30.0
    # red until 2 s, then green: stopped, then drives off (read at the step); held at k = 0: stays
    states = ["red"] * 20 + ["green"] * 21
    roll = rollout_pdm_closed(lit_scene(states))
    fast = rows_with(roll, fraction=1.0)
    assert roll.speed[fast, 19].max() < 4.0 and (roll.speed[fast, -1] > roll.speed[fast, 25]).all()
    held = rollout_pdm_closed(lit_scene(states), PDMClosedConfig(lights_at_step=False))
    assert front_x(held).max() <= 20.0
    # a red light that turns red once the bumper is past the entry is not an obstacle
    late = rollout_pdm_closed(lit_scene(["green"] * 30 + ["red"] * 11))
    np.testing.assert_allclose(late.poses[fast], rollout_pdm_closed(make_scene()).poses[fast])


def test_red_light_of_a_crossing_lane_is_ignored():
    crossing = rollout_pdm_closed(lit_scene(["red"] * 41, connector_from=(30.0, -20.0), connector_to=(30.0, 20.0)))
    np.testing.assert_allclose(crossing.poses, rollout_pdm_closed(make_scene()).poses)


def test_route_end_stops_the_reference():
    short = make_scene(route=straight(-20, 30))
    roll = rollout_pdm_closed(short, LONG)
    assert front_x(roll).max() <= 30.0 - CFG.min_gap_m + 0.1 and roll.speed[:, -1].max() < 0.05
    # switched off, the short route is followed on along its end ray as the long one is
    no_end = PDMClosedConfig(stop_at_route_end=False)
    np.testing.assert_allclose(rollout_pdm_closed(short, no_end).poses, rollout_pdm_closed(make_scene(), no_end).poses,
                               atol=1e-9)
    # the end of the 200 m route already holds the 1.0 proposal back a little (IDM's s* term, as in
    # PDM-Closed, where the centre line ends some hundred metres ahead)
    fast = rows_with(roll, fraction=1.0)
    assert (rollout_pdm_closed(make_scene()).progress[fast, -1]
            < rollout_pdm_closed(make_scene(), no_end).progress[fast, -1]).all()


# --- speed ---
def busy_scene(n_agents: int = 30, seed: int = 0) -> PDMScene:
    rng = np.random.default_rng(seed)
    agents = [car(f"a{i}", rng.uniform(-40, 120), rng.choice([0.0, 3.5, -3.5]) + rng.normal(0, 0.3),
                  vx=rng.uniform(0, 12), category=rng.choice(["vehicle", "static", "bicycle"]))
              for i in range(n_agents)]
    return lit_scene(["red"] * 10 + ["green"] * 31, agents=agents)


def test_busy_scene_timing():
    scene = busy_scene()
    poses = pdm_closed_proposals(scene)
    assert poses.shape == (15, 41, 3) and np.isfinite(poses).all()
    times = []
    for _ in range(20):
        t0 = time.perf_counter()
        pdm_closed_proposals(scene)
        times.append(time.perf_counter() - t0)
    best = min(times)
    print(f"pdm_closed_proposals, 30 agents: best {best * 1e3:.2f} ms, median {np.median(times) * 1e3:.2f} ms")
    assert best < 0.05
