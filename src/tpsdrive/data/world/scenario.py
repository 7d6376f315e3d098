"""One synthetic scene: a layout, its agents and the expert ego's route, simulated at 10 Hz.

The ego gets a route through the intersection (left / straight / right drawn uniformly),
or along the corridor's curve; other agents are placed on lanes, shoulders, sidewalks and
crosswalks so that every nuScenes detection class occurs near the ego's path. After the
simulation, `validate` checks the rules the expert must obey; a scene that breaks one is
simulated again from the next attempt seed (deterministic; the attempt is recorded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from shapely.geometry import Point

from ...constants import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M, SIM_HZ
from .agents import CLASS_SPECS, attribute_for
from .layout import SHOULDER_WIDTH_M, SIDEWALK_WIDTH_M, LayoutConfig, RoadMap, _offset_points, generate_layout
from .traffic import Agent, History, Route, TrafficSimulator, connector_conflicts, lanes_to_route_tokens
from .validate import validate


@dataclass(frozen=True)
class ScenarioConfig:
    """A scene's duration and population."""

    duration_s: float = 20.0
    vehicles_per_km_lane: float = 22.0
    spawn_rate_per_lane_s: float = 1.0 / 9.0
    pedestrians: tuple[int, int] = (5, 10)
    ego_meets_green_prob: float = 0.7  # else the lights' phase is random (the ego may wait at red)
    night_prob: float = 0.3
    rain_prob: float = 0.3
    max_attempts: int = 12

    def __post_init__(self) -> None:
        if not 5.0 <= self.duration_s <= 60.0:
            raise ValueError(f"{self.duration_s=} outside [5, 60] s")
        for name in ("ego_meets_green_prob", "night_prob", "rain_prob"):
            p = getattr(self, name)
            if not 0.0 <= p <= 1.0:
                raise ValueError(f"{name}={p} is not a probability in [0, 1]")
        if self.max_attempts < 1:
            raise ValueError(f"{self.max_attempts=} must be >= 1")
        if self.pedestrians[0] > self.pedestrians[1] or self.pedestrians[0] < 0:
            raise ValueError(f"{self.pedestrians=} must be (min, max) with 0 <= min <= max")


@dataclass
class Scenario:
    name: str
    road: RoadMap
    agents: list[Agent]
    history: History
    lighting: str
    weather: str
    ego_turn: str
    attempt: int
    seeds: tuple[int, ...]  # the simulation used np.random.default_rng([*seeds, attempt])

    @property
    def n_steps(self) -> int:
        return self.history.x.shape[0]

    def description(self) -> str:
        layout = {"4way": "4-way intersection", "T": "T intersection", "corridor": "curved road with crosswalk"}[self.road.kind]
        return (f"{layout}, {self.road.n_lanes} lane(s) per direction, ego goes {self.ego_turn}; "
                f"{self.lighting}, {self.weather}")


def _size(rng: np.random.Generator, cls: str) -> tuple[float, float, float]:
    spec = CLASS_SPECS[cls]
    return tuple(float(rng.uniform(*r)) for r in (spec.length, spec.width, spec.height))


def _attribute(ag: Agent) -> str:
    return attribute_for(ag.cls, ag.v, ag.parked, ag.has_rider)


