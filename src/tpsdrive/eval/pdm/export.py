"""Export synthetic-world keyframes from a dataset ON DISK into PDM scenes (``scene.PDMScene``).

Frames and units (as in ``scene``): every output array is in the ego (rear-axle) frame of the
keyframe t, x forward, y left, metres / radians / m/s / m/s^2; time index k = 0 .. 40 means
t + k * 0.1 s. The frame at t is the keyframe's LIDAR_TOP ego pose as the reader returns it
(``NuScenesReader``: the same pose its ``Targets`` use); global -> ego goes through
``frames.global_to_ego`` (points), ``Pose.inverse().apply_yaw`` (headings) and the pose's
rotation alone (vectors).

Which keyframes: those with a full 4 s future in the 10 Hz world states (keyframe step + 40 <= last
step) AND 8 future keyframes (k + 8 <= K - 1). With the generator's 20 s scenes (40 keyframes, 200
steps, keyframe k at step 5 k) this exports keyframes 0 .. 31 and skips the last 8 of every scene:
their 4 s expert trajectory (the EP / human-filter reference) does not exist.

Data source of each field:

- ``token``: the sample token. ``previous``: the sample 0.5 s earlier in the scene (``sample.prev``,
  i.e. keyframe k - 1; None at k = 0), its ego pose expressed in the frame at t.
- ``agents``: the world-state sidecar ``<dataroot>/<version>/world_states/<scene>.npz``
  (``data.world.writer.write_world_states``), objects 1 .. A-1 (0 is the ego) at steps
  s .. s + 40 (s = the keyframe's step, found by its timestamp). x, y = box centre, yaw, and
  (vx, vy) = speed * (cos, sin)(yaw), all moved into the frame at t; NaN rows where ``present`` is
  False. Kept: objects within ``radius_m`` of the ego (same step) at any present step of the
  horizon. Token: the ``instance`` token for annotated objects, else ``<scene>/object-<i>``.
  Length / width: ``size[:, :2]``. Category (``CATEGORY_OF_CLASS``): car, truck, bus, trailer,
  construction_vehicle and motorcycle -> 'vehicle' (motorcycles drive in lanes as IDM vehicles in
  the simulator; NAVSIM's 'bicycle' is cyclists), bicycle -> 'bicycle', pedestrian ->
  'pedestrian', traffic_cone and barrier -> 'static'. Another class name is a DatasetError.
- ``human`` (8, 3): the ego's own world-state rows (object 0) at steps s + 5, s + 10, .. s + 40;
  this equals the reader's ``Targets.trajectory`` (keyframe ego poses) on generated data.
- ``ego``: world-state ego series only (never the CAN bus), one rule for t and for ``past``:
  v = speed; a = backward difference of speed; yaw rate w = backward difference of the unwrapped
  yaw (both 0 at step 0; they read nothing after the step, like the reader's ego-pose rule; the
  simulator's acceleration IS this backward difference). Velocity vector v * (cos, sin)(yaw);
  acceleration vector (a, v * w) in the ego's own frame at that step, rotated to global. Both are
  then rotated into the frame at t: ``velocity`` / ``acceleration`` are the step-s values (so
  ``velocity`` ~ (v, 0)), ``past`` (P, 8) = [t_s, x, y, yaw, vx, vy, ax, ay] for the previous 2 s
  (steps s - 20 .. s - 1; fewer at the scene start; t_s = -2.0 .. -0.1): the pose (x, y, yaw) in
  the frame at t, the vectors (vx, vy), (ax, ay) in that row's OWN frame (longitudinal, lateral),
  as ``PDMEgo`` defines them (HC reads them as the tracker's AX, AY; EC re-simulates from them).
- ``map``: the map-expansion JSON ``<dataroot>/maps/expansion/<log location>.json``, read through
  ``ExpansionMap`` (lane centre lines discretised by the devkit at 0.5 m) plus the JSON's own lane
  records (``polygon_token``, ``connectivity``) and stop-line records (``traffic_light_tokens``).
  Crop: the disc of ``radius_m`` around the ego at t. ``drivable_area``: the union of the
  drivable_area polygons intersected with the disc (holes kept). ``lanes``: lanes and lane
  connectors whose polygon meets the disc; centre line (N, 3) = the contiguous piece from the first
  to the last discretised pose inside the disc plus one pose on each side (``_clip_to_disc``; it
  keeps the JSON about 30 % smaller); polygon = the record's polygon exterior, whole (a lane
  without a valid polygon or centre line is left out);
  ``is_connector`` = record of layer lane_connector; ``speed_limit`` = ``speed_limit_mps`` (the
  map has none). ``light`` (connectors only): the first traffic-light token of the
  TRAFFIC-LIGHT stop line (non-empty ``traffic_light_tokens``) that crosses the connector's entry
  zone = the last ``LIGHT_ENTRY_BACK_M`` of each incoming lane's centre line (connectivity
  'incoming') plus the first ``LIGHT_ENTRY_FWD_M`` of the connector's own; of several, the one
  nearest the connector's start. No lane gets a light otherwise. Pure map-JSON geometry and
  topology, so real nuScenes maps take the same path.
  ``intersections``: the generator writes no road_segment.is_intersection, so they are derived:
  the lane-connector polygons of the whole map are unioned, each connected part becomes its convex
  hull; the hulls meeting the disc are returned whole.
- ``on_route`` / ``route_centerline``: from the ego's WHOLE logged scene (all 10 Hz ego states),
  see ``route_lanes`` (the lane sequence, map matching by a Viterbi pass over the lane graph),
  ``route_neighbourhood`` (on_route = route lanes plus, transitively, same-direction parallel
  neighbours: NAVSIM's route is all lanes of the route's roadblocks) and ``route_polyline``. The
  route centre line is cut to arc lengths within ``radius_m`` of the ego's projection at t.
- ``lights``: every light named by an output lane or lying in the disc; 41 states at
  t + k * 0.1 s from the traffic-light sidecar as the reader parses it: the state at tau = the last
  change with t_us <= tau, 'unknown' when there is none or the light is not in the sidecar.

Scenes, keyframe tokens / timestamps / ego poses and the parsed light sidecar come from the
reader's scene index (``NuScenesReader._scenes``, ``_light_states``; no public accessor yet), so
split selection and sample-chain checks are the reader's. The world-state ego at each exported
keyframe must lie within 0.1 m of the keyframe's ego pose (else the sidecar and tables disagree).

Bad input raises ``DatasetError`` (``data.nuscenes``) with a one-line message naming the file.
"""

