"""Traffic simulation at 10 Hz: lane-following vehicles (IDM car-following, traffic lights,
intersection yielding), pedestrians crossing at crosswalks, towed trailers, static objects.

Every moving vehicle, the expert ego included, runs the same driver model:
- longitudinal control: the Intelligent Driver Model (Treiber et al. 2000) against the
  nearest obstacle in its corridor (other agents as chains of circles; walking
  pedestrians also at their positions over the next 3 s), a virtual stopped obstacle at
  a stop line it may not pass, and before a crosswalk a pedestrian is crossing;
- the desired speed is capped by the speed limit and by the lateral-acceleration
  limit on the curvature ahead (v <= sqrt(a_lat / kappa));
- traffic lights: at green a vehicle commits to its connector if no conflicting
  connector is occupied and, for turns, no higher-priority vehicle (straight > right >
  left) is due within 5 s; at yellow it goes only if it cannot stop comfortably; at red
  it stops. Committed vehicles that can still stop comfortably when the light turns
  yellow, or at all when it turns red, give their commitment back.
Lateral motion is exact path following: the reference point (box centre for agents,
rear axle for the ego) stays on the lane centre line, which for the ego is the
kinematic bicycle model with steering atan(wheelbase * curvature).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString

from ...constants import EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M, EGO_WIDTH_M, SIM_DT_S
from ...frames import wrap_angle
from .geometry import Path, concatenate
from .layout import Lane, RoadMap

ROUTE_STEP_M = 0.25
IDM_ACCEL = 1.6  # m/s²
IDM_DECEL = 2.0  # comfortable braking, m/s²
IDM_HEADWAY_S = 1.3
IDM_MIN_GAP_M = 2.5
MAX_BRAKE = 8.0  # emergency braking, m/s²
LATERAL_ACCEL = 2.5  # m/s², curve speed limit
CORRIDOR_MARGIN_M = 0.25  # on top of the circles' own ~10 % over-cover of the width
YELLOW_STOP_DECEL = 3.0  # a committed vehicle that can stop with this at yellow stops
PRIORITY = {"straight": 2, "right": 1, "left": 0}


@dataclass
class Stop:
    """A stop line on a route: route arc length of its near edge and the connector after it."""

    s: float
    connector: str
    conn_s0: float
    conn_s1: float
    light: str
    turn: str


class Route:
    """A path sampled every ROUTE_STEP_M: xy (N, 2), yaw (N,), curvature (N,), global frame."""

    def __init__(self, path: Path, stops: list[Stop] | None = None, lanes: list[str] | None = None) -> None:
        pts = path.polyline(ROUTE_STEP_M)
        self.xy = pts[:, :2]
        self.yaw = pts[:, 2]
        self.s = np.linspace(0.0, path.length, len(pts))
        self.curvature = path.curvature_at(self.s)
        self.length = path.length
        self.stops = stops or []
        self.lanes = lanes or []
        self.crosswalks: dict[str, tuple[float, float]] = {}

    @staticmethod
    def from_lanes(road: RoadMap, tokens: list[str], start_s: float = 0.0) -> "Route":
        lanes = [road.lanes[t] for t in tokens]
        offsets = np.cumsum([0.0] + [lane.path.length for lane in lanes])
        stops = []
        for i, lane in enumerate(lanes):
            if lane.stop_s is not None and i + 1 < len(lanes) and lanes[i + 1].is_connector:
                conn = lanes[i + 1]
                light = road.light_of_arm(lane.arm)
                stops.append(Stop(offsets[i] + lane.stop_s, conn.token, offsets[i + 1], offsets[i + 2],
                                  light.token, conn.turn))
        route = Route(concatenate([lane.path for lane in lanes]), stops, tokens)
        route.attach_crosswalks(road)
        return route

    @staticmethod
    def from_polyline(xy: np.ndarray) -> "Route":
        """A pedestrian route through the given (N, 2) points (straight pieces)."""
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        s_knots = np.concatenate([[0.0], np.cumsum(seg)])
        route = Route.__new__(Route)
        route.s = np.arange(0.0, s_knots[-1] + 1e-9, ROUTE_STEP_M)
        route.xy = np.stack([np.interp(route.s, s_knots, xy[:, 0]), np.interp(route.s, s_knots, xy[:, 1])], axis=1)
        d = np.gradient(route.xy, axis=0)
        route.yaw = np.arctan2(d[:, 1], d[:, 0])
        route.curvature = np.zeros_like(route.s)
        route.length = float(route.s[-1])
        route.stops, route.lanes, route.crosswalks = [], [], {}
        return route

    @staticmethod
    def from_points(xy: np.ndarray, stops: list[Stop] | None = None, lanes: list[str] | None = None) -> "Route":
        """A vehicle route through a dense, smooth (N, 2) point sequence (e.g. a lane change; at most ~1 m apart),
        resampled every ROUTE_STEP_M by arc length; yaw and curvature by finite differences (the curvature
        smoothed over ~2 m, so the curve-speed limit sees the manoeuvre, not the sampling). `stops` are in this
        route's arc length."""
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-6])
        xy, s_knots = xy[keep], np.concatenate([[0.0], np.cumsum(seg[seg > 1e-6])])
        route = Route.__new__(Route)
        route.s = np.arange(0.0, s_knots[-1] + 1e-9, ROUTE_STEP_M)
        route.xy = np.stack([np.interp(route.s, s_knots, xy[:, 0]), np.interp(route.s, s_knots, xy[:, 1])], axis=1)
        d = np.gradient(route.xy, axis=0)
        route.yaw = np.arctan2(d[:, 1], d[:, 0])
        kappa = np.gradient(np.unwrap(route.yaw), ROUTE_STEP_M)
        window = np.ones(9) / 9.0
        route.curvature = np.convolve(np.pad(kappa, 4, mode="edge"), window, mode="valid")
        route.length = float(route.s[-1])
        route.stops, route.lanes, route.crosswalks = list(stops or []), list(lanes or []), {}
        return route

    def attach_crosswalks(self, road: RoadMap) -> None:
        """Record the arc-length interval of every crosswalk this route passes through."""
        line = LineString(self.xy)
        for cw in road.crosswalks:
            inter = line.intersection(cw.polygon)
            if inter.is_empty:
                continue
            pts = shapely.get_coordinates(inter)
            proj = shapely.line_locate_point(line, shapely.points(pts))
            self.crosswalks[cw.token] = (float(proj.min()), float(proj.max()))

    def index(self, s: np.ndarray | float) -> np.ndarray:
        return np.clip(np.rint(np.asarray(s) / ROUTE_STEP_M).astype(int), 0, len(self.s) - 1)

    def pose(self, s: float) -> tuple[float, float, float]:
        """Interpolated (x, y, yaw) at arc length s."""
        s = float(np.clip(s, 0.0, self.length))
        i = min(int(s / ROUTE_STEP_M), len(self.s) - 2)
        f = (s - self.s[i]) / max(self.s[i + 1] - self.s[i], 1e-9)
        x, y = self.xy[i] + f * (self.xy[i + 1] - self.xy[i])
        dyaw = wrap_angle(self.yaw[i + 1] - self.yaw[i])
        return float(x), float(y), float(wrap_angle(self.yaw[i] + f * dyaw))