class _Builder:
    def __init__(self, road: RoadMap, rng: np.random.Generator) -> None:
        self.road, self.rng = road, rng
        self.agents: list[Agent] = []

    def add(self, **kw) -> Agent:
        ag = Agent(id=len(self.agents), **kw)
        if ag.route is not None:
            ag.pose = ag.route.pose(ag.s)
        self.agents.append(ag)
        return ag

    def clear_of(self, route: Route, s: float, length: float, gap: float) -> bool:
        """No active mover within `gap` of the stretch [s - length/2, s + length/2] of this route position."""
        x, y, _ = route.pose(s)
        for ag in self.agents:
            if ag.kind == "static":
                continue
            ax, ay, _ = ag.box_centre()
            if np.hypot(ax - x, ay - y) < gap + (length + (EGO_LENGTH_M if ag.is_ego else ag.size[0])) / 2:
                return False
        return True

    def vehicle(self, cls: str, route: Route, s: float, speed_frac: float = 0.8) -> Agent | None:
        size = _size(self.rng, cls)
        with_trailer = cls == "truck" and self.rng.random() < 0.6
        trailer_size = _size(self.rng, "trailer") if with_trailer else None
        tow_gap = size[0] / 2 + 0.8 + (trailer_size[0] / 2 if with_trailer else 0.0)
        if with_trailer and s - tow_gap < trailer_size[0] / 2:
            s = tow_gap + trailer_size[0] / 2 + 0.5
        span = size[0] + (tow_gap + trailer_size[0] / 2 if with_trailer else 0.0)
        if s + size[0] / 2 > route.length - 5 or not self.clear_of(route, s - (span - size[0]) / 2, span, 8.0):
            return None
        v_des = float(self.rng.uniform(*CLASS_SPECS[cls].desired_speed))
        ag = self.add(cls=cls, size=size, kind="vehicle", route=route, s=s, v=v_des * speed_frac, v_des=v_des)
        if with_trailer:
            self.add(cls="trailer", size=trailer_size, kind="vehicle", route=route, s=s - tow_gap, v=ag.v, tow=(ag.id, tow_gap))
        return ag

    def static(self, cls: str, x: float, y: float, yaw: float, parked: bool = True, has_rider: bool = False) -> Agent:
        return self.add(cls=cls, size=_size(self.rng, cls), kind="static", pose=(x, y, yaw), parked=parked, has_rider=has_rider)


def build_scenario(name: str, seeds: tuple[int, ...], layout_cfg: LayoutConfig, cfg: ScenarioConfig,
                   turn: str | None = None) -> Scenario:
    """Simulate one scene from `default_rng([*seeds, attempt])`, attempt = 0, 1, ... until `validate` passes."""
    failures = []
    for attempt in range(cfg.max_attempts):
        rng = np.random.default_rng([*seeds, attempt])
        scenario = _simulate_once(name, rng, layout_cfg, cfg, turn, attempt, tuple(seeds))
        problems = validate(scenario)
        if not problems:
            return scenario
        failures.append(problems[0])
    raise RuntimeError(f"scene {name} (seeds {seeds}) failed validation {cfg.max_attempts} times; first problems: {failures[:3]}")


def _simulate_once(name, rng, layout_cfg, cfg, turn, attempt, seeds=()) -> Scenario:
    start = initial_state(name, rng, layout_cfg, cfg, turn)
    history = start.sim.run(int(round(cfg.duration_s * SIM_HZ)), rng, _attribute)
    return Scenario(name, start.road, start.sim.agents, history, start.lighting, start.weather, start.ego_turn, attempt,
                    seeds)


@dataclass
class InitialState:
    """A scene before its first simulation step: the road, the simulator holding every agent (ego = agent 0), the
    conditions. The scene's rng has drawn exactly what the generator draws before `TrafficSimulator.run`."""

    road: RoadMap
    sim: TrafficSimulator
    lighting: str
    weather: str
    ego_turn: str