from __future__ import annotations

import json
import os
import weakref
import zipfile
from collections import deque
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.strtree import STRtree

from ...constants import NAVSIM_FUTURE_STEPS, SIM_DT_S, STEPS_PER_KEYFRAME
from ...data.map_expansion import ExpansionMap, MapFormatError, load_expansion_map
from ...data.nuscenes import DatasetError, NuScenesReader
from ...frames import Pose, global_to_ego, wrap_angle
from .scene import PDM_DT_S, PDM_STEPS, PDMAgent, PDMEgo, PDMLane, PDMScene, save_scenes

VERSION = "v1.0-synthetic"  # the generator's version folder (data.world.writer.VERSION)
DEFAULT_SPEED_LIMIT_MPS = 13.9
DEFAULT_RADIUS_M = 100.0
PAST_STEPS = 20  # 2 s of ego history at 0.1 s
CATEGORY_OF_CLASS = {
    "car": "vehicle", "truck": "vehicle", "bus": "vehicle", "trailer": "vehicle", "construction_vehicle": "vehicle",
    "motorcycle": "vehicle", "bicycle": "bicycle", "pedestrian": "pedestrian", "traffic_cone": "static", "barrier": "static",
}
# Light of a lane connector: stop lines crossing its entry zone.
LIGHT_ENTRY_BACK_M = 10.0
LIGHT_ENTRY_FWD_M = 2.0
# Map matching of the ego's states to lanes (route_lanes).
MATCH_TOLERANCE_M = 0.5  # the ego point lies within this of the lane polygon
MATCH_MAX_HEADING_RAD = np.radians(45.0)
MATCH_HEADING_COST_M_PER_RAD = 2.0
MATCH_SWITCH_COST_M = 3.0  # a transition that is neither "same lane" nor "successor"
MATCH_GAP_HOPS = 3  # lanes skipped between two matched steps are filled in up to this many hops
# Same-direction neighbours (route_neighbourhood).
NEIGHBOUR_LATERAL_WIDTHS = 1.5
NEIGHBOUR_MAX_HEADING_RAD = np.radians(30.0)
NEIGHBOUR_MIN_FRACTION = 0.5

_WORLD_ARRAYS = ("timestamp_us", "x", "y", "yaw", "speed", "present", "size", "class_name", "instance_token")
_TIME_TOL_US = 1000


# --------------------------------------------------------------------------------------------
# World states
# --------------------------------------------------------------------------------------------
@dataclass
class WorldStates:
    """One scene's 10 Hz sidecar: timestamp_us (T,); x, y, yaw, speed, present (T, A) global; size (A, 3) l, w, h."""

    path: str
    timestamp_us: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    present: np.ndarray
    size: np.ndarray
    class_name: np.ndarray
    instance_token: np.ndarray

    def step_of(self, t_us: int) -> int:
        """Index of the step at timestamp ``t_us`` (DatasetError if no step lies within 1 ms)."""
        i = int(np.clip(np.searchsorted(self.timestamp_us, t_us), 0, len(self.timestamp_us) - 1))
        i = min((j for j in (i - 1, i) if j >= 0), key=lambda j: abs(int(self.timestamp_us[j]) - t_us))
        if abs(int(self.timestamp_us[i]) - t_us) > _TIME_TOL_US:
            raise DatasetError(f"{self.path}: no 10 Hz state at keyframe timestamp {t_us} (nearest {int(self.timestamp_us[i])})")
        return i


