"""The PDM sub-scores of simulated ego trajectories in one scene (docs/metrics.md §3).

Input: a ``PDMScene`` and simulated ego states (B, 41, STATE_DIM) from ``tracker.track`` (rear-axle
pose, speed, accelerations; ego frame at t; 0.1 s steps). Output: per proposal, the sub-scores
NC, DAC, DDC, TLC, TTC, LK and the raw progress along the route (EP is normalised later, against
the PDM-Closed reference, in ``pdm.score``). Comfort (C, HC, EC) lives in ``comfort.py``.

Geometry. The ego box is the scene's vehicle's (PDMEgo.vehicle: the nuScenes car by default), its centre
rear_axle_to_centre ahead of the rear axle along the heading; corners in the order front-left, front-right, rear-right,
rear-left. Agents are their (41, 5) box states; an absent step has no polygon. Everything
GT-only (drivable area, lanes, agent polygons, spatial indices) is built once per scene in
``SceneGeometry``; per proposal, all B x 41 ego polygons are tested in one STRtree query.

Rules (NAVSIM / nuPlan facts; where metrics.md is silent the choice is stated):
- Ego areas per step: *off road* = some corner outside the drivable area (boundary counts as
  inside); *in multiple lanes* = the two front corners, or the two rear corners, lie in lanes
  that share no lane polygon (straddling a divider; a corner in no lane does not count — that is
  the drivable-area check's job), so crossing from a lane into its successor is not "multiple";
  *in intersection* = the box centre lies in an intersection polygon.
- NC: objects overlapping the ego at step 0 are ignored for the whole horizon. For every other
  object the FIRST step at which the polygons intersect classifies the collision: ego speed
  <= ``stopped_speed`` → not at fault; object speed <= ``stopped_speed`` → at fault; the ego's
  front edge touches the object → at fault; its rear edge → not at fault; otherwise lateral →
  at fault only when the ego is in multiple lanes or off road. NC = min over at-fault collisions
  of 0 (vehicle, pedestrian, bicycle) or 0.5 (static), 1 without one.
- DAC: 0 if any corner at any step is off the drivable area.
- DDC: a step is *against traffic* when the box centre lies in no on-route lane and not in an
  intersection; the centre's displacement over such steps is summed in every window of
  ``ddc_window_s``; the max window < 2 m → 1, < 6 m → 0.5, else 0.
- TLC: 0 if at some step the ego polygon intersects a lane whose governing light is red then.
- TTC: at every step k with ego speed >= ``ttc_min_speed``, the ego polygon is moved forward along
  its heading by speed * dt' for dt' in ``ttc_times_s`` and tested against the objects at step
  k + dt'/0.1 (clipped to the horizon). A hit counts (TTC 0) when the object is *ahead* (the
  bearing from the ego rear axle to its centre within ``ahead_angle_deg`` of the heading) or, when
  the ego is in multiple lanes / off road / in an intersection at k, when it is not *behind*
  (bearing beyond ``behind_angle_deg``). Objects ignored by NC at step 0, and objects from the step
  NC registered a collision with them on, are skipped (navsim instead skips an object after its first projected
  hit that is no infraction: ``ttc_skip="first_hit"``).
- LK: a step deviates when the box centre is more than ``lk_max_deviation_m`` from every lane
  (not connector) centre line; steps in an intersection never deviate; LK = 0 when some run of
  consecutive deviating steps lasts ``lk_max_duration_s`` (n steps last n * 0.1 s).
- Progress: the arc length along the route centre line between the projections of the box
  centre at the first and the last step (m; negative when driving backwards).

Where navsim's code parts from these rules, ``PDMScorerConfig`` has a switch (``multiple_lanes``,
``ddc_exempt_intersection``, ``ttc_last_step``, ``lk_reference``, ``lk_intersection``); the
defaults are the rules above, and ``eval/pdm/rules.py`` names the navsim profiles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import shapely
from shapely.strtree import STRtree

from ...vehicle import NUSCENES_CAR, Vehicle
from .scene import PDM_DT_S, PDM_STEPS, PDMScene
from .tracker import StateIndex

COLLISION_WEIGHT = {"vehicle": 0.0, "pedestrian": 0.0, "bicycle": 0.0, "static": 0.5}
MULTIPLE_LANES_RULES = ("straddle", "navsim")


@dataclass(frozen=True)
class PDMScorerConfig:
    """Thresholds of the sub-scores (navsim's PDMScorerConfig values; units in the names)."""

    stopped_speed: float = 0.05  # m/s: ego / object "stopped" for the at-fault rules (metrics.md)
    ttc_times_s: tuple[float, ...] = (0.0, 0.3, 0.6, 0.9)
    ttc_min_speed: float = 5e-3  # m/s: slower ego steps are not checked for TTC
    ahead_angle_deg: float = 30.0
    behind_angle_deg: float = 150.0
    progress_threshold_m: float = 5.0  # EP = 1 when the best progress is at most this
    ddc_window_s: float = 1.0
    ddc_thresholds_m: tuple[float, float] = (2.0, 6.0)
    lk_max_deviation_m: float = 0.5
    lk_max_duration_s: float = 2.0
    # Rules where navsim's code and docs/metrics.md part (eval/pdm/rules.py names the profiles):
    multiple_lanes: str = "straddle"  # "navsim": > 1 lane / connector polygon holds a corner, none holds all four
    ddc_exempt_intersection: bool = True  # navsim >= v2.1; v1.x counts steps in intersections too
    ttc_last_step: int | None = None  # None: every step (clipped look-ahead); navsim v2: 40 - 9 = 31
    lk_reference: str = "lanes"  # distance to every lane's centre line; "route": to the route centre line (navsim)
    lk_intersection: str = "reset"  # a step in an intersection ends a deviating run; "skip": is passed over (navsim)
    ddc_window_inclusive: bool = False  # navsim sums steps t - 10 .. t: 11 displacements in a 1-s window, not 10
    ttc_intersection_point: str = "centre"  # "in an intersection" for TTC: the box centre; "rear_axle" (navsim)
    ttc_skip: str = "nc_contact"  # objects TTC skips: from NC's first contact on; "first_hit" (navsim): after a
    #   projected hit that is no infraction (each object counts once: its first hit decides)

    def __post_init__(self) -> None:
        if self.stopped_speed < 0 or self.ttc_min_speed < 0:
            raise ValueError(f"{self.stopped_speed=} and {self.ttc_min_speed=} must be >= 0")
        if not self.ttc_times_s or min(self.ttc_times_s) < 0:
            raise ValueError(f"{self.ttc_times_s=} must be non-empty, >= 0")
        if not 0 < self.ahead_angle_deg < self.behind_angle_deg < 180:
            raise ValueError(f"need 0 < {self.ahead_angle_deg=} < {self.behind_angle_deg=} < 180")
        if not 0 < self.ddc_thresholds_m[0] < self.ddc_thresholds_m[1]:
            raise ValueError(f"{self.ddc_thresholds_m=} must be increasing and positive")
        if self.ddc_window_s < PDM_DT_S or self.lk_max_duration_s < PDM_DT_S or self.lk_max_deviation_m <= 0:
            raise ValueError(f"{self.ddc_window_s=}, {self.lk_max_duration_s=} must be >= {PDM_DT_S} s and "
                             f"{self.lk_max_deviation_m=} > 0")
        for name, allowed in (("multiple_lanes", MULTIPLE_LANES_RULES), ("lk_reference", ("lanes", "route")),
                              ("lk_intersection", ("reset", "skip")), ("ttc_intersection_point", ("centre", "rear_axle")),
                              ("ttc_skip", ("nc_contact", "first_hit"))):
            if getattr(self, name) not in allowed:
                raise ValueError(f"PDMScorerConfig.{name}={getattr(self, name)!r}, expected one of {allowed}")
        if self.ttc_last_step is not None and not 0 <= self.ttc_last_step <= PDM_STEPS:
            raise ValueError(f"{self.ttc_last_step=}, expected None or a step in [0, {PDM_STEPS}]")


def ego_corners(states: np.ndarray, vehicle: Vehicle = NUSCENES_CAR) -> np.ndarray:
    """(..., STATE_DIM) rear-axle states -> (..., 4, 2) box corners FL, FR, RR, RL."""
    x, y, yaw = states[..., StateIndex.X], states[..., StateIndex.Y], states[..., StateIndex.YAW]
    return box_corners(x + vehicle.rear_axle_to_centre * np.cos(yaw), y + vehicle.rear_axle_to_centre * np.sin(yaw),
                       yaw, vehicle.length, vehicle.width)


def box_corners(cx, cy, yaw, length, width) -> np.ndarray:
    """Box centres / yaws / sizes (broadcastable arrays) -> (..., 4, 2) corners FL, FR, RR, RL."""
    c, s = np.cos(yaw), np.sin(yaw)
    hl, hw = np.asarray(length) / 2.0, np.asarray(width) / 2.0
    lon = np.array([1.0, 1.0, -1.0, -1.0])
    lat = np.array([1.0, -1.0, -1.0, 1.0])
    dx = lon * hl[..., None] if np.ndim(hl) else lon * hl  # (..., 4)
    dy = lat * hw[..., None] if np.ndim(hw) else lat * hw
    px = np.asarray(cx)[..., None] + c[..., None] * dx - s[..., None] * dy
    py = np.asarray(cy)[..., None] + s[..., None] * dx + c[..., None] * dy
    return np.stack([px, py], axis=-1)


class SceneGeometry:
    """The GT-only geometry of one scene, built once and shared by every proposal scored in it."""

    def __init__(self, scene: PDMScene) -> None:
        self.scene = scene
        self.vehicle = scene.ego.vehicle
        # The drivable area as its polygons in an STRtree, not their union: a point is on it when some polygon
        # holds it (boundary included), and the union of a NAVSIM scene's ~100 lane-group polygons costs more
        # than scoring the plan (benchmarks/bench_pdm.py --navsim-sized).
        polys = _polygons([ext for ext, _ in scene.drivable_area])
        for i, (ext, holes) in enumerate(scene.drivable_area):
            if holes:
                polys[i] = shapely.Polygon(ext, holes)
        valid = shapely.is_valid(polys)
        polys[~valid] = [p.buffer(0) for p in polys[~valid]]
        self.drivable_polys = polys
        self.drivable_tree = STRtree(polys) if len(polys) else None
        shapely.prepare(polys)
        self.lane_polys = _polygons([ln.polygon for ln in scene.lanes])
        self.lane_tree = STRtree(self.lane_polys) if len(self.lane_polys) else None
        shapely.prepare(self.lane_polys)
        self.lane_on_route = np.array([ln.on_route for ln in scene.lanes], dtype=bool)
        self.intersection = shapely.unary_union([shapely.Polygon(p) for p in scene.intersections]) if scene.intersections else shapely.Polygon()
        shapely.prepare(self.intersection)
        lines = [ln.centerline[:, :2] for ln in scene.lanes if not ln.is_connector]
        self.centre_lines = shapely.multilinestrings(shapely.linestrings(
            np.concatenate(lines), indices=np.repeat(np.arange(len(lines)), [len(c) for c in lines]))) if lines else None
        self.route = shapely.LineString(scene.route_centerline[:, :2])
        # Red lanes per step: (41, L) bool.
        self.red = np.zeros((PDM_STEPS + 1, len(scene.lanes)), dtype=bool)
        for j, ln in enumerate(scene.lanes):
            if ln.light is not None:
                self.red[:, j] = np.array(scene.lights[ln.light]) == "red"
        self._build_agents()

    def _build_agents(self) -> None:
        """Agent polygons over the horizon, flattened: agent_poly[n] is agent agent_idx[n] at step agent_step[n]."""
        scene = self.scene
        self.agent_weight = np.array([COLLISION_WEIGHT[a.category] for a in scene.agents])
        if not scene.agents:
            self.agent_poly = np.zeros(0, dtype=object)
            self.agent_idx = self.agent_step = np.zeros(0, dtype=int)
            self.agent_xy = self.agent_speed = np.zeros(0)
            self.agent_tree = None
            return
        st = np.stack([a.states for a in scene.agents], axis=1)  # (41, A, 5)
        present = np.isfinite(st[..., 0])
        steps, idx = np.nonzero(present)
        rows = st[steps, idx]  # (n, 5)
        length = np.array([a.length for a in scene.agents])[idx]
        width = np.array([a.width for a in scene.agents])[idx]
        corners = box_corners(rows[:, 0], rows[:, 1], rows[:, 2], length, width)  # (n, 4, 2)
        self.agent_poly = shapely.polygons(corners)
        self.agent_idx, self.agent_step = idx, steps
        self.agent_xy = rows[:, :2]
        self.agent_speed = np.hypot(rows[:, 3], rows[:, 4])
        self.agent_tree = STRtree(self.agent_poly)

    def query_agents(self, polys: np.ndarray, poly_step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pairs (i, n): polygon polys[i] intersects agent polygon n AT THE SAME step poly_step[i]."""
        if self.agent_tree is None or len(polys) == 0:
            return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
        i, n = self.agent_tree.query(polys, predicate="intersects")
        keep = poly_step[i] == self.agent_step[n]
        return i[keep], n[keep]


def _polygons(rings: list[np.ndarray]) -> np.ndarray:
    """Polygons (object array) of exterior rings of different lengths, built in one vectorised call."""
    if not rings:
        return np.zeros(0, dtype=object)
    sizes = [len(r) for r in rings]
    ring = shapely.linearrings(np.concatenate(rings)[:, :2], indices=np.repeat(np.arange(len(rings)), sizes))
    return np.asarray(shapely.polygons(ring), dtype=object)


def points_in(tree: STRtree | None, polys: np.ndarray, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs (point i, polygon j) with point xy[i] in (or on the boundary of) prepared polygon polys[j].

    The tree's bounding boxes give the candidates, ``intersects_xy`` on the prepared polygons decides (an STRtree
    query with predicate="intersects" prepares the query points, not the polygons, and costs several times more).
    """
    if tree is None or not len(xy):
        return np.zeros(0, dtype=int), np.zeros(0, dtype=int)
    i, j = tree.query(shapely.points(xy))
    keep = shapely.intersects_xy(polys[j], xy[i, 0], xy[i, 1])
    return i[keep], j[keep]


def on_drivable(geom: SceneGeometry, xy: np.ndarray) -> np.ndarray:
    """(N,) bool: each point (N, 2) lies in (or on the boundary of) some drivable polygon."""
    inside = np.zeros(len(xy), dtype=bool)
    inside[points_in(geom.drivable_tree, geom.drivable_polys, xy)[0]] = True
    return inside


@dataclass
class EgoAreas:
    """Per proposal and step (B, 41): corners (B, 41, 4, 2), centre (B, 41, 2) and the area flags."""

    corners: np.ndarray
    centre: np.ndarray
    off_road: np.ndarray
    multiple_lanes: np.ndarray
    in_intersection: np.ndarray
    on_route_lane: np.ndarray


def ego_areas(geom: SceneGeometry, states: np.ndarray, multiple_lanes: str = "straddle") -> EgoAreas:
    """Where the ego box lies at every step of every proposal (see the module docstring).

    multiple_lanes: "straddle" (the module docstring's rule) or "navsim" (navsim's
    ``PDMScorer._calculate_ego_area``: more than one lane or connector polygon holds a corner and
    none holds all four, so a box passing from a lane into its successor is in multiple lanes).
    """
    B, T = states.shape[:2]
    corners = ego_corners(states, geom.vehicle)  # (B, T, 4, 2)
    centre = corners.mean(axis=2)  # (B, T, 2)
    off_road = ~on_drivable(geom, corners.reshape(-1, 2)).reshape(B, T, 4).all(axis=-1)
    n_lanes = len(geom.lane_polys)
    multiple = np.zeros((B, T), dtype=bool)
    on_route = np.zeros((B, T), dtype=bool)
    if n_lanes:
        pts = np.concatenate([corners.reshape(-1, 2), centre.reshape(-1, 2)])
        p, lane = points_in(geom.lane_tree, geom.lane_polys, pts)
        member = np.zeros((len(pts), n_lanes), dtype=bool)
        member[p, lane] = True
        corner_member = member[: B * T * 4].reshape(B, T, 4, n_lanes)
        centre_member = member[B * T * 4:].reshape(B, T, n_lanes)

        def straddles(a: int, b: int) -> np.ndarray:
            ma, mb = corner_member[:, :, a], corner_member[:, :, b]
            return ma.any(-1) & mb.any(-1) & ~(ma & mb).any(-1)

        if multiple_lanes == "navsim":
            holds = corner_member.sum(axis=2)  # (B, T, L): corners in each lane polygon
            multiple = ((holds > 0).sum(-1) > 1) & ~(holds == 4).any(-1)
        else:
            multiple = straddles(0, 1) | straddles(3, 2)
        on_route = (centre_member & geom.lane_on_route).any(-1)
    in_inter = shapely.intersects_xy(geom.intersection, centre[..., 0], centre[..., 1])
    return EgoAreas(corners, centre, off_road, multiple, in_inter, on_route)


@dataclass
class SubScores:
    """(B,) per proposal: multiplicative NC, DAC, DDC, TLC; TTC, LK in {0, 1}; progress in m."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    tlc: np.ndarray
    ttc: np.ndarray
    lk: np.ndarray
    progress: np.ndarray


def score_proposals(geom: SceneGeometry, states: np.ndarray, cfg: PDMScorerConfig = PDMScorerConfig()) -> SubScores:
    """All geometric sub-scores of (B, 41, STATE_DIM) simulated proposals in one scene."""
    if states.ndim != 3 or states.shape[1] != PDM_STEPS + 1:
        raise ValueError(f"states has shape {states.shape}, expected (B, {PDM_STEPS + 1}, STATE_DIM)")
    areas = ego_areas(geom, states, cfg.multiple_lanes)
    speed = np.hypot(states[..., StateIndex.VX], states[..., StateIndex.VY])  # (B, T)
    ego_polys = shapely.polygons(areas.corners.reshape(-1, 4, 2))  # (B*T,)
    nc, first_hit = _no_at_fault_collision(geom, states, areas, ego_polys, speed, cfg)
    return SubScores(
        nc=nc,
        dac=(~areas.off_road.any(axis=1)).astype(float),
        ddc=_driving_direction(areas, cfg),
        tlc=_traffic_lights(geom, ego_polys, states.shape[:2]),
        ttc=_time_to_collision(geom, states, areas, speed, first_hit, cfg),
        lk=_lane_keeping(geom, areas, cfg),
        progress=_progress(geom, areas),
    )


def _no_at_fault_collision(geom, states, areas, ego_polys, speed, cfg) -> tuple[np.ndarray, np.ndarray]:
    """NC (B,) and first_hit (B, A): the first step each object touches the ego (41 = never; -1 = ignored)."""
    B, T = states.shape[:2]
    A = len(geom.scene.agents)
    first_hit = np.full((B, A), T, dtype=int)
    nc = np.ones(B)
    i, n = geom.query_agents(ego_polys, np.tile(np.arange(T), B))
    if len(i) == 0:
        return nc, first_hit
    b, k, a = i // T, i % T, geom.agent_idx[n]
    order = np.lexsort((k, b))
    b, k, a, i, n = b[order], k[order], a[order], i[order], n[order]
    ignored = np.unique(a[k == 0])  # every proposal starts at the same pose
    first_hit[:, ignored] = -1
    _, first = np.unique(b * A + a, return_index=True)  # first (earliest) contact per (proposal, object)
    first = first[~np.isin(a[first], ignored)]
    for f in first:
        bb, kk, aa = b[f], k[f], a[f]
        first_hit[bb, aa] = kk
        if _at_fault(areas, bb, kk, geom.agent_poly[n[f]], speed[bb, kk], geom.agent_speed[n[f]], cfg):
            nc[bb] = min(nc[bb], geom.agent_weight[aa])
    return nc, first_hit


def _at_fault(areas: EgoAreas, b: int, k: int, agent_poly, ego_speed: float, agent_speed: float, cfg) -> bool:
    if ego_speed <= cfg.stopped_speed:
        return False
    if agent_speed <= cfg.stopped_speed:
        return True
    c = areas.corners[b, k]
    if shapely.intersects(shapely.LineString(c[[0, 1]]), agent_poly):
        return True
    if shapely.intersects(shapely.LineString(c[[2, 3]]), agent_poly):
        return False
    return bool(areas.multiple_lanes[b, k] or areas.off_road[b, k])


def _driving_direction(areas: EgoAreas, cfg) -> np.ndarray:
    against = ~areas.on_route_lane & (~areas.in_intersection if cfg.ddc_exempt_intersection else True)  # (B, T)
    step = np.linalg.norm(np.diff(areas.centre, axis=1), axis=-1) * against[:, 1:]  # (B, T-1)
    w = int(round(cfg.ddc_window_s / PDM_DT_S)) + int(cfg.ddc_window_inclusive)
    csum = np.concatenate([np.zeros((len(step), 1)), np.cumsum(step, axis=1)], axis=1)
    window = csum[:, w:] - csum[:, :-w] if step.shape[1] >= w else csum[:, -1:]
    worst = window.max(axis=1)
    lo, hi = cfg.ddc_thresholds_m
    return np.where(worst < lo, 1.0, np.where(worst < hi, 0.5, 0.0))


def _traffic_lights(geom: SceneGeometry, ego_polys: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    B, T = shape
    tlc = np.ones(B)
    if geom.lane_tree is None or not geom.red.any():
        return tlc
    i, lane = geom.lane_tree.query(ego_polys, predicate="intersects")
    red = geom.red[i % T, lane]
    tlc[np.unique(i[red] // T)] = 0.0
    return tlc


def _time_to_collision(geom, states, areas, speed, first_hit, cfg) -> np.ndarray:
    B, T = states.shape[:2]
    ttc = np.ones(B)
    if geom.agent_tree is None:
        return ttc
    yaw = states[..., StateIndex.YAW]
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)  # (B, T, 2)
    moving = speed >= cfg.ttc_min_speed
    if cfg.ttc_last_step is not None:
        moving[:, cfg.ttc_last_step + 1:] = False
    b_idx, k_idx = np.nonzero(moving)
    if len(b_idx) == 0:
        return ttc
    polys, src_b, src_k, src_d, dst_k = [], [], [], [], []
    for d, dt in enumerate(cfg.ttc_times_s):
        shift = (speed[b_idx, k_idx] * dt)[:, None, None] * heading[b_idx, k_idx][:, None, :]
        polys.append(shapely.polygons(areas.corners[b_idx, k_idx] + shift))
        src_b.append(b_idx)
        src_k.append(k_idx)
        src_d.append(np.full(len(b_idx), d))
        dst_k.append(np.minimum(k_idx + int(round(dt / PDM_DT_S)), T - 1))
    polys, src_b, src_k, src_d, dst_k = map(np.concatenate, (polys, src_b, src_k, src_d, dst_k))
    i, n = geom.query_agents(polys, dst_k)
    if len(i) == 0:
        return ttc
    b, k, d, a = src_b[i], src_k[i], src_d[i], geom.agent_idx[n]
    fh = first_hit[b, a]
    rear = states[b, k][:, [StateIndex.X, StateIndex.Y]]
    to_agent = geom.agent_xy[n] - rear
    cosang = (to_agent * heading[b, k]).sum(-1) / np.maximum(np.linalg.norm(to_agent, axis=-1), 1e-9)
    ahead = cosang > np.cos(np.deg2rad(cfg.ahead_angle_deg))
    behind = cosang < np.cos(np.deg2rad(cfg.behind_angle_deg))
    if cfg.ttc_intersection_point == "rear_axle":
        in_intersection = shapely.intersects_xy(geom.intersection, rear[:, 0], rear[:, 1])
    else:
        in_intersection = areas.in_intersection[b, k]
    loose = areas.multiple_lanes[b, k] | areas.off_road[b, k] | in_intersection
    infraction = ahead | (loose & ~behind)
    if cfg.ttc_skip == "first_hit":  # navsim: an object's first hit (in step, then look-ahead order) decides
        keep = fh != -1  # objects overlapping the ego at step 0 are skipped throughout
        b, a, k, d, infraction = b[keep], a[keep], k[keep], d[keep], infraction[keep]
        order = np.lexsort((d, k, a, b))
        _, first = np.unique((b * len(geom.scene.agents) + a)[order], return_index=True)
        hit = np.zeros(len(b), dtype=bool)
        hit[order[first]] = infraction[order[first]]
    else:
        hit = (fh != -1) & (k < fh) & infraction  # not ignored, not yet collided (NC owns it from then on)
    ttc[np.unique(b[hit])] = 0.0
    return ttc


def _lane_keeping(geom: SceneGeometry, areas: EgoAreas, cfg) -> np.ndarray:
    B, T = areas.centre.shape[:2]
    reference = geom.route if cfg.lk_reference == "route" else geom.centre_lines
    if reference is None:
        return np.ones(B)
    dist = shapely.distance(reference, shapely.points(areas.centre.reshape(-1, 2))).reshape(B, T)
    need = int(round(cfg.lk_max_duration_s / PDM_DT_S))
    if cfg.lk_intersection == "reset":
        return (~_has_run((dist > cfg.lk_max_deviation_m) & ~areas.in_intersection, need)).astype(float)
    lk = np.ones(B)  # "skip": the steps in an intersection are taken out of the sequence
    for b in range(B):
        outside = ~areas.in_intersection[b]
        lk[b] = 0.0 if _has_run((dist[b, outside] > cfg.lk_max_deviation_m)[None], need)[0] else 1.0
    return lk


def _has_run(flags: np.ndarray, length: int) -> np.ndarray:
    """(B, T) bool -> (B,) whether some run of ``length`` consecutive True values exists."""
    if flags.shape[1] < length:
        return np.zeros(len(flags), dtype=bool)
    csum = np.concatenate([np.zeros((len(flags), 1), dtype=int), np.cumsum(flags, axis=1)], axis=1)
    return ((csum[:, length:] - csum[:, :-length]) == length).any(axis=1)


def _progress(geom: SceneGeometry, areas: EgoAreas) -> np.ndarray:
    s0 = shapely.line_locate_point(geom.route, shapely.points(areas.centre[:, 0]))
    s1 = shapely.line_locate_point(geom.route, shapely.points(areas.centre[:, -1]))
    return np.asarray(s1 - s0, dtype=float)