def initial_state(name: str, rng: np.random.Generator, layout_cfg: LayoutConfig, cfg: ScenarioConfig,
                  turn: str | None) -> InitialState:
    """Lay out one scene and place its agents (what `build_scenario` simulates from)."""
    road = generate_layout(rng, layout_cfg, token_prefix=name)
    b = _Builder(road, rng)
    lighting = "night" if rng.random() < cfg.night_prob else "day"
    weather = "rain" if rng.random() < cfg.rain_prob else "clear"

    # The ego: start beside the construction shoulder, heading into the intersection.
    construction = next((sh for sh in road.shoulders if sh.use == "construction"), None)
    if road.kind == "corridor":
        entries = [lane for lane in road.entry_lanes() if lane.arm == 0]
        turn = None
    else:
        turn = turn or str(rng.choice(["left", "straight", "right"]))
        # Lanes that offer the turn; preferably beside the construction shoulder (its cones are then in view).
        entries = [lane for lane in road.entry_lanes() if any(road.lanes[s].turn == turn for s in lane.successors)]
        near_works = [lane for lane in entries if construction is not None and lane.arm == _arm_of_shoulder(road, construction)]
        entries = near_works or entries or road.entry_lanes()
    entry = entries[int(rng.integers(len(entries)))]
    tokens = lanes_to_route_tokens(road, entry, turn, rng)
    ego_route = Route.from_lanes(road, tokens)
    actual_turn = next((road.lanes[t].turn for t in tokens if road.lanes[t].is_connector), "along the road")
    if road.kind == "corridor":
        s0 = float(rng.uniform(15.0, 45.0))
    else:
        s0 = entry.stop_s - float(rng.uniform(35.0, 80.0))
    v_des = float(rng.uniform(9.0, 12.0))
    ego = b.add(cls="car", size=(EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M), kind="vehicle", route=ego_route, s=max(s0, 2.0),
                v=float(rng.uniform(5.0, 9.0)), v_des=v_des, is_ego=True)
    if road.signal is not None and ego_route.stops and rng.random() < cfg.ego_meets_green_prob:
        # Time the lights so that the ego's green starts shortly before it arrives.
        stop = ego_route.stops[0]
        group = next(lt.group for lt in road.lights if lt.token == stop.light)
        t_arrive = (stop.s - ego.s - ego.front_offset) / (0.5 * (ego.v + v_des))
        sig = road.signal
        green_start = sum(g + sig.yellow_s + sig.all_red_s for g in sig.green_s[:group])
        sig.offset_s = float((green_start - (t_arrive - rng.uniform(0.0, 5.0))) % sig.cycle_s)

    # Forced classes near the ego's path, then background traffic.
    lanes = list(road.lanes.values())
    entries_all = road.entry_lanes()
    for cls in ("bus", "motorcycle", "bicycle", "truck"):
        for _ in range(10):
            lane = entries_all[int(rng.integers(len(entries_all)))]
            route = Route.from_lanes(road, lanes_to_route_tokens(road, lane, None, rng))
            s = float(rng.uniform(5.0, (lane.stop_s or lane.path.length) - 15.0))
            if b.vehicle(cls, route, s, speed_frac=float(rng.uniform(0.3, 0.9))) is not None:
                break
    for lane in lanes:
        if lane.is_connector:
            continue
        usable = (lane.stop_s - 12.0) if lane.stop_s is not None else lane.path.length - 10.0
        n = rng.poisson(cfg.vehicles_per_km_lane * usable / 1000.0)
        for s in np.sort(rng.uniform(2.0, max(usable, 3.0), size=n)):
            route = Route.from_lanes(road, lanes_to_route_tokens(road, lane, None, rng))
            cls = str(rng.choice(["car", "car", "car", "car", "car", "car", "truck", "motorcycle", "bus"]))
            b.vehicle(cls, route, float(s), speed_frac=float(rng.uniform(0.0, 1.0)))

    _place_shoulders(b)
    _place_pedestrians(b, cfg)
    sim = TrafficSimulator(road, b.agents, connector_conflicts(road), spawner=_Spawner(road, cfg))
    return InitialState(road, sim, lighting, weather, actual_turn)


def _arm_of_shoulder(road: RoadMap, shoulder) -> int:
    """The arm whose reference line passes nearest to the shoulder strip."""
    centre = np.array(shoulder.polygon.centroid.coords[0])

    def distance(arm: int) -> float:
        xy = road.arm_refs[arm].sample(np.linspace(0.0, 80.0, 40))[:, :2]
        return float(np.linalg.norm(xy - centre, axis=1).min())

    return min(road.arm_refs, key=distance)


def _place_shoulders(b: _Builder) -> None:
    """Parked cars and a trailer on the parking strip; cones, barriers and a construction vehicle on the other."""
    rng = b.rng
    for sh in b.road.shoulders:
        length = sh.path.length
        if sh.use == "parking":
            s = 3.0
            while s < length - 6.0:
                cls = "trailer" if rng.random() < 0.2 else ("truck" if rng.random() < 0.15 else "car")
                size = _size(rng, cls)
                if s + size[0] > length - 1.0:
                    break
                x, y, yaw = sh.path.sample(np.array([s + size[0] / 2]))[0]
                b.add(cls=cls, size=size, kind="static", pose=(float(x), float(y), float(yaw)), parked=True)
                s += size[0] + float(rng.uniform(1.0, 6.0))
        else:
            for s in np.arange(1.0, length - 1.0, 3.0):  # cones along the middle of the closed strip
                x, y, yaw = sh.path.sample(np.array([s]))[0]
                b.static("traffic_cone", float(x), float(y), float(yaw))
            for s in (length * 0.3, length * 0.3 + 3.0):  # barriers along the strip
                x, y, yaw = sh.path.sample(np.array([s]))[0]
                b.static("barrier", float(x), float(y), float(yaw))
            x, y, yaw = sh.path.sample(np.array([length * 0.65]))[0]
            b.static("construction_vehicle", float(x), float(y), float(yaw))


