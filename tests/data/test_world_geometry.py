"""Analytic lane paths, layouts and the signal plan of the synthetic world."""

import numpy as np
import pytest
import shapely
from nuscenes.map_expansion.arcline_path_utils import discretize_lane

from tpsdrive.data.world.geometry import Path, Segment
from tpsdrive.data.world.layout import LAYOUT_KINDS, LayoutConfig, SignalPlan, generate_layout

PATH = Path((10.0, 5.0, 0.3), [Segment(20.0), Segment(15.0, 1 / 30), Segment(10.0), Segment(12.0, -1 / 8)])


@pytest.mark.parametrize("path", [PATH, PATH.offset(3.5), PATH.offset(-3.5).reversed()])
def test_arclines_discretise_onto_our_path(path):
    """The devkit's own arcline discretisation reproduces the analytic path (schema + sign conventions)."""
    poses = np.array(discretize_lane(path.to_arclines(), 0.25))
    dense = shapely.LineString(path.polyline(0.01)[:, :2])
    assert shapely.distance(dense, shapely.points(poses[:, :2])).max() < 1e-4
    assert np.allclose(poses[-1], path.end, atol=1e-6)


def test_offset_and_reverse():
    off = PATH.offset(2.0)
    s = np.linspace(0, PATH.length, 50)
    ref = PATH.sample(s)
    normal = np.stack([-np.sin(ref[:, 2]), np.cos(ref[:, 2])], axis=1)
    expected = ref[:, :2] + 2.0 * normal  # exact offset curve
    got = shapely.LineString(off.polyline(0.01)[:, :2])
    assert shapely.distance(got, shapely.points(expected)).max() < 1e-4
    rev = PATH.reversed()
    assert np.allclose(rev.start[:2], PATH.end[:2]) and rev.length == pytest.approx(PATH.length)
    with pytest.raises(ValueError, match="crosses the centre"):
        Path((0, 0, 0), [Segment(5.0, 1 / 4)]).offset(5.0)


@pytest.mark.parametrize("kind", LAYOUT_KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_layout_invariants(kind, seed):
    road = generate_layout(np.random.default_rng(seed), LayoutConfig(), "t", kind=kind)
    assert road.drivable.is_valid and road.drivable.geom_type == "Polygon"
    # walkways never overlap the drivable area; every lane centre line lies on it
    for w in road.walkways:
        assert w.intersection(road.drivable).area < 1e-3
    for lane in road.lanes.values():
        xy = lane.path.polyline(1.0)[:, :2]
        assert shapely.contains_xy(road.drivable.buffer(1e-6), xy[:, 0], xy[:, 1]).all(), lane.token
        for succ in lane.successors:  # successors start where a lane ends
            assert np.hypot(*(np.array(road.lanes[succ].path.start[:2]) - lane.path.end[:2])) < 1e-6
    # crosswalks span the road; stop lines lie before their crosswalk on inbound lanes
    for cw in road.crosswalks:
        assert cw.polygon.intersection(road.drivable).area > 0.5 * cw.polygon.area
    assert len(road.stop_lines) == len(road.lights) == (0 if kind == "corridor" else {"4way": 4, "T": 3}[kind])
    turns = {lane.turn for lane in road.lanes.values() if lane.is_connector}
    assert turns == (set() if kind == "corridor" else {"left", "straight", "right"})


def test_signal_plan_cycle_and_red_remaining():
    plan = SignalPlan(green_s=(10.0, 8.0), yellow_s=3.0, all_red_s=2.0, offset_s=0.0)
    assert plan.cycle_s == 28.0  # (10 + 3 + 2) + (8 + 3 + 2)
    t = np.array([0.0, 9.9, 10.0, 12.9, 13.0, 14.9, 15.0, 22.9, 23.0])
    assert list(plan.state(0, t)) == ["green", "green", "yellow", "yellow", "red", "red", "red", "red", "red"]
    assert list(plan.state(1, t)) == ["red", "red", "red", "red", "red", "red", "green", "green", "yellow"]
    # never both groups non-red at once (the all-red interval separates them)
    ts = np.arange(0, 50, 0.1)
    assert not ((plan.state(0, ts) != "red") & (plan.state(1, ts) != "red")).any()
    assert plan.red_remaining(0, 13.0) == pytest.approx(15.0, abs=0.11)
    assert plan.red_remaining(0, 5.0) == 0.0