def load_world_states(path: str) -> WorldStates:
    """Read and check a world-state sidecar (``write_world_states``); DatasetError naming the file otherwise."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: world-state sidecar not found (the synthetic generator `tpsdrive generate` writes "
                           f"it; datasets without it, e.g. real nuScenes, cannot be exported to PDM scenes)")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in _WORLD_ARRAYS if k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as e:
        raise DatasetError(" ".join(f"{path}: cannot read the world-state sidecar ({e}); expected an .npz file".split())) from None
    missing = [k for k in _WORLD_ARRAYS if k not in arrays]
    if missing:
        raise DatasetError(f"{path}: world-state sidecar lacks arrays {missing} (expected {list(_WORLD_ARRAYS)})")
    ws = WorldStates(path, arrays["timestamp_us"].astype(np.int64), *(arrays[k].astype(np.float64) for k in ("x", "y", "yaw", "speed")),
                     arrays["present"].astype(bool), arrays["size"].astype(np.float64), arrays["class_name"].astype(str),
                     arrays["instance_token"].astype(str))
    n_t, n_a = len(ws.timestamp_us), len(ws.class_name)
    bad = [k for k in ("x", "y", "yaw", "speed", "present") if getattr(ws, k).shape != (n_t, n_a)]
    if bad or ws.size.shape != (n_a, 3) or ws.instance_token.shape != (n_a,) or n_t < 2 or n_a < 1:
        raise DatasetError(f"{path}: inconsistent world-state shapes (expected x/y/yaw/speed/present (T, A), size (A, 3), "
                           f"class_name / instance_token (A,) with T = {n_t}, A = {n_a}; bad: {bad or 'size/instance_token/T'})")
    if np.any(np.abs(np.diff(ws.timestamp_us) - SIM_DT_S * 1e6) > _TIME_TOL_US):
        raise DatasetError(f"{path}: timestamp_us is not a uniform {SIM_DT_S} s grid")
    if not ws.present[:, 0].all() or not np.isfinite(np.stack([ws.x[:, 0], ws.y[:, 0], ws.yaw[:, 0], ws.speed[:, 0]])).all():
        raise DatasetError(f"{path}: object 0 (the ego) must be present with finite x/y/yaw/speed at every step")
    unknown = sorted(set(ws.class_name[1:]) - set(CATEGORY_OF_CLASS))
    if unknown:
        raise DatasetError(f"{path}: class names {unknown} have no PDM category (expected one of {sorted(CATEGORY_OF_CLASS)})")
    return ws


def ego_series(ws: WorldStates) -> np.ndarray:
    """(T, 6) global ego states: x, y, yaw, v, a (backward difference of v), yaw rate (backward difference of yaw)."""
    v = ws.speed[:, 0]
    yaw = np.unwrap(ws.yaw[:, 0])
    a = np.concatenate([[0.0], np.diff(v) / SIM_DT_S])
    w = np.concatenate([[0.0], np.diff(yaw) / SIM_DT_S])
    return np.stack([ws.x[:, 0], ws.y[:, 0], ws.yaw[:, 0], v, a, w], axis=1)


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
def _to_frame(xy: np.ndarray, yaw: np.ndarray, pose: Pose) -> tuple[np.ndarray, np.ndarray]:
    """Global (..., 2) points and (...) headings -> the frame of ``pose``."""
    return global_to_ego(np.asarray(xy, dtype=np.float64), pose), pose.inverse().apply_yaw(yaw)


def _rotate_to_frame(vec: np.ndarray, pose: Pose) -> np.ndarray:
    """Global (..., 2) vectors -> the frame of ``pose`` (rotation only)."""
    return global_to_ego(vec, Pose(pose.rotation, np.zeros(3)))


def _ring_to_frame(coords, pose: Pose) -> np.ndarray:
    """(M, 2) ring (closing point dropped) in the frame of ``pose``."""
    return global_to_ego(np.asarray(coords, dtype=np.float64)[:-1, :2], pose)


def _ego_rows(series: np.ndarray, steps: np.ndarray, pose: Pose) -> np.ndarray:
    """(n, 7) x, y, yaw, vx, vy, ax, ay of ego steps ``steps`` in the frame of ``pose`` (module docstring rule)."""
    x, y, yaw, v, a, w = series[steps].T
    c, s = np.cos(yaw), np.sin(yaw)
    vel = np.stack([v * c, v * s], axis=-1)
    acc = np.stack([a * c - v * w * s, a * s + v * w * c], axis=-1)  # (a, v w) in the ego's own frame, rotated to global
    xy, yaw_t = _to_frame(np.stack([x, y], axis=-1), yaw, pose)
    return np.column_stack([xy, yaw_t, _rotate_to_frame(vel, pose), _rotate_to_frame(acc, pose)])


# --------------------------------------------------------------------------------------------
# Map
# --------------------------------------------------------------------------------------------
@dataclass
class LaneGeom:
    """A lane or connector in the global frame: centerline (N, 3), cum (N,) arc length, line, polygon, width (m)."""

    token: str
    centerline: np.ndarray
    cum: np.ndarray
    line: LineString
    polygon: Polygon
    width: float
    is_connector: bool
    incoming: list[str]
    outgoing: list[str]

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Heading of the discretised pose nearest to arc lengths ``s``."""
        return self.centerline[_nearest_index(self.cum, s), 2]

    def piece(self, s0: float, s1: float) -> np.ndarray:
        """(n, 3) centre-line poses with arc length in [s0, s1] (at least the nearest one)."""
        keep = (self.cum >= s0 - 1e-6) & (self.cum <= s1 + 1e-6)
        return self.centerline[keep] if keep.any() else self.centerline[[_nearest_index(self.cum, np.array([s0]))[0]]]


