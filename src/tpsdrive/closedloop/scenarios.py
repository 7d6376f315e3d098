"""Closed-loop scenarios: scenes of the built-in world's generator, rebuilt at their first step.

    spec = ScenarioSpec("cl-0001", seeds=(1000, 0), turn="left")
    start = spec.build()                 # Start: the logged scene (expert's log, road, routes) + its t = 0 state
    specs = standard_scenarios(n=12)     # the "standard" set: held-out world seeds 1000.., all three turns
    specs = named_scenarios()            # the hard cases, each a generated scene with one thing changed

A scene is what `tpsdrive generate` simulates (data/world/scenario.py `build_scenario`: the layout,
agents and expert are drawn from default_rng([*seeds, attempt]), attempt = the first that passes
the generator's rule checks). `build` simulates it once (the expert's log: the open-loop reference,
the log-replay mode's traffic and the route-completion yardstick) and then lays the same attempt out
again from the same rng, so the closed loop starts from exactly the logged scene's t = 0 state with
the rng where the logged run had it.

The standard set uses world seeds from 1000 up (`STANDARD_SEED`): the generated datasets the models
are trained on use seeds 0-2 with scene indices < 100, so (seed, index) pairs never coincide with
training scenes; turns cycle left / straight / right as in the generator, so intersections,
T-junctions and corridors, day / night and rain all occur.

Named hard cases (`CASES`, `named_scenarios`): a generated scene's t = 0 state with one thing changed,
built from the world's own parts (its lights, its static objects, its pedestrians); the expert's log is
then simulated from the changed state and must pass the generator's rule checks (else `build` raises):

- `red_light`: the ego's light has just turned red when the scene starts, so it is red on arrival.
- `yellow_light`: the ego's light turns yellow 2 s before the ego (at its speed then) reaches the line.
- `stopped_vehicle`: a car stands still in the ego's lane 45 m ahead (before any stop line).
- `jaywalker`: a pedestrian steps out from behind a car parked at the kerb 40 m ahead and walks
  across the ego's lane away from any crosswalk (no gap acceptance: it does not wait for the ego).
- `unprotected_left`: the ego turns left on a green that starts 1 s before it arrives, while three
  cars per oncoming lane go straight through the junction at 11 m/s, timed to reach their stop line
  0.5 s before and 2 / 4.5 s after the ego reaches its own (no protected arrow: the ego must wait for them;
  the world's drivers give way to straight traffic due within 5 s; the oncoming lanes carry only these
  cars at the start, and nobody crosses the routes on foot).
  The expert's log must show it
  (`CASE_CHECKS`): it turns within the scene, after an oncoming car has gone through.
- `cut_in`: a car in the lane beside the ego, 6 m ahead of its front bumper and 1 m/s faster,
  changes into the ego's lane over 20 m and keeps that speed, below the ego's desired speed (the
  world's drivers never change lanes, so its route is a smooth blend from its lane's centre line into
  the ego's route, which it then follows through the ego's stop lines and lights).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from ..data.world.layout import LayoutConfig
from ..constants import SIM_HZ
from ..data.world.agents import CLASS_SPECS
from ..data.world.scenario import Scenario, ScenarioConfig, _attribute, build_scenario, initial_state
from ..data.world.traffic import Agent, Route, Stop, TrafficSimulator, connector_conflicts
from ..data.world.validate import validate

__all__ = ["CASES", "STANDARD_SEED", "ScenarioSpec", "Start", "named_scenarios", "standard_scenarios"]

STANDARD_SEED = 1000
NAMED_SEED = 2000
TURNS = ("left", "straight", "right")


@dataclass
class Start:
    """A scene to drive: the logged run (`scenario`) and a simulator at its t = 0 with the rng it ran on."""

    spec: ScenarioSpec
    scenario: Scenario
    sim: TrafficSimulator
    rng: np.random.Generator


@dataclass(frozen=True)
class ScenarioSpec:
    """One scene of the generator (module docstring). seeds: its rng seeds; turn: the ego's turn at a junction."""

    name: str
    seeds: tuple[int, ...]
    turn: str | None = None
    layout: LayoutConfig = field(default_factory=LayoutConfig)
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    case: str | None = None  # a key of CASES: the change made to the t = 0 state

    def __post_init__(self) -> None:
        if self.turn is not None and self.turn not in TURNS:
            raise ValueError(f"ScenarioSpec {self.name!r}: turn={self.turn!r}, expected one of {TURNS} or None")
        if self.case is not None and self.case not in CASES:
            raise ValueError(f"ScenarioSpec {self.name!r}: case={self.case!r}, expected one of {sorted(CASES)}")

    def _fresh(self, attempt: int):
        rng = np.random.default_rng([*self.seeds, attempt])
        start = initial_state(self.name, rng, self.layout, self.scenario, self.turn)
        if self.case is not None:
            CASES[self.case](start)
        return start, rng

    def build(self) -> Start:
        """A fresh t = 0 state (its own simulator and rng) beside the logged run (simulated once per spec and
        process, then shared read-only)."""
        logged = _logged(self)
        start, rng = self._fresh(logged.attempt)
        return Start(self, logged, start.sim, rng)


