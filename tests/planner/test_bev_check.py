"""The plan check on the BEV at t (planner/bev_check.py): hand-built BEVs with a known road and known agents."""
from __future__ import annotations

import numpy as np
import pytest

from tpsdrive.constants import EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M
from tpsdrive.data.bev import CHANNEL_INDEX, CHANNELS, VELOCITY_SCALE_MPS, BEVGridConfig, xy_to_cell
from tpsdrive.planner.bev_check import choose, interpolated_poses, plan_violations

GRID = BEVGridConfig()
TIMES = np.arange(1, 9) * 0.5  # the plan's 8 poses, 0.5 s apart


def road(half_width_m: float = 3.0) -> np.ndarray:
    """(22, H, W) raster BEV: a straight road |y| < half_width along x, nothing on it."""
    bev = np.zeros((len(CHANNELS), GRID.height, GRID.width), np.float32)
    y = GRID.y_extent_m - (np.arange(GRID.width) + 0.5) * GRID.resolution_m
    bev[CHANNEL_INDEX["drivable_area"]][:, np.abs(y) < half_width_m] = 1
    return bev


def add_car(bev: np.ndarray, x: float, y: float, vx: float = 0.0) -> None:
    """A 4 m x 2 m car centred at (x, y) in the occupancy channel, moving at vx (m/s)."""
    r, c = xy_to_cell(np.array([[x, y]]), GRID)
    r, c = int(round(r[0])), int(round(c[0]))
    cells = (slice(r - 4, r + 4), slice(c - 2, c + 2))
    bev[CHANNEL_INDEX["occ_car"]][cells] = 1
    bev[CHANNEL_INDEX["vx"]][cells] = vx / VELOCITY_SCALE_MPS


def straight(speed: float) -> np.ndarray:
    return np.stack([speed * TIMES, 0 * TIMES, 0 * TIMES], -1)


def test_interpolation_starts_at_the_origin_and_ends_on_the_plan():
    plan = np.stack([4 * TIMES, 0.1 * TIMES ** 2, np.full(8, np.pi - 0.1)], -1)
    plan[4:, 2] = -np.pi + 0.1  # the heading crosses +-pi: the shortest arc, not a full turn
    poses, times = interpolated_poses(plan, 4)
    assert poses.shape == (33, 3) and np.allclose(times[[0, 4, -1]], [0.0, 0.5, 4.0])
    assert np.allclose(poses[0], 0) and np.allclose(poses[4::4], plan)
    midway = poses[18]  # halfway from plan[3] (index 16) to plan[4] (index 20)
    assert np.allclose(midway[:2], (plan[3, :2] + plan[4, :2]) / 2)
    assert np.isclose(midway[2], np.pi)  # pi - 0.1 turned by half of the +0.2 arc, not by half of -2 pi + 0.2


def test_leaving_the_road_is_off_road_and_staying_on_it_is_not():
    bev = road(3.0)
    veer = np.stack([5 * TIMES, 0.3 * TIMES ** 2, np.arctan(0.6 * TIMES / 5)], -1)  # 4.8 m left at 4 s
    off_road, collides = plan_violations(np.stack([straight(5), veer]), bev, GRID)
    assert off_road.tolist() == [False, True] and not collides.any()
    wide = road(8.0)
    assert not plan_violations(veer[None], wide, GRID)[0][0]


def test_a_stopped_car_ahead_is_hit_by_the_fast_plan_only():
    bev = road()
    add_car(bev, 15.0, 0.0)
    fast, slow = straight(5), straight(2)  # 20 m vs 8 m: the slow box's front stays < 11 m
    assert plan_violations(np.stack([fast, slow]), bev, GRID)[1].tolist() == [True, False]


def test_agents_move_with_the_velocity_the_bev_shows():
    bev = road()
    add_car(bev, 15.0, 0.0, vx=6.0)  # drives away faster than the ego's 5 m/s
    assert not plan_violations(straight(5)[None], bev, GRID)[1][0]
    oncoming = road()
    add_car(oncoming, 40.0, 0.0, vx=-8.0)  # reaches the ego lane's 10-20 m within the horizon
    assert plan_violations(straight(5)[None], oncoming, GRID)[1][0]


def test_cells_under_the_ego_at_t_are_ignored():
    bev = road()
    add_car(bev, EGO_ORIGIN_TO_BOX_CENTRE_M, 0.0)  # drawn over the ego's own box
    assert not plan_violations(straight(5)[None], bev, GRID)[1][0]
    ahead = road()
    add_car(ahead, EGO_LENGTH_M + 3.0, 0.0)
    assert plan_violations(straight(5)[None], ahead, GRID)[1][0]


def test_choose_keeps_the_nearest_plan_of_least_cost():
    bev = road()
    add_car(bev, 15.0, 0.0)
    fast, slow = straight(5), straight(2)
    veer_slow = np.stack([2 * TIMES, 0.5 * TIMES ** 2, np.arctan(TIMES / 2)], -1)  # off the road, no collision
    plan, moved = choose(np.stack([fast, veer_slow, slow]), bev, GRID)
    assert moved and np.allclose(plan, slow)  # the one that passes both checks
    plan, moved = choose(np.stack([fast, veer_slow]), bev, GRID)
    assert not moved and np.allclose(plan, fast)  # cost 1 each: the preferred one stays
    plan, moved = choose(fast[None], bev, GRID, paces=(0.75, 0.5))  # 15 m / 10 m in 4 s: the 0.75 pace still hits
    assert moved and np.allclose(plan[:, 0], 2.5 * TIMES)
    plan, moved = choose(slow[None], road(), GRID, yaw_rates=(0.1,), paces=(0.5,))
    assert not moved and np.allclose(plan, slow)  # nothing fails: the preferred plan, unperturbed


def test_a_bev_of_another_shape_is_refused():
    with pytest.raises(ValueError, match=r"shape \(22, 100, 100\)"):
        plan_violations(straight(5)[None], np.zeros((22, 100, 100), np.float32), GRID)


def test_a_car_closing_from_behind_is_not_a_collision():
    bev = road()
    add_car(bev, -10.0, 0.0, vx=8.0)  # would reach the slow ego within the horizon
    assert not plan_violations(straight(2)[None], bev, GRID)[1][0]


def test_perturbations_turn_and_slow_the_plan():
    from tpsdrive.planner.bev_check import perturbed

    plan = straight(5)
    turned, slow = perturbed(plan, yaw_rates=(0.2,), paces=(0.5,))
    assert np.allclose(turned[:, 2], 0.2 * TIMES)  # the heading turns at 0.2 rad/s
    assert np.allclose(np.linalg.norm(turned[:, :2], axis=-1), 5 * TIMES)  # each pose rotated about the origin
    assert (turned[:, 1] > 0).all()  # to the left
    assert np.allclose(slow[:, 0], 2.5 * TIMES) and np.allclose(slow[:, 1:], 0)  # the same path at half the pace
    assert perturbed(plan).shape == (0, 8, 3)


def test_a_collision_horizon_ignores_what_happens_after_it():
    bev = road()
    add_car(bev, 15.0, 0.0)  # the 5 m/s plan's box reaches it after ~2.1 s
    assert plan_violations(straight(5)[None], bev, GRID, collision_horizon_s=3.0)[1][0]
    assert not plan_violations(straight(5)[None], bev, GRID, collision_horizon_s=1.5)[1][0]
