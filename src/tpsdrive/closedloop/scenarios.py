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

Not built yet: an unprotected left turn across timed oncoming traffic and a cut-in (the world's
drivers follow their lanes and never change lanes, so a cut-in needs a merging route).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np

from ..data.world.layout import LayoutConfig
from ..constants import SIM_HZ
from ..data.world.agents import CLASS_SPECS
from ..data.world.scenario import Scenario, ScenarioConfig, _attribute, build_scenario, initial_state
from ..data.world.traffic import Agent, Route, TrafficSimulator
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
        problems = validate(logged)
        if problems:
            raise ValueError(f"closed-loop case {spec.case!r} on seeds {spec.seeds}: the expert's log breaks a "
                             f"rule: {problems[0]}")
    return logged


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


CASES = {"red_light": _case_red_light, "yellow_light": _case_yellow_light, "stopped_vehicle": _case_stopped_vehicle,
         "jaywalker": _case_jaywalker}
_NEEDS_LIGHT = {"red_light", "yellow_light"}


def named_scenarios(seed: int = NAMED_SEED, tries: int = 40) -> list[ScenarioSpec]:
    """One scene per case: the first scene index (seed, i) whose layout suits it (a signalised junction for the
    light cases) and whose changed log passes the rules."""
    specs = []
    for j, case in enumerate(CASES):
        for i in range(5 * j, 5 * j + tries):  # each case starts its search elsewhere: different layouts
            turn = TURNS[i % 3]
            spec = ScenarioSpec(f"cl-{case}", (seed, i), turn, case=case)
            base = initial_state(spec.name, np.random.default_rng([seed, i, 0]), spec.layout, spec.scenario, turn)
            ego = base.sim.agents[0]
            if case in _NEEDS_LIGHT and (base.road.signal is None or not ego.route.stops):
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