@functools.lru_cache(maxsize=64)
def _logged(spec: ScenarioSpec) -> Scenario:
    logged = build_scenario(spec.name, spec.seeds, spec.layout, spec.scenario, turn=spec.turn)
    if spec.case is not None:  # the expert's log of the changed scene, which must still obey the rules
        start, rng = spec._fresh(logged.attempt)
        history = start.sim.run(int(round(spec.scenario.duration_s * SIM_HZ)), rng, _attribute)
        logged = Scenario(spec.name, start.road, start.sim.agents, history, start.lighting, start.weather,
                          start.ego_turn, logged.attempt, tuple(spec.seeds))
        problems = validate(logged) + [p for p in [CASE_CHECKS.get(spec.case, _no_check)(logged)] if p]
        if problems:
            raise ValueError(f"closed-loop case {spec.case!r} on seeds {spec.seeds}: the expert's log breaks a "
                             f"rule: {problems[0]}")
    return logged


def _no_check(logged: Scenario) -> str | None:
    return None


def standard_scenarios(n: int = 12, seed: int = STANDARD_SEED, duration_s: float | None = None) -> list[ScenarioSpec]:
    """n scenes (seed, 0..n-1), turns cycling left / straight / right; duration_s overrides the scene length."""
    if n < 1:
        raise ValueError(f"standard_scenarios: n={n}, expected >= 1")
    cfg = ScenarioConfig() if duration_s is None else ScenarioConfig(duration_s=duration_s)
    return [ScenarioSpec(f"cl-{seed}-{i:03d}", (seed, i), TURNS[i % 3], scenario=cfg) for i in range(n)]


# -- named hard cases -------------------------------------------------------------------------------

def _ego_and_stop(start):
    ego = start.sim.agents[0]
    stops = ego.route.stops
    return ego, (stops[0] if stops else None)


def _arrival_s(ego, stop) -> float:
    """Seconds until the ego's front reaches the stop line at the mean of its speed and desired speed."""
    return (stop.s - ego.s - ego.front_offset) / max(0.5 * (ego.v + ego.v_des), 1.0)


def _group_start(sig, group: int) -> float:
    return sum(g + sig.yellow_s + sig.all_red_s for g in sig.green_s[:group])


def _light_group(start, stop) -> int:
    return next(lt.group for lt in start.road.lights if lt.token == stop.light)


def _case_red_light(start) -> None:
    ego, stop = _ego_and_stop(start)
    sig, group = start.road.signal, _light_group(start, stop)
    sig.offset_s = float(_group_start(sig, group) + sig.green_s[group] + sig.yellow_s)  # red from t = 0


def _case_yellow_light(start) -> None:
    ego, stop = _ego_and_stop(start)
    sig, group = start.road.signal, _light_group(start, stop)
    t_yellow = _arrival_s(ego, stop) - 2.0
    sig.offset_s = float((_group_start(sig, group) + sig.green_s[group] - t_yellow) % sig.cycle_s)


def _add(start, **kw) -> Agent:
    agents = start.sim.agents
    ag = Agent(id=len(agents), **kw)
    if ag.route is not None:
        ag.pose = ag.route.pose(ag.s)
    agents.append(ag)
    return ag


def _clear(start, xy: np.ndarray, radius: float) -> None:
    """Take every mover but the ego within `radius` of xy off the scene (so nothing starts inside the change)."""
    for ag in start.sim.agents[1:]:
        x, y, _ = ag.box_centre()
        if ag.kind != "static" and np.hypot(x - xy[0], y - xy[1]) < radius:
            ag.active = False


def _ahead(ego, distance: float, stop) -> float:
    s = ego.s + distance
    return min(s, stop.s - 8.0) if stop is not None else s


def _case_stopped_vehicle(start) -> None:
    ego, stop = _ego_and_stop(start)
    x, y, yaw = ego.route.pose(_ahead(ego, 45.0, stop))
    _clear(start, np.array([x, y]), 12.0)
    _add(start, cls="car", size=(4.6, 1.9, 1.6), kind="static", pose=(x, y, yaw), parked=False)