def _locate(lines, points) -> np.ndarray:
    """Arc length of the projection of points on lines (shapely, vectorised). GEOS sets a spurious
    floating-point 'invalid' flag on zero-length segments (the devkit's discretisation repeats
    points at arc joints); the results are finite, so the flag is silenced."""
    with np.errstate(invalid="ignore"):
        return shapely.line_locate_point(lines, points)


def _distance(a, b) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        return shapely.distance(a, b)


def _nearest_index(cum: np.ndarray, s: np.ndarray) -> np.ndarray:
    i = np.clip(np.searchsorted(cum, s), 1, len(cum) - 1)
    return np.where(np.abs(cum[i - 1] - s) <= np.abs(cum[i] - s), i - 1, i)


@dataclass
class MapInfo:
    """What the PDM export derives once per map file (global frame)."""

    emap: ExpansionMap
    lanes: list[LaneGeom]
    index: dict[str, int]
    polygon_tree: STRtree
    line_tree: STRtree
    light_of: dict[str, str]  # connector token -> light token
    intersections: list[Polygon]

    def successors(self, token: str) -> list[str]:
        return [t for t in self.lanes[self.index[token]].outgoing if t in self.index]


_MAP_INFO: weakref.WeakKeyDictionary[ExpansionMap, MapInfo] = weakref.WeakKeyDictionary()


def map_info(path: str) -> MapInfo:
    """The MapInfo of a map-expansion file (cached per loaded ExpansionMap)."""
    if not os.path.isfile(path):
        raise DatasetError(f"{path}: map-expansion file not found (the PDM export needs its drivable area and lanes)")
    try:
        emap = load_expansion_map(path)
        if emap not in _MAP_INFO:
            _MAP_INFO[emap] = _build_map_info(emap)
    except MapFormatError as e:
        raise DatasetError(str(e)) from None
    return _MAP_INFO[emap]


def _build_map_info(emap: ExpansionMap) -> MapInfo:
    with open(emap.path) as f:
        data = json.load(f)
    connectivity = data.get("connectivity", {})
    centerlines = emap.lane_centerlines
    lanes = []
    for layer in ("lane", "lane_connector"):
        for rec in data.get(layer, []):
            cl = centerlines.get(rec["token"])
            has_polygon = cl is not None and rec.get("polygon_token")
            poly = emap._polygon(rec["polygon_token"], layer, rec["token"]) if has_polygon else None
            if poly is None:
                continue
            line = LineString(cl[:, :2])
            con = connectivity.get(rec["token"], {})
            cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(cl[:, :2], axis=0).T))])
            lanes.append(LaneGeom(rec["token"], cl, cum, line, poly, float(poly.area / max(line.length, 1e-6)),
                                  layer == "lane_connector", list(con.get("incoming", [])), list(con.get("outgoing", []))))
    index = {ln.token: i for i, ln in enumerate(lanes)}
    info = MapInfo(emap, lanes, index, STRtree([ln.polygon for ln in lanes]), STRtree([ln.line for ln in lanes]), {},
                   _intersections(lanes))
    info.light_of = _connector_lights(info, data.get("stop_line", []))
    return info


def _intersections(lanes: list[LaneGeom]) -> list[Polygon]:
    """Convex hulls of the connected parts of the union of lane-connector polygons."""
    polys = [ln.polygon for ln in lanes if ln.is_connector]
    if not polys:
        return []
    union = shapely.union_all(polys)
    return [p.convex_hull for p in getattr(union, "geoms", [union]) if isinstance(p, Polygon) and p.area > 0]


