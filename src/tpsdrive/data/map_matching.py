"""The vector map as lanes with geometry and topology (`MapInfo`), and the ego's route through it.

    info = map_info(<dataroot>/maps/expansion/<location>.json)    # lanes, connectors, lights, intersections
    route = route_lanes(info, poses)             # (S, 3) global ego poses -> the lane sequence (Viterbi map matching)
    on_route = route_neighbourhood(info, [r.token for r in route])   # + same-direction parallel neighbours
    centre = route_polyline(info, route, poses)  # (M, 2) the route's centre line, global frame

Pure map-JSON geometry (`ExpansionMap` and the JSON's lane / stop-line records), so real nuScenes maps
take the same path. Read by the PDM scene export (eval/pdm/export.py: its docstring's ``map`` and
``on_route`` entries say how each field is derived).
"""

from __future__ import annotations

import json
import os
import weakref
from collections import deque
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.strtree import STRtree

from ..errors import DatasetError
from ..frames import wrap_angle
from .map_expansion import ExpansionMap, MapFormatError, load_expansion_map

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


def locate(lines, points) -> np.ndarray:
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


def _match_candidates(info: MapInfo, poses: np.ndarray) -> list[list[tuple[int, float]]]:
    """Per state of ``poses`` (T, 3) global x, y, yaw: [(lane index, cost m)] of lanes it may be driving in."""
    points = shapely.points(poses[:, :2])
    pt, ln = info.polygon_tree.query(points, predicate="dwithin", distance=MATCH_TOLERANCE_M)
    lines = np.array([info.lanes[j].line for j in ln], dtype=object)
    lateral, along = _distance(lines, points[pt]), locate(lines, points[pt])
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
    s = locate(a.line, pts)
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
        s0 = 0.0 if step.enter is None else float(locate(lane.line, Point(poses[step.enter, :2])))
        s1 = float(lane.cum[-1]) if step.leave is None else float(locate(lane.line, Point(poses[step.leave, :2])))
        pieces.append(lane.piece(s0, s1))
    if not pieces:
        return np.zeros((0, 3))
    pts = np.concatenate(pieces)
    keep = np.concatenate([[True], np.hypot(*np.diff(pts[:, :2], axis=0).T) > 1e-3])
    return pts[keep]