@dataclass
class Agent:
    """One simulated object. For route followers `s` is the arc length of the reference point."""

    id: int
    cls: str
    size: tuple[float, float, float]  # (length, width, height)
    kind: str  # 'vehicle' | 'pedestrian' | 'static'
    route: Route | None = None
    s: float = 0.0
    v: float = 0.0
    v_des: float = 0.0
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)  # static objects and the current pose of movers
    is_ego: bool = False
    parked: bool = False
    has_rider: bool = True
    tow: tuple[int, float] | None = None  # (tractor id, gap between reference points along the route)
    active: bool = True
    committed: set[int] = field(default_factory=set)  # indices into route.stops
    crossing: dict[str, tuple[float, float]] = field(default_factory=dict)  # pedestrians: crosswalk -> (s_in, s_out)
    accel: float = 0.0
    external: bool = False  # driven from outside (the closed-loop ego): `step` neither accelerates nor moves it

    @property
    def front_offset(self) -> float:
        """Distance from the reference point to the front bumper along the path."""
        if self.is_ego:
            return EGO_ORIGIN_TO_BOX_CENTRE_M + EGO_LENGTH_M / 2
        return self.size[0] / 2

    @property
    def rear_offset(self) -> float:
        if self.is_ego:
            return EGO_LENGTH_M / 2 - EGO_ORIGIN_TO_BOX_CENTRE_M
        return self.size[0] / 2

    def box_centre(self) -> tuple[float, float, float]:
        x, y, yaw = self.pose
        if self.is_ego:
            return x + EGO_ORIGIN_TO_BOX_CENTRE_M * np.cos(yaw), y + EGO_ORIGIN_TO_BOX_CENTRE_M * np.sin(yaw), yaw
        return x, y, yaw