def _place_pedestrians(b: _Builder, cfg: ScenarioConfig) -> None:
    """Pedestrians walking along sidewalks to a crosswalk, crossing it, and walking on; parked bicycles."""
    rng, road = b.rng, b.road
    n = int(rng.integers(cfg.pedestrians[0], cfg.pedestrians[1] + 1))
    if road.kind == "corridor":  # one crosswalk only: fewer people, spread further
        n = max(1, n // 2)
    half = road.half_width
    for _ in range(n):
        cw = road.crosswalks[int(rng.integers(len(road.crosswalks)))]
        (lx, ly), (rx, ry) = cw.line
        if rng.random() < 0.5:
            (lx, ly), (rx, ry) = (rx, ry), (lx, ly)
        across = np.array([rx - lx, ry - ly]) / np.hypot(rx - lx, ry - ly)
        along = np.array([across[1], -across[0]])  # parallel to the road
        if cw.arm is not None:  # sidewalks run away from the box: pick the outward direction
            centre = np.array(road.intersection.centroid.coords[0])
            if np.dot(along, np.array([lx, ly]) - centre) < 0:
                along = -along
        start_d = float(rng.uniform(3.0, 25.0 if cw.arm is not None else 50.0))
        end_d = float(rng.uniform(10.0, 40.0))
        crosses = rng.random() < 0.75
        p0 = np.array([lx, ly]) + start_d * along
        pts = [p0, np.array([lx, ly])]
        if crosses:
            pts += [np.array([rx, ry]), np.array([rx, ry]) + end_d * along]
        else:
            pts += [np.array([lx, ly]) + end_d * along * 0.3]
        route = Route.from_polyline(np.array(pts))
        walking = rng.random() < 0.9
        ag = b.add(cls="pedestrian", size=_size(rng, "pedestrian"), kind="pedestrian", route=route, s=0.0,
                   v=0.0, v_des=float(rng.uniform(*CLASS_SPECS["pedestrian"].desired_speed)) if walking else 0.0)
        if crosses:
            line_pts = route.xy
            inside = np.array([cw.polygon.buffer(0.01).contains(Point(p)) for p in line_pts[:: 4]])
            if inside.any():
                idx = np.flatnonzero(inside) * 4
                # The road part: where the walk leaves the kerb-side sidewalk.
                s_in = float(route.s[idx[0]])
                s_out = float(route.s[min(idx[-1] + 4, len(route.s) - 1)])
                ag.crossing[cw.token] = (s_in, s_out)
    for _ in range(int(rng.integers(1, 4))):  # parked bicycles on a sidewalk
        ref = road.arm_refs[list(road.arm_refs)[int(rng.integers(len(road.arm_refs)))]]
        s = float(rng.uniform(8.0, 40.0))
        side = rng.choice([-1.0, 1.0])
        p = _offset_points(ref, np.array([s]), side * (half + SHOULDER_WIDTH_M + SIDEWALK_WIDTH_M - 0.6))[0]
        yaw = float(ref.sample(np.array([s]))[0, 2])
        b.static("bicycle", float(p[0]), float(p[1]), yaw, parked=True, has_rider=False)


class _Spawner:
    """New vehicles entering at route starts (Poisson arrivals, only into a free lane start)."""

    def __init__(self, road: RoadMap, cfg: ScenarioConfig) -> None:
        self.road, self.cfg = road, cfg

    def __call__(self, sim: TrafficSimulator, rng: np.random.Generator) -> None:
        for lane in self.road.entry_lanes():
            if rng.random() >= self.cfg.spawn_rate_per_lane_s / SIM_HZ:
                continue
            route = Route.from_lanes(self.road, lanes_to_route_tokens(self.road, lane, None, rng))
            b = _Builder(self.road, rng)
            b.agents = sim.agents
            cls = str(rng.choice(["car", "car", "car", "car", "truck", "motorcycle"]))
            b.vehicle(cls, route, 6.0, speed_frac=0.8)