def _case_jaywalker(start) -> None:
    ego, stop = _ego_and_stop(start)
    s = _ahead(ego, 40.0, stop)
    x, y, yaw = ego.route.pose(s)
    right = np.array([np.sin(yaw), -np.cos(yaw)])  # the ego's right, across the road
    kerb = np.array([x, y]) + 5.5 * right
    _clear(start, np.array([x, y]), 12.0)
    # the occluder: a car parked at the kerb just before where the pedestrian steps out
    back = kerb - 5.0 * np.array([np.cos(yaw), np.sin(yaw)])
    _add(start, cls="car", size=(4.5, 1.9, 1.5), kind="static", pose=(float(back[0]), float(back[1]), float(yaw)),
         parked=True)
    walk = Route.from_polyline(np.array([kerb + 1.5 * right, kerb, np.array([x, y]) - 9.0 * right]))
    spec = CLASS_SPECS["pedestrian"]
    _add(start, cls="pedestrian", size=(0.7, 0.7, 1.75), kind="pedestrian", route=walk, s=0.0, v=0.0,
         v_des=float(np.mean(spec.desired_speed)))


def _lane_walk(road, token: str) -> list[str]:
    """A lane and its first successors to the road's end (deterministic: no rng is drawn)."""
    tokens = [token]
    while road.lanes[tokens[-1]].successors:
        tokens.append(road.lanes[tokens[-1]].successors[0])
    return tokens


def _case_unprotected_left(start) -> None:
    ego, stop = _ego_and_stop(start)
    road, sim = start.road, start.sim
    if stop is None or stop.turn != "left":
        raise ValueError("unprotected_left needs a signalised left turn")
    sig, group = road.signal, _light_group(start, stop)
    t_arrive = _arrival_s(ego, stop)
    sig.offset_s = float((_group_start(sig, group) - (t_arrive - 1.0)) % sig.cycle_s)  # green from 1 s before
    conflicting = sim.conflicts.get(stop.connector, set())
    own_arm = road.lanes[ego.route.lanes[0]].arm
    routes, oncoming = [], set()
    for lane in road.entry_lanes():
        light = road.light_of_arm(lane.arm)
        if lane.arm == own_arm or light is None or light.group != group:
            continue
        for conn in lane.successors:
            if road.lanes[conn].turn == "straight" and conn in conflicting:
                routes.append(Route.from_lanes(road, [lane.token, *_lane_walk(road, conn)]))
                oncoming.add(lane.token)
    if not routes:
        raise ValueError("unprotected_left needs oncoming straight traffic on the ego's green")
    speed, length = 11.0, 4.5
    cars = []
    for route in routes:
        for offset_s in (-0.5, 2.0, 4.5):  # front bumper at the stop line then
            s = route.stops[0].s - speed * (t_arrive + offset_s) - length / 2
            if s > length:
                cars.append((route, s))
    if not cars:
        raise ValueError("unprotected_left: the oncoming arms are too short for the timing")
    for ag in sim.agents[1:]:  # the oncoming lanes' own traffic makes way for the timed cars
        if ag.kind == "vehicle" and ag.route is not None and ag.route.lanes[:1] and ag.route.lanes[0] in oncoming:
            ag.active = False
    # pedestrians who would cross these routes: the world's drivers also stop for one waiting at the kerb,
    # which can hold the oncoming cars at a green and the ego behind them; the case is about the gap alone
    crosswalks = {cw for route in [ego.route] + routes for cw in route.crosswalks}
    for ag in sim.agents:
        if ag.kind == "pedestrian" and crosswalks & set(ag.crossing):
            ag.active = False
    for route, s in cars:
        _add(start, cls="car", size=(length, 1.9, 1.5), kind="vehicle", route=route, s=float(s), v=speed, v_des=speed)


def _crossing_step(history, agent: int, s: float) -> int | None:
    """The first step at which the agent's front bumper is past route arc length s (None: never)."""
    past = np.flatnonzero(np.nan_to_num(history.front_s[:, agent], nan=-np.inf) >= s)
    return int(past[0]) if len(past) else None


def _check_unprotected_left(logged: Scenario) -> str | None:
    """The case is what it says only if the expert turns within the log and gives way first: some oncoming
    vehicle goes straight through a connector that crosses the ego's turn before the ego passes its line (the
    world's pedestrians can hold a green approach; such a scene is skipped)."""
    ego_stop = logged.agents[0].route.stops[0]
    k_ego = _crossing_step(logged.history, 0, ego_stop.s)
    if k_ego is None:
        return "the ego never reaches its left turn"
    conflicting = connector_conflicts(logged.road).get(ego_stop.connector, set())
    for ag in logged.agents[1:]:
        for st in (ag.route.stops if ag.kind == "vehicle" and ag.route is not None else []):
            k = _crossing_step(logged.history, ag.id, st.s)
            if st.turn == "straight" and st.connector in conflicting and k is not None and k < k_ego:
                return None
    return "the ego turns before any oncoming vehicle has passed"