@dataclass
class History:
    """Per-step states, (T, A) arrays over all agents ever created (ego is agent 0)."""

    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    yaw_rate: np.ndarray
    present: np.ndarray
    attribute: np.ndarray  # object array of attribute names
    light_states: dict[str, np.ndarray]  # light token -> (T,) states
    front_s: np.ndarray  # (T, A) route arc length of the front bumper (nan for static)


def _idm(v: float, v0: float, gap: float, v_lead: float) -> float:
    v0 = max(v0, 0.1)
    s_star = IDM_MIN_GAP_M + max(0.0, v * IDM_HEADWAY_S + v * (v - v_lead) / (2 * np.sqrt(IDM_ACCEL * IDM_DECEL)))
    return IDM_ACCEL * (1 - (v / v0) ** 4 - (s_star / max(gap, 0.1)) ** 2)


class TrafficSimulator:
    """Runs the world forward; `agents[0]` is the ego."""

    def __init__(self, road: RoadMap, agents: list[Agent], conflicts: dict[str, set[str]], spawner=None) -> None:
        self.road = road
        self.agents = agents
        self.conflicts = conflicts
        self.spawner = spawner
        self.occupancy: dict[str, set[int]] = {}
        self.t = 0.0

    # --- obstacles -------------------------------------------------------------------------
    def _circles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Obstacle circles of all active agents: centres (K, 2), radii (K,), owner ids (K,), velocities (K, 2)."""
        cs, rs, owners, vels = [], [], [], []
        for ag in self.agents:
            if not ag.active:
                continue
            x, y, yaw = ag.box_centre()
            length, width = (EGO_LENGTH_M, EGO_WIDTH_M) if ag.is_ego else ag.size[:2]
            n = max(1, int(np.ceil(2.0 * length / width)))  # circles every half width: tight cover
            spacing = length / n
            offs = (np.arange(n) + 0.5) * spacing - length / 2
            r = float(np.hypot(width / 2, spacing / 2))
            vel = ag.v * np.array([np.cos(yaw), np.sin(yaw)])
            for o in offs:
                cs.append((x + o * np.cos(yaw), y + o * np.sin(yaw)))
                rs.append(r)
                owners.append(ag.id)
                vels.append(vel)
            if ag.kind == "pedestrian" and ag.v > 0.05:  # where it will walk in the next 3 s
                for dt in (0.75, 1.5, 2.25, 3.0):
                    px, py, _ = ag.route.pose(ag.s + ag.v * dt)
                    cs.append((px, py))
                    rs.append(r)
                    owners.append(ag.id)
                    vels.append(vel)
        if not cs:
            return np.zeros((0, 2)), np.zeros(0), np.zeros(0, int), np.zeros((0, 2))
        return np.array(cs), np.array(rs), np.array(owners), np.array(vels)

    def _crossing_peds(self) -> set[str]:
        """Crosswalks with a pedestrian on their road part now."""
        busy = set()
        for ag in self.agents:
            if ag.active and ag.kind == "pedestrian":
                for cw, (a, b) in ag.crossing.items():
                    if a - 0.5 <= ag.s <= b:
                        busy.add(cw)
        return busy

    # --- decisions ---------------------------------------------------------------------------
    def _light(self, token: str) -> str:
        return str(self.road.light_state(token, self.t))

    def _may_enter(self, ag: Agent, stop: Stop, d: float) -> bool:
        state = self._light(stop.light)
        if state == "red":
            return False
        if state == "yellow" and ag.v ** 2 / (2 * YELLOW_STOP_DECEL) < d:
            return False
        conflicting = self.conflicts.get(stop.connector, set())
        if any(self.occupancy.get(c) for c in conflicting):
            return False
        if stop.turn != "straight":
            for other in self.agents:
                if other is ag or not other.active or other.kind != "vehicle" or other.route is None:
                    continue
                nxt = self._next_stop(other)
                if nxt is None:
                    continue
                j, st = nxt
                if st.connector in conflicting and PRIORITY[st.turn] > PRIORITY[stop.turn]:
                    d_other = st.s - (other.s + other.front_offset)
                    if self._light(st.light) != "red" and d_other / max(other.v, 0.5) < 5.0:
                        return False
        return True

    @staticmethod
    def _next_stop(ag: Agent) -> tuple[int, Stop] | None:
        front = ag.s + ag.front_offset
        for j, st in enumerate(ag.route.stops):
            if j not in ag.committed and front < st.s + 0.5:
                return j, st
        return None

    def _commit(self, ag: Agent, j: int) -> None:
        ag.committed.add(j)
        self.occupancy.setdefault(ag.route.stops[j].connector, set()).add(ag.id)

    def _release(self, ag: Agent, j: int) -> None:
        ag.committed.discard(j)
        self.occupancy.get(ag.route.stops[j].connector, set()).discard(ag.id)

    def _vehicle_accel(self, ag: Agent, circles, busy_crosswalks: set[str]) -> float:
        route = ag.route
        front = ag.s + ag.front_offset
        lookahead = max(35.0, ag.v * 4.0 + 20.0)
        d = np.arange(0.0, lookahead, 1.0)
        idx = route.index(front + d)
        in_route = front + d <= route.length
        half_w = (EGO_WIDTH_M if ag.is_ego else ag.size[1]) / 2
        # Desired speed: limit, and curvature over the next braking distance.
        kappa = np.abs(route.curvature[idx[in_route]]) if in_route.any() else np.zeros(1)
        window = d[in_route] <= ag.v ** 2 / (2 * IDM_DECEL) + 10.0
        v_curve = np.sqrt(LATERAL_ACCEL / np.maximum(kappa[window], 1e-6)).min() if window.any() else np.inf
        v0 = min(ag.v_des, v_curve)
        accels = [_idm(ag.v, v0, 1e3, ag.v)]
        # Obstacles in the corridor.
        centres, radii, owners, vels = circles
        skip = {ag.id}
        if ag.tow is not None:
            skip.add(ag.tow[0])
        for other in self.agents:
            if other.tow is not None and other.tow[0] == ag.id:
                skip.add(other.id)
        if len(centres):
            pts = route.xy[idx[in_route]]
            if len(pts):
                dist = np.linalg.norm(pts[:, None, :] - centres[None, :, :], axis=2)  # (P, K)
                blocked = dist < radii[None, :] + half_w + CORRIDOR_MARGIN_M
                blocked &= ~np.isin(owners, list(skip))[None, :]
                rows = np.flatnonzero(blocked.any(axis=1))
                if len(rows):
                    j = rows[0]
                    k = np.flatnonzero(blocked[j])
                    heading = route.yaw[idx[in_route][j]]
                    v_lead = float(np.clip(vels[k] @ np.array([np.cos(heading), np.sin(heading)]), 0.0, None).min())
                    accels.append(_idm(ag.v, v0, d[in_route][j], v_lead))
        # Traffic lights.
        for j, st in enumerate(route.stops):
            gap = st.s - front
            if j in ag.committed:
                if gap > 0.5:
                    state = self._light(st.light)
                    can_stop_comfortably = ag.v ** 2 / (2 * YELLOW_STOP_DECEL) < gap - 0.5
                    can_stop = ag.v ** 2 / (2 * MAX_BRAKE) < gap - 0.2
                    if (state == "yellow" and can_stop_comfortably) or (state == "red" and can_stop):
                        self._release(ag, j)
                    else:
                        continue
                else:
                    continue
            if gap < -0.5 or gap > lookahead:
                continue
            decide_dist = ag.v ** 2 / (2 * IDM_DECEL) + 8.0
            if gap <= decide_dist and self._may_enter(ag, st, gap):
                self._commit(ag, j)
                continue
            if gap <= decide_dist or self._light(st.light) != "green":
                accels.append(_idm(ag.v, v0, max(gap, 0.05), 0.0))
            break  # later stops matter only after this one
        # Crosswalks with a pedestrian on them.
        for cw, (a, _b) in route.crosswalks.items():
            if cw in busy_crosswalks and front < a and a - front < lookahead:
                accels.append(_idm(ag.v, v0, max(a - front - 1.0, 0.05), 0.0))
        return float(np.clip(min(accels), -MAX_BRAKE, IDM_ACCEL))

    def _ped_may_cross(self, cw_token: str, crossing_time_s: float) -> bool:
        """At a signalised crosswalk: only while the arm's vehicles have red long enough to finish crossing."""
        cw = next(c for c in self.road.crosswalks if c.token == cw_token)
        if cw.arm is not None:
            light = self.road.light_of_arm(cw.arm)
            if self.road.signal.red_remaining(light.group, self.t) < crossing_time_s + 1.0:
                return False
        for other in self.agents:
            if not other.active or other.kind != "vehicle" or other.route is None or cw_token not in other.route.crosswalks:
                continue
            a, b = other.route.crosswalks[cw_token]
            front, rear = other.s + other.front_offset, other.s - other.rear_offset
            if rear > b + 0.5:
                continue  # already past
            held = any(j not in other.committed and st.s < a and front < st.s + 0.5 and self._light(st.light) == "red"
                       for j, st in enumerate(other.route.stops))
            if held:
                continue
            if front >= a - 0.5 or (a - front) < other.v * 6.0 + 10.0:
                return False
        return True

    # --- stepping ----------------------------------------------------------------------------
    def step(self, rng: np.random.Generator) -> None:
        circles = self._circles()
        busy = self._crossing_peds()
        accel: dict[int, float] = {}
        for ag in self.agents:
            if not ag.active or ag.kind == "static" or ag.tow is not None or ag.external:
                continue
            if ag.kind == "vehicle":
                accel[ag.id] = self._vehicle_accel(ag, circles, busy)
            else:
                accel[ag.id] = 0.0
                ag.v = ag.v_des
                for cw, (a, b) in ag.crossing.items():
                    if a - 0.6 <= ag.s < a - 0.2 and not self._ped_may_cross(cw, (b - a) / max(ag.v_des, 0.1)):
                        ag.v = 0.0
        by_id = {ag.id: ag for ag in self.agents}
        for ag in self.agents:
            if ag.id not in accel:
                continue
            v_new = max(0.0, ag.v + accel[ag.id] * SIM_DT_S)
            ag.s += 0.5 * (ag.v + v_new) * SIM_DT_S if ag.kind == "vehicle" else ag.v * SIM_DT_S
            ag.accel = (v_new - ag.v) / SIM_DT_S if ag.kind == "vehicle" else 0.0
            if ag.kind == "vehicle":
                ag.v = v_new
        for ag in self.agents:
            if ag.tow is not None and ag.active:
                tractor = by_id[ag.tow[0]]
                ag.s, ag.v, ag.accel = tractor.s - ag.tow[1], tractor.v, tractor.accel
                ag.active = tractor.active
        self.t += SIM_DT_S
        for ag in self.agents:
            if not ag.active or ag.route is None:
                continue
            for j in list(ag.committed):
                if ag.s - ag.rear_offset > ag.route.stops[j].conn_s1:
                    self.occupancy.get(ag.route.stops[j].connector, set()).discard(ag.id)
            if ag.s - ag.rear_offset >= ag.route.length - 0.5 and not ag.is_ego:
                ag.active = False
                for j in list(ag.committed):
                    self._release(ag, j)
            elif not ag.external:
                ag.pose = ag.route.pose(ag.s)
        if self.spawner is not None:
            self.spawner(self, rng)

    def run(self, n_steps: int, rng: np.random.Generator, attribute_fn) -> History:
        """Simulate ``n_steps`` steps, recording the state before each (step 0 = initial state)."""
        rows = []
        lights = {lt.token: [] for lt in self.road.lights}
        for _ in range(n_steps):
            rows.append([(ag.pose, ag.v, ag.accel, ag.active, attribute_fn(ag),
                          ag.s + ag.front_offset if ag.route is not None else np.nan) for ag in self.agents])
            for tok in lights:
                lights[tok].append(self._light(tok))
            self.step(rng)
        n_agents = len(self.agents)
        shape = (n_steps, n_agents)
        x, y, yaw, speed, acc, front = (np.full(shape, np.nan) for _ in range(6))
        present = np.zeros(shape, bool)
        attr = np.full(shape, "", dtype=object)
        for t, row in enumerate(rows):
            for a, (pose, v, ac, act, at, fs) in enumerate(row):
                x[t, a], y[t, a], yaw[t, a] = pose
                speed[t, a], acc[t, a], present[t, a], attr[t, a], front[t, a] = v, ac, act, at, fs
        curv = np.zeros(shape)
        for a, ag in enumerate(self.agents):
            if ag.route is not None and ag.kind == "vehicle":
                curv[:, a] = ag.route.curvature[ag.route.index(np.nan_to_num(front[:, a]) - ag.front_offset)]
        return History(x, y, yaw, speed, acc, speed * curv, present, attr,
                       {k: np.array(v, dtype=object) for k, v in lights.items()}, front)