def _connector_lights(info: MapInfo, stop_line_records: list[dict]) -> dict[str, str]:
    """connector token -> the light of the stop line crossing its entry zone (module docstring rule)."""
    light_of_stop = {r["token"]: r["traffic_light_tokens"][0] for r in stop_line_records if r.get("traffic_light_tokens")}
    layer = info.emap.layers["stop_line"]
    keep = [i for i, t in enumerate(layer.tokens) if t in light_of_stop]
    if not keep:
        return {}
    stops = [layer.geoms[i] for i in keep]
    tree = STRtree(stops)
    out = {}
    for conn in (ln for ln in info.lanes if ln.is_connector):
        zone = [conn.piece(0.0, LIGHT_ENTRY_FWD_M)]
        for tok in conn.incoming:
            if tok in info.index:
                lane = info.lanes[info.index[tok]]
                zone.append(lane.piece(lane.cum[-1] - LIGHT_ENTRY_BACK_M, lane.cum[-1]))
        zone_geom = shapely.multilinestrings([LineString(z[:, :2]) for z in zone if len(z) >= 2])
        hits = tree.query(zone_geom, predicate="intersects")
        if len(hits):
            start = Point(conn.centerline[0, :2])
            best = hits[int(np.argmin(_distance(np.array(stops, dtype=object)[hits], start)))]
            out[conn.token] = light_of_stop[layer.tokens[keep[best]]]
    return out


# --------------------------------------------------------------------------------------------
# Route
# --------------------------------------------------------------------------------------------
def _match_candidates(info: MapInfo, poses: np.ndarray) -> list[list[tuple[int, float]]]:
    """Per state of ``poses`` (T, 3) global x, y, yaw: [(lane index, cost m)] of lanes it may be driving in."""
    points = shapely.points(poses[:, :2])
    pt, ln = info.polygon_tree.query(points, predicate="dwithin", distance=MATCH_TOLERANCE_M)
    lines = np.array([info.lanes[j].line for j in ln], dtype=object)
    lateral, along = _distance(lines, points[pt]), _locate(lines, points[pt])
    out: list[list[tuple[int, float]]] = [[] for _ in range(len(poses))]
    for p, j, lat, s in zip(pt, ln, lateral, along):
        dpsi = abs(float(wrap_angle(poses[p, 2] - info.lanes[j].heading_at(np.array([s]))[0])))
        if dpsi <= MATCH_MAX_HEADING_RAD:
            out[p].append((int(j), float(lat) + MATCH_HEADING_COST_M_PER_RAD * dpsi))
    return out


def _viterbi(info: MapInfo, candidates: list[list[tuple[int, float]]]) -> list[tuple[int, int]]:
    """Cheapest lane per matched state: [(state index, lane index)], transitions same / successor free, others cost."""
    steps = [t for t, c in enumerate(candidates) if c]
    if not steps:
        return []
    cost = {j: c for j, c in candidates[steps[0]]}
    back: list[dict[int, int]] = []
    for t in steps[1:]:
        new, ptr = {}, {}
        for j, c in candidates[t]:
            via = {i: cost[i] + _switch_cost(info, i, j) for i in cost}
            ptr[j] = min(via, key=via.get)
            new[j] = via[ptr[j]] + c
        cost = new
        back.append(ptr)
    j = min(cost, key=cost.get)
    path = [j]
    for ptr in reversed(back):
        j = ptr[j]
        path.append(j)
    return list(zip(steps, reversed(path)))


def _switch_cost(info: MapInfo, i: int, j: int) -> float:
    """Cost of lane i at one matched state -> lane j at the next: 0 for the same lane or a successor."""
    return 0.0 if i == j or info.lanes[j].token in info.lanes[i].outgoing else MATCH_SWITCH_COST_M


def _graph_path(info: MapInfo, a: str, b: str) -> list[str] | None:
    """Lanes strictly between a and b along successors (BFS up to MATCH_GAP_HOPS hops), None if b is not reachable."""
    queue, seen = deque([(a, [])]), {a}
    while queue:
        tok, via = queue.popleft()
        for nxt in info.successors(tok):
            if nxt == b:
                return via
            if nxt not in seen and len(via) + 1 < MATCH_GAP_HOPS:
                seen.add(nxt)
                queue.append((nxt, via + [nxt]))
    return None


@dataclass
class RouteStep:
    """One lane of the route; ``enter`` / ``leave``: the ego state index where the ego switched into / out of it
    across a non-topological transition (lane change), None where the lane is entered / left at its end."""

    token: str
    enter: int | None = None
    leave: int | None = None


def route_lanes(info: MapInfo, poses: np.ndarray) -> list[RouteStep]:
    """The lane sequence the ego traverses, in driving order, from its (T, 3) global states x, y, yaw.

    States are matched to lanes whose polygon lies within MATCH_TOLERANCE_M and whose heading is
    within MATCH_MAX_HEADING_RAD (cost: lateral distance + MATCH_HEADING_COST_M_PER_RAD * heading
    error); a Viterbi pass picks the cheapest sequence where staying in a lane or moving to a
    successor is free and any other switch costs MATCH_SWITCH_COST_M. Lanes skipped between two
    matched states are filled in from the lane graph (up to MATCH_GAP_HOPS); a switch with no
    graph path is a lane change, recorded in ``enter`` / ``leave``. States matching no lane are
    ignored.
    """
    route: list[RouteStep] = []
    for t, j in _viterbi(info, _match_candidates(info, poses)):
        tok = info.lanes[j].token
        if route and route[-1].token == tok:
            continue
        if route:
            via = _graph_path(info, route[-1].token, tok)
            if via is None:
                route[-1].leave = t
            route.extend(RouteStep(v) for v in via or [])
            route.append(RouteStep(tok, enter=None if via is not None else t))
        else:
            route.append(RouteStep(tok))
    return route