def _case_cut_in(start) -> None:
    ego, stop = _ego_and_stop(start)
    road = start.road
    own = road.lanes[ego.route.lanes[0]]
    beside = [lane for lane in road.entry_lanes() if lane.arm == own.arm and abs(lane.index - own.index) == 1]
    if not beside:
        raise ValueError("cut_in needs a second lane in the ego's direction")
    length, run_in, merge = 4.5, 4.0, 20.0
    s0 = ego.s + ego.front_offset + 6.0 + length / 2  # on the ego's route, the cut-in car's centre at t = 0
    s_join = s0 + run_in + merge
    if stop is not None and stop.s < s_join + 15.0 or s_join + 30.0 > ego.route.length:
        raise ValueError("cut_in: no room before the ego's stop line")
    lane_xy = beside[0].path.polyline(0.25)[:, :2]
    u = np.arange(0.0, run_in + merge, 0.25)
    own_xy = np.array([ego.route.pose(s0 + x)[:2] for x in u])
    nearest = np.linalg.norm(own_xy[:, None, :] - lane_xy[None, :, :], axis=2).argmin(axis=1)
    w = np.clip((u - run_in) / merge, 0.0, 1.0)
    w = w * w * (3.0 - 2.0 * w)  # smoothstep: the lateral offset's rate is zero at both ends
    blend = (1.0 - w)[:, None] * lane_xy[nearest] + w[:, None] * own_xy
    after = ego.route.index(s_join)
    xy = np.concatenate([blend, ego.route.xy[after:]])
    l_join = float(np.linalg.norm(np.diff(xy[:len(blend) + 1], axis=0), axis=1).sum())

    def arc(s_ego: float) -> float:  # ego-route arc length (past the join) -> this route's
        return l_join + s_ego - float(ego.route.s[after])

    stops = [Stop(arc(st.s), st.connector, arc(st.conn_s0), arc(st.conn_s1), st.light, st.turn)
             for st in ego.route.stops]
    route = Route.from_points(xy, stops, list(ego.route.lanes))
    route.attach_crosswalks(road)
    _clear(start, np.array(route.pose(0.0)[:2]), 15.0)
    _clear(start, np.array(route.pose(run_in + merge)[:2]), 20.0)
    # at a constant speed (v_des = v: the IDM would brake hard toward a v_des far below v, before the merge)
    _add(start, cls="car", size=(length, 1.9, 1.5), kind="vehicle", route=route, s=0.0, v=ego.v + 1.0, v_des=ego.v + 1.0)


CASES = {"red_light": _case_red_light, "yellow_light": _case_yellow_light, "stopped_vehicle": _case_stopped_vehicle,
         "jaywalker": _case_jaywalker, "unprotected_left": _case_unprotected_left, "cut_in": _case_cut_in}
_NEEDS_LIGHT = {"red_light", "yellow_light", "unprotected_left"}
_NEEDS_TURN = {"unprotected_left": "left"}
CASE_CHECKS = {"unprotected_left": _check_unprotected_left}  # what the expert's log must show besides the rules


def named_scenarios(seed: int = NAMED_SEED, tries: int = 40, cases: list[str] | None = None) -> list[ScenarioSpec]:
    """One scene per case (all of CASES, or `cases`): the first scene index (seed, i) whose layout suits it (a
    signalised junction for the light cases, a left turn, two lanes) and whose changed log passes the rules and
    the case's check. Each case searches from its own start (5 x its place in CASES), so asking for a subset
    finds the same scenes."""
    unknown = sorted(set(cases or []) - set(CASES))
    if unknown:
        raise ValueError(f"named_scenarios: unknown case(s) {unknown}, expected some of {list(CASES)}")
    specs = []
    for j, case in enumerate(CASES):
        if cases is not None and case not in cases:
            continue
        for i in range(5 * j, 5 * j + tries):  # each case starts its search elsewhere: different layouts
            turn = TURNS[i % 3]
            spec = ScenarioSpec(f"cl-{case}", (seed, i), turn, case=case)
            base = initial_state(spec.name, np.random.default_rng([seed, i, 0]), spec.layout, spec.scenario, turn)
            ego = base.sim.agents[0]
            if case in _NEEDS_LIGHT and (base.road.signal is None or not ego.route.stops):
                continue
            if _NEEDS_TURN.get(case, turn) != turn or (case == "cut_in" and base.road.n_lanes < 2):
                continue
            try:
                spec.build()
            except ValueError:
                continue
            specs.append(spec)
            break
        else:
            raise RuntimeError(f"named_scenarios: no scene of seed {seed} among {tries} suits case {case!r}")
    return specs
