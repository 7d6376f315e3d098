"""The driver model: car-following, red lights, yielding at crosswalks (on hand-set situations)."""

import numpy as np

from tpsdrive.data.world.layout import LayoutConfig, SignalPlan, generate_layout
from tpsdrive.data.world.scenario import _attribute
from tpsdrive.data.world.traffic import Agent, Route, TrafficSimulator, connector_conflicts, lanes_to_route_tokens


def _road():
    road = generate_layout(np.random.default_rng(3), LayoutConfig(lanes_per_direction=(1,), curve_prob=0.0), "t", kind="4way")
    return road


def _entry(road, arm=0):
    return next(lane for lane in road.entry_lanes() if lane.arm == arm)


def _car(i, route, s, v, **kw):
    ag = Agent(id=i, cls="car", size=(4.5, 1.9, 1.6), kind="vehicle", route=route, s=s, v=v, v_des=10.0, **kw)
    ag.pose = route.pose(s)
    return ag


def _run(road, agents, seconds):
    sim = TrafficSimulator(road, agents, connector_conflicts(road))
    return sim.run(int(seconds * 10), np.random.default_rng(0), _attribute)


def test_follower_stops_behind_a_stopped_car():
    road = _road()
    entry = _entry(road)
    route = Route.from_lanes(road, lanes_to_route_tokens(road, entry, "straight", np.random.default_rng(0)))
    leader = Agent(id=1, cls="car", size=(4.5, 1.9, 1.6), kind="static", pose=route.pose(60.0))
    h = _run(road, [_car(0, route, 10.0, 10.0), leader], 15)
    gap = 60.0 - h.front_s[:, 0] - 4.5 / 2
    assert gap.min() > 1.0, "the follower must stop short of the stopped car"
    assert h.speed[-1, 0] < 0.1 and gap[-1] < 6.0, "and it must close up to a normal standstill gap"


def test_red_light_stops_the_car_and_green_releases_it():
    road = _road()
    entry = _entry(road)
    route = Route.from_lanes(road, lanes_to_route_tokens(road, entry, "straight", np.random.default_rng(0)))
    stop = route.stops[0]
    group = next(lt.group for lt in road.lights if lt.token == stop.light)
    # Plan: group 0 green 0-8 s, yellow 8-11, all-red 11-13, group 1 green 13-21, ... (cycle 26 s).
    # The offset makes the car's group red for the first 13 s whichever group it is.
    road.signal = SignalPlan(green_s=(8.0, 8.0), offset_s=13.0 if group == 0 else 0.0)
    h = _run(road, [_car(0, route, stop.s - 60.0, 9.0)], 30)
    red = h.light_states[stop.light] == "red"
    assert red[:129].all() and not red[131]
    front = h.front_s[:, 0]
    crossing = (front[:-1] < stop.s) & (front[1:] >= stop.s)
    assert crossing.sum() == 1, "the car crosses the stop line once"
    assert not (crossing & red[1:]).any(), "never at red"
    assert front[129] < stop.s and h.speed[125, 0] < 0.1, "it waits at the line while red"
    assert front[-1] > stop.s + 10.0, "and goes on once the light turns green"


def test_car_yields_to_a_pedestrian_on_the_crosswalk():
    road = generate_layout(np.random.default_rng(5), LayoutConfig(lanes_per_direction=(1,)), "c", kind="corridor")
    entry = next(lane for lane in road.entry_lanes() if lane.arm == 0)
    route = Route.from_lanes(road, [entry.token])
    cw = road.crosswalks[0]
    a, b = route.crosswalks[cw.token]
    (lx, ly), (rx, ry) = cw.line
    ped_route = Route.from_polyline(np.array([[lx, ly], [rx, ry]]))
    ped = Agent(id=1, cls="pedestrian", size=(0.7, 0.7, 1.7), kind="pedestrian", route=ped_route, s=0.0, v=1.2, v_des=1.2)
    ped.pose = ped_route.pose(0.0)
    ped.crossing[cw.token] = (0.5, ped_route.length - 0.5)
    car = _car(0, route, a - 45.0, 10.0)
    h = _run(road, [car, ped], 12)
    on_crosswalk = (h.front_s[:, 0] >= a) & (h.front_s[:, 0] - 4.5 <= b)
    ped_in_road = h.present[:, 1] & (np.arange(len(h.x)) * 0.1 * 1.2 < ped_route.length - 0.5)
    assert not (on_crosswalk & ped_in_road).any(), "the car never occupies the crosswalk while the pedestrian crosses"
    assert h.speed[:, 0].min() < 0.5


def test_route_crosswalk_intervals_and_pose_interpolation():
    road = _road()
    route = Route.from_lanes(road, lanes_to_route_tokens(road, _entry(road), "left", np.random.default_rng(0)))
    assert len(route.crosswalks) == 2  # its own arm's crosswalk, then the exit arm's
    (a1, b1), (a2, b2) = sorted(route.crosswalks.values())
    assert 2.5 < b1 - a1 < 3.6 and a1 > route.stops[0].s  # 3 m wide, after the stop line
    x, y, yaw = route.pose(route.length / 2)
    i = route.index(route.length / 2)
    assert np.hypot(x - route.xy[i, 0], y - route.xy[i, 1]) < 0.2
    assert route.stops[0].turn == "left"


def test_a_route_through_points_has_the_curve_s_curvature_and_keeps_its_stops():
    """Route.from_points (the closed loop's lane changes): a quarter circle of radius 20 m sampled every 0.5 m
    reads curvature 1/20 away from its ends (smoothed finite differences), a straight line 0, and the stops
    given in its arc length are kept."""
    from tpsdrive.data.world.traffic import Stop

    a = np.linspace(0.0, np.pi / 2, 64)
    arc = np.stack([20.0 * np.sin(a), 20.0 - 20.0 * np.cos(a)], axis=1)
    line = np.stack([np.linspace(0.0, 30.0, 61), np.zeros(61)], axis=1)
    stop = Stop(12.0, "conn", 14.0, 20.0, "light", "straight")
    curve = Route.from_points(arc, [stop], ["lane"])
    assert 0.0 <= 20.0 * np.pi / 2 - curve.length < 0.25  # resampled every 0.25 m: the last part step is cut
    inner = (curve.s > 3.0) & (curve.s < curve.length - 3.0)
    np.testing.assert_allclose(curve.curvature[inner], 1 / 20.0, rtol=0.03)
    np.testing.assert_allclose(curve.yaw[[0, -1]], [0.0, np.pi / 2], atol=0.02)
    assert curve.stops == [stop] and curve.lanes == ["lane"] and curve.crosswalks == {}
    straight = Route.from_points(line)
    assert np.abs(straight.curvature).max() < 1e-9 and abs(straight.pose(10.0)[0] - 10.0) < 1e-9