def _parallel_fraction(a: LaneGeom, b: LaneGeom) -> float:
    """Fraction of b's centre-line poses beside a: projecting inside a, within NEIGHBOUR_LATERAL_WIDTHS * a.width, heading close."""
    pts = shapely.points(b.centerline[:, :2])
    s = _locate(a.line, pts)
    ok = (s > 1e-3) & (s < a.line.length - 1e-3)
    ok &= _distance(a.line, pts) <= NEIGHBOUR_LATERAL_WIDTHS * a.width
    ok &= np.abs(wrap_angle(b.centerline[:, 2] - a.heading_at(s))) <= NEIGHBOUR_MAX_HEADING_RAD
    return float(ok.mean())


def route_neighbourhood(info: MapInfo, route_tokens: list[str]) -> set[str]:
    """The on-route lanes: route lanes plus, transitively, their same-direction neighbours.

    b is a neighbour of a when at least NEIGHBOUR_MIN_FRACTION of b's centre-line poses lie beside
    a (or of a's beside b): projecting onto a's interior (not past its ends, so successors and
    predecessors never qualify), within NEIGHBOUR_LATERAL_WIDTHS lane widths (polygon area /
    length) laterally, heading within NEIGHBOUR_MAX_HEADING_RAD. The closure over this relation
    approximates NAVSIM's roadblocks (all lanes side by side in one direction); a turn connector
    sharing only its first metres with a straight one is not a neighbour.
    """
    on = {t for t in route_tokens if t in info.index}
    queue = deque(on)
    while queue:
        a = info.lanes[info.index[queue.popleft()]]
        for j in info.line_tree.query(a.line, predicate="dwithin", distance=NEIGHBOUR_LATERAL_WIDTHS * a.width):
            b = info.lanes[j]
            if b.token in on:
                continue
            if max(_parallel_fraction(a, b), _parallel_fraction(b, a)) >= NEIGHBOUR_MIN_FRACTION:
                on.add(b.token)
                queue.append(b.token)
    return on


def route_polyline(info: MapInfo, route: list[RouteStep], poses: np.ndarray) -> np.ndarray:
    """(N, 3) global x, y, heading: the route lanes' centre lines concatenated in driving order.

    A lane is taken whole, except across a lane change, where both lanes are cut at the
    projection of the ego state of the switch. Repeated points (a lane's end = the next one's
    start) are dropped.
    """
    pieces = []
    for step in route:
        lane = info.lanes[info.index[step.token]]
        s0 = 0.0 if step.enter is None else float(_locate(lane.line, Point(poses[step.enter, :2])))
        s1 = float(lane.cum[-1]) if step.leave is None else float(_locate(lane.line, Point(poses[step.leave, :2])))
        pieces.append(lane.piece(s0, s1))
    if not pieces:
        return np.zeros((0, 3))
    pts = np.concatenate(pieces)
    keep = np.concatenate([[True], np.hypot(*np.diff(pts[:, :2], axis=0).T) > 1e-3])
    return pts[keep]


# --------------------------------------------------------------------------------------------
# One scene (all keyframes share its world states, route and map)
# --------------------------------------------------------------------------------------------
@dataclass
class _SceneContext:
    name: str
    sample_tokens: list[str]
    timestamps: np.ndarray  # (K,) µs
    ego_poses: list[Pose]
    ws: WorldStates
    series: np.ndarray  # (T, 6) ego_series
    info: MapInfo
    on_route: set[str]
    route: np.ndarray  # (N, 3) global route centre line
    light_changes: dict  # light token -> (times_us, states), the reader's parsed sidecar
    speed_limit_mps: float
    radius_m: float


def world_states_path(reader: NuScenesReader, scene_name: str) -> str:
    """``<dataroot>/<version>/world_states/<scene>.npz``: the sidecar the export reads a scene's agents from."""
    return os.path.join(reader.dataroot, reader.version, "world_states", f"{scene_name}.npz")


def missing_world_states(reader: NuScenesReader) -> list[str]:
    """The world-state sidecar files of ``reader``'s scenes that do not exist (real nuScenes has none)."""
    return [p for p in (world_states_path(reader, s.name) for s in reader._scenes) if not os.path.isfile(p)]


def _scene_context(reader: NuScenesReader, scene, speed_limit_mps: float, radius_m: float) -> _SceneContext:
    ws = load_world_states(world_states_path(reader, scene.name))
    info = map_info(os.path.join(reader.dataroot, "maps", "expansion", f"{scene.location}.json"))
    series = ego_series(ws)
    route = route_lanes(info, series[:, :3])
    return _SceneContext(scene.name, list(scene.sample_tokens), np.asarray(scene.timestamps), list(scene.ego_poses), ws,
                         series, info, route_neighbourhood(info, [r.token for r in route]),
                         route_polyline(info, route, series[:, :3]), reader._light_states.get(scene.name, {}),
                         speed_limit_mps, radius_m)