def connector_conflicts(road: RoadMap) -> dict[str, set[str]]:
    """Connector pairs whose swept lanes overlap (same entry lane excluded: one queue)."""
    conns = [lane for lane in road.lanes.values() if lane.is_connector]
    polys = [LineString(c.path.polyline(0.5)[:, :2]).buffer(c.width / 2 - 0.1, cap_style="flat") for c in conns]
    entry = {}
    for lane in road.lanes.values():
        for s in lane.successors:
            entry[s] = lane.token
    out: dict[str, set[str]] = {c.token: set() for c in conns}
    for i, ci in enumerate(conns):
        for j in range(i + 1, len(conns)):
            cj = conns[j]
            if entry[ci.token] != entry[cj.token] and polys[i].intersects(polys[j]):
                out[ci.token].add(cj.token)
                out[cj.token].add(ci.token)
    return out


def lanes_to_route_tokens(road: RoadMap, entry: Lane, turn: str | None, rng: np.random.Generator) -> list[str]:
    """A lane sequence from an entry lane: through its connector with the given turn (random if None)."""
    tokens = [entry.token]
    lane = entry
    while lane.successors:
        options = [road.lanes[s] for s in lane.successors]
        if options[0].is_connector:
            matching = [o for o in options if turn is None or o.turn == turn]
            options = matching or options
        lane = options[int(rng.integers(len(options)))]
        tokens.append(lane.token)
    return tokens
