"""Check candidate plans against the BEV the model reads at t, and pick one (`PlannerConfig.plan_check`).

A departure from the paper, whose planner's sample is the plan: with `plan_check: "bev"` the planner's
candidates (the condition prior plus the denoiser's residual at the preferred scale `residual_scale` and at
each of `check_scales`, from one denoising run) and their perturbations (each turned by an extra constant
yaw rate, `check_yaw_rates`, and driven along the same path at a slower pace, `check_paces`) are checked
against the BEV at t, and the plan is the one that fails fewest checks and, among those, lies closest to
the preferred plan (mean waypoint displacement): the check moves the plan only when the preferred plan
fails and a nearby one fails less. It is the kind of check UniAD's occupancy-based refinement and
PDM-style scorers make at inference, here on the model's own input at t (no future): the BEV's
`drivable_area` channel, its occupancy channels and its (vx, vy) channels (data/bev.py). With the
raster source those are the perceived map and boxes (the map exact, the boxes with the perception
noise model), so the check sees the road as the PDM scorer does; a learned BEV would give a weaker
check, and a BEV without those channels cannot be checked (TPSDrive refuses the setting).

Geometry. Plans are (T, 3) poses (x, y, heading) of the ego origin in the ego frame at t, 0.5 s
apart, the first at t + 0.5 s; the check prepends the pose at t (the origin), interpolates
`substeps` poses per interval (positions linearly, headings along the shortest arc) and tests the
ego box (frames.ego_footprint) at each:
- off road: some corner lies in a BEV cell whose drivable_area is 0 (a corner outside the grid is
  not counted: the BEV cannot tell);
- collision: some agent cell centre, moved from its place at t by its cell's (vx, vy) times the
  elapsed time, lies inside the box. Agent cells already inside the ego box at t are left out (the
  ego's own footprint or a box the perception drew over it), as the PDM scorer's NC leaves out
  objects overlapping the ego at its first step, and so are cells behind the ego box's rear edge at
  t (what drives into the ego from behind is not the ego's fault: the NC rule's rear-edge case).
A candidate's cost is [collides] + [goes off road] (0, 1 or 2).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from ..constants import KEYFRAME_DT_S
from ..data.bev import CHANNEL_INDEX, OCCUPANCY_CHANNELS, VELOCITY_SCALE_MPS, BEVGridConfig, xy_to_cell
from ..frames import ego_footprint, wrap_angle


def interpolated_poses(plan: np.ndarray, substeps: int) -> tuple[np.ndarray, np.ndarray]:
    """(..., T, 3) plan -> (poses (..., T * substeps + 1, 3) from the origin at t, times (T * substeps + 1,) s)."""
    plan = np.asarray(plan, dtype=np.float64)
    start = np.zeros((*plan.shape[:-2], 1, 3))
    knots = np.concatenate([start, plan], axis=-2)  # (..., T + 1, 3)
    frac = np.arange(substeps) / substeps  # (S,)
    a, b = knots[..., :-1, None, :], knots[..., 1:, None, :]  # (..., T, 1, 3)
    xy = a[..., :2] + frac[:, None] * (b[..., :2] - a[..., :2])
    yaw = a[..., 2] + frac * wrap_angle(b[..., 2] - a[..., 2])
    poses = np.concatenate([xy, yaw[..., None]], -1).reshape(*plan.shape[:-2], -1, 3)
    poses = np.concatenate([poses, plan[..., -1:, :]], axis=-2)
    times = np.arange(poses.shape[-2]) * (KEYFRAME_DT_S / substeps)
    return poses, times


def _inside(points: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """points (..., N, 2), convex quads (..., 4, 2) counter-clockwise -> (..., N) bool (boundary inside)."""
    edge = np.roll(corners, -1, axis=-2) - corners  # (..., 4, 2)
    rel = points[..., None, :, :] - corners[..., :, None, :]  # (..., 4, N, 2)
    cross = edge[..., :, None, 0] * rel[..., 1] - edge[..., :, None, 1] * rel[..., 0]  # (..., 4, N)
    return (cross >= 0).all(axis=-2)


def agent_cells(bev: np.ndarray, grid: BEVGridConfig) -> tuple[np.ndarray, np.ndarray]:
    """(C, H, W) BEV at t -> (centres (N, 2) m, velocities (N, 2) m/s) of the cells some occupancy channel marks."""
    occ = np.asarray(bev)[[CHANNEL_INDEX[c] for c in OCCUPANCY_CHANNELS]].max(0) > 0.5  # (H, W)
    rows, cols = np.nonzero(occ)
    x = grid.x_extent_m - (rows + 0.5) * grid.resolution_m
    y = grid.y_extent_m - (cols + 0.5) * grid.resolution_m
    vel = np.stack([bev[CHANNEL_INDEX["vx"], rows, cols], bev[CHANNEL_INDEX["vy"], rows, cols]], -1)
    return np.stack([x, y], -1), vel.astype(np.float64) * VELOCITY_SCALE_MPS


def plan_violations(plans: np.ndarray, bev: np.ndarray, grid: BEVGridConfig, substeps: int = 5,
                    collision_horizon_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(K, T, 3) candidate plans of one sample, its (C, H, W) BEV at t -> (off_road (K,), collides (K,)) bool.

    collision_horizon_s: test collisions up to this time only (None: the whole plan); the agents' constant
    velocity is a guess that grows worse with time, the road does not move."""
    if bev.ndim != 3 or bev.shape[1:] != (grid.height, grid.width) or bev.shape[0] < len(CHANNEL_INDEX):
        raise ValueError(f"plan_violations: BEV of shape {bev.shape} is not (>= {len(CHANNEL_INDEX)}, "
                         f"{grid.height}, {grid.width}) on this grid")
    poses, times = interpolated_poses(plans, substeps)  # (K, P, 3), (P,)
    corners = ego_footprint(poses[..., 0], poses[..., 1], poses[..., 2])  # (K, P, 4, 2)
    row, col = xy_to_cell(corners, grid)
    r, c = np.floor(row + 0.5).astype(np.int64), np.floor(col + 0.5).astype(np.int64)
    on_grid = (r >= 0) & (r < grid.height) & (c >= 0) & (c < grid.width)
    drivable = np.asarray(bev[CHANNEL_INDEX["drivable_area"]]) > 0.5
    off = on_grid & ~drivable[np.clip(r, 0, grid.height - 1), np.clip(c, 0, grid.width - 1)]
    off_road = off.any(axis=(-1, -2))

    centres, vel = agent_cells(bev, grid)
    collides = np.zeros(len(plans), dtype=bool)
    if len(centres):
        start = ego_footprint(np.zeros(1), np.zeros(1), np.zeros(1))[0]  # (4, 2) the ego box at t
        keep = ~_inside(centres, start) & (centres[:, 0] >= start[:, 0].min())  # not under it, not behind it
        centres, vel = centres[keep], vel[keep]
        within = times <= (np.inf if collision_horizon_s is None else collision_horizon_s + 1e-9)
        moved = centres[None] + times[within, None, None] * vel[None]  # (P', N, 2)
        collides = _inside(moved[None], corners[:, within]).any(axis=(-1, -2))  # (K, P', N) -> (K,)
    return off_road, collides