def _exportable(ctx: _SceneContext) -> list[tuple[int, int]]:
    """(keyframe index, world step) of the keyframes with a 4 s world-state future and 8 future keyframes."""
    out = []
    for k, t_us in enumerate(ctx.timestamps):
        step = ctx.ws.step_of(int(t_us))
        if step + PDM_STEPS < len(ctx.ws.timestamp_us) and k + NAVSIM_FUTURE_STEPS < len(ctx.sample_tokens):
            out.append((k, step))
    return out


def _agents(ctx: _SceneContext, step: int, pose: Pose) -> list[PDMAgent]:
    ws, h = ctx.ws, slice(step, step + PDM_STEPS + 1)
    present = ws.present[h, 1:]
    dist = np.hypot(ws.x[h, 1:] - ws.x[h, :1], ws.y[h, 1:] - ws.y[h, :1])
    near = np.flatnonzero((present & (dist <= ctx.radius_m)).any(axis=0)) + 1
    xy, yaw = _to_frame(np.stack([ws.x[h, near], ws.y[h, near]], axis=-1), ws.yaw[h, near], pose)
    vel = _rotate_to_frame(ws.speed[h, near, None] * np.stack([np.cos(ws.yaw[h, near]), np.sin(ws.yaw[h, near])], axis=-1), pose)
    states = np.concatenate([xy, yaw[..., None], vel], axis=-1)  # (41, n, 5)
    states[~ws.present[h, near]] = np.nan
    return [PDMAgent(ws.instance_token[a] or f"{ctx.name}/object-{a}", CATEGORY_OF_CLASS[ws.class_name[a]],
                     float(ws.size[a, 0]), float(ws.size[a, 1]), states[:, i].copy()) for i, a in enumerate(near)]


def _ego(ctx: _SceneContext, step: int, pose: Pose) -> PDMEgo:
    first = max(0, step - PAST_STEPS)
    rows = _ego_rows(ctx.series, np.arange(first, step + 1), pose)
    t_s = (np.arange(first, step) - step) * PDM_DT_S
    now, past = rows[-1], rows[:-1].copy()
    c, s = np.cos(past[:, 2]), np.sin(past[:, 2])  # past vectors: frame at t -> each row's own frame
    for i in (3, 5):
        past[:, i], past[:, i + 1] = c * past[:, i] + s * past[:, i + 1], -s * past[:, i] + c * past[:, i + 1]
    return PDMEgo(velocity=now[3:5].copy(), acceleration=now[5:7].copy(), yaw_rate=float(ctx.series[step, 5]),
                  past=np.column_stack([t_s, past]).reshape(-1, 8))


def _clip_to_disc(centerline: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """The poses of a (N, 3) centre line from the first to the last one inside the disc, plus one more on each side
    (a contiguous piece, >= 2 poses; the two nearest ones when none is inside)."""
    dist = np.hypot(*(centerline[:, :2] - centre).T)
    inside = np.flatnonzero(dist <= radius)
    if len(inside) == 0:
        inside = np.array([int(np.argmin(dist))])
    i0, i1 = max(inside[0] - 1, 0), min(inside[-1] + 1, len(centerline) - 1)
    return centerline[i0: max(i1, i0 + 1) + 1]


def _map_crop(ctx: _SceneContext, pose: Pose) -> tuple[list, list[PDMLane], list[np.ndarray], list[str]]:
    """drivable_area, lanes, intersections in the frame at t, and the light tokens in the crop disc."""
    info = ctx.info
    disc = Point(pose.translation[:2]).buffer(ctx.radius_m, quad_segs=16)
    drivable = shapely.intersection(info.emap.drivable_union, disc)
    areas = [(_ring_to_frame(p.exterior.coords, pose), [_ring_to_frame(r.coords, pose) for r in p.interiors])
             for p in getattr(drivable, "geoms", [drivable]) if isinstance(p, Polygon) and p.area > 0]
    lanes = []
    for j in np.sort(info.polygon_tree.query(disc, predicate="intersects")):
        ln = info.lanes[j]
        cl = _clip_to_disc(ln.centerline, pose.translation[:2], ctx.radius_m)
        xy, heading = _to_frame(cl[:, :2], cl[:, 2], pose)
        lanes.append(PDMLane(ln.token, np.column_stack([xy, heading]), _ring_to_frame(ln.polygon.exterior.coords, pose),
                             ctx.speed_limit_mps, ln.token in ctx.on_route, ln.is_connector, info.light_of.get(ln.token)))
    crossings = [_ring_to_frame(p.exterior.coords, pose) for p in info.intersections if p.intersects(disc)]
    light_layer = info.emap.layers["traffic_light"]
    tokens = [ln.light for ln in lanes if ln.light] + [light_layer.tokens[i] for i in light_layer.query(disc)]
    return areas, lanes, crossings, list(dict.fromkeys(tokens))


def light_states_over_horizon(changes: dict, tokens: list[str], t_us: int) -> dict[str, list[str]]:
    """token -> 41 states at t_us + k * 0.1 s: the last change with time <= tau, 'unknown' if none.

    changes: light token -> (sorted times µs, states), as the reader parses the sidecar.
    """
    taus = t_us + np.rint(np.arange(PDM_STEPS + 1) * PDM_DT_S * 1e6).astype(np.int64)
    out = {}
    for tok in tokens:
        times, values = changes.get(tok, ([], []))
        idx = np.searchsorted(np.asarray(times, dtype=np.int64), taus, side="right") - 1
        out[tok] = [values[i] if i >= 0 else "unknown" for i in idx]
    return out


def _route_crop(ctx: _SceneContext, pose: Pose) -> np.ndarray:
    """(N, 3) the route centre line within ``radius_m`` of arc length of the ego's projection, frame at t."""
    route = ctx.route
    if len(route) < 2:
        raise DatasetError(f"{ctx.ws.path}: the ego's states match no lane of the map, so the scene has no route")
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(route[:, :2], axis=0).T))])
    s0 = float(_locate(LineString(route[:, :2]), Point(pose.translation[:2])))
    piece = route[(cum >= s0 - ctx.radius_m) & (cum <= s0 + ctx.radius_m)]
    xy, heading = _to_frame(piece[:, :2], piece[:, 2], pose)
    return np.column_stack([xy, heading])


def _check_alignment(ctx: _SceneContext, k: int, step: int) -> None:
    pose = ctx.ego_poses[k]
    gap = float(np.hypot(*(ctx.series[step, :2] - pose.translation[:2])))
    if gap > 0.1:
        raise DatasetError(f"{ctx.ws.path}: ego state at step {step} is {gap:.2f} m from keyframe {ctx.sample_tokens[k]}'s ego pose "
                           f"(sidecar and tables disagree)")


def _scene_at(ctx: _SceneContext, k: int, step: int) -> PDMScene:
    _check_alignment(ctx, k, step)
    pose = ctx.ego_poses[k]
    future = step + STEPS_PER_KEYFRAME * np.arange(1, NAVSIM_FUTURE_STEPS + 1)
    xy, heading = _to_frame(ctx.series[future, :2], ctx.series[future, 2], pose)
    areas, lanes, crossings, light_tokens = _map_crop(ctx, pose)
    prev_pose = None
    if k > 0:
        pxy, pyaw = _to_frame(ctx.ego_poses[k - 1].translation[:2], ctx.ego_poses[k - 1].yaw, pose)
        prev_pose = np.array([pxy[0], pxy[1], float(pyaw)])
    return PDMScene(token=ctx.sample_tokens[k], ego=_ego(ctx, step, pose), drivable_area=areas, lanes=lanes,
                    intersections=crossings, route_centerline=_route_crop(ctx, pose),
                    lights=light_states_over_horizon(ctx.light_changes, light_tokens, int(ctx.timestamps[k])),
                    agents=_agents(ctx, step, pose), human=np.column_stack([xy, heading]),
                    previous_token=ctx.sample_tokens[k - 1] if k > 0 else None, previous_pose=prev_pose)


# --------------------------------------------------------------------------------------------
# API
# --------------------------------------------------------------------------------------------
def export_scenes(dataroot: str, split: str | None, version: str = VERSION, speed_limit_mps: float = DEFAULT_SPEED_LIMIT_MPS,
                  radius_m: float = DEFAULT_RADIUS_M, reader: NuScenesReader | None = None) -> list[PDMScene]:
    """PDM scenes of every exportable keyframe of ``split`` (reader order: scenes, then time).

    dataroot / version / split: as ``NuScenesReader`` takes them (e.g. split 'synthetic_val');
    ``reader``: an already built reader of that dataset and split (else one is built).
    speed_limit_mps: every lane's speed limit; radius_m: map crop disc, agent and route radius (m).
    """
    if not (speed_limit_mps > 0 and radius_m > 0):
        raise ValueError(f"{speed_limit_mps=} and {radius_m=} must be > 0")
    reader = reader if reader is not None else NuScenesReader(dataroot, version, split=split)
    scenes = []
    for scene in reader._scenes:
        ctx = _scene_context(reader, scene, speed_limit_mps, radius_m)
        scenes.extend(_scene_at(ctx, k, step) for k, step in _exportable(ctx))
    return scenes


def export_scenes_file(dataroot: str, split: str | None, out_path: str, **kwargs) -> int:
    """Export (``export_scenes`` keyword arguments) and write ``out_path`` with ``save_scenes``; returns the scene count."""
    scenes = export_scenes(dataroot, split, **kwargs)
    save_scenes(scenes, out_path)
    return len(scenes)