def perturbed(plan: np.ndarray, yaw_rates: tuple[float, ...] = (), paces: tuple[float, ...] = ()) -> np.ndarray:
    """(T, 3) plan -> (K, T, 3): the plan turned by each extra yaw rate w (rad/s; pose k moved about the origin
    by w * t_k / 2, its heading by w * t_k, as a constant yaw rate bends a path), and the plan driven at each
    pace a (pose k = the plan's pose at a * t_k, interpolated from the origin: a < 1 drives the same path
    slower). K = len(yaw_rates) + len(paces); the plan itself is not included."""
    plan = np.asarray(plan, dtype=np.float64)
    t = np.arange(1, len(plan) + 1) * KEYFRAME_DT_S
    out = []
    for w in yaw_rates:
        a = w * t / 2.0
        c, s = np.cos(a), np.sin(a)
        x, y = plan[:, 0], plan[:, 1]
        out.append(np.stack([c * x - s * y, s * x + c * y, wrap_angle(plan[:, 2] + w * t)], -1))
    knots = np.concatenate([np.zeros((1, 3)), plan])
    tk = np.concatenate([[0.0], t])
    for pace in paces:
        q = pace * t
        heading = np.unwrap(knots[:, 2])
        out.append(np.stack([np.interp(q, tk, knots[:, 0]), np.interp(q, tk, knots[:, 1]),
                             wrap_angle(np.interp(q, tk, heading))], -1))
    return np.stack(out) if out else np.zeros((0, *plan.shape))


def choose(candidates: np.ndarray, bev: np.ndarray, grid: BEVGridConfig, yaw_rates: tuple[float, ...] = (),
           paces: tuple[float, ...] = (), headings: Callable[[np.ndarray], np.ndarray] | None = None,
           substeps: int = 5, collision_horizon_s: float | None = None) -> tuple[np.ndarray, bool]:
    """The checked plan of one sample: (S, T, 3) candidates, the preferred plan first -> ((T, 3), moved).

    Every candidate and its `perturbed` versions are checked (`plan_violations`); the pick is the one of least
    cost [collides] + [off road] and, among those, of least mean waypoint displacement from the preferred plan.
    headings: maps (K, T, 2) waypoints to (K, T) headings for the perturbed plans (the policy's waypoint
    headings), or None to keep the perturbation's own. moved: whether the pick is not the preferred plan.
    """
    extra = [perturbed(c, yaw_rates, paces) for c in candidates]
    if headings is not None:
        extra = [np.concatenate([e[..., :2], headings(e[..., :2])[..., None]], -1) for e in extra]
    plans = np.concatenate([np.asarray(candidates, dtype=np.float64), *extra])  # (K, T, 3)
    off_road, collides = plan_violations(plans, bev, grid, substeps, collision_horizon_s)
    dist = np.linalg.norm(plans[:, :, :2] - plans[:1, :, :2], axis=-1).mean(-1)  # (K,)
    best = int(np.lexsort((dist, off_road.astype(int) + collides.astype(int)))[0])
    return plans[best], bool(dist[best] > 0)
