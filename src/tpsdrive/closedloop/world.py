"""The world a closed-loop ego drives in: the generator's traffic reacting to it, or the log replayed around it.

    start = scenario.build()                         # closedloop/scenarios.py: the logged scene + its t = 0 state
    world = ReactiveWorld(start) | LogReplayWorld(start)
    world.set_ego(state)                             # the ego's 10 Hz state, driven from outside
    world.step()                                     # everyone else advances 0.1 s
    world.boxes()                                    # every other object now: AgentBoxes (global frame)

Frames: global (the generator's map frame), metres, radians; the ego's reference point is its rear
axle (its `Pose`), its box centre EGO_ORIGIN_TO_BOX_CENTRE_M ahead, as in the generator.

Reactive (`ReactiveWorld`): the generator's own `TrafficSimulator` runs on from the scene's initial
state with the same rng, its ego agent marked `external`: the simulator neither accelerates nor moves
it, but every other driver sees its box (IDM corridors, yielding, connector occupancy, pedestrians'
gap acceptance) exactly as it sees any vehicle. The ego's route arc length `s` (its projection on its
route) is kept current, and it occupies an intersection connector from the moment its front crosses
the stop line, so that crossing traffic waits for it as for any committed vehicle.

Log replay (`LogReplayWorld`): every other object follows the logged 10 Hz states of the generated
scene whatever the ego does (nuPlan's non-reactive agents).

Both give the expert's plan (`expert_plan`): the driver model's own next 4 s from the ego's current
state (reactive: the simulator copied, the ego handed back to the driver model at its projection on
the route, 40 steps run without new arrivals) or the logged ego's next 4 s (log replay).
"""

from __future__ import annotations

import abc
import copy
from dataclasses import dataclass

import numpy as np
import shapely

from ..constants import EGO_ORIGIN_TO_BOX_CENTRE_M, SIM_HZ
from ..data.world.scenario import Scenario
from ..data.world.traffic import Agent, TrafficSimulator
from ..frames import Pose, wrap_angle

__all__ = ["AgentBoxes", "EgoState", "LogReplayWorld", "ReactiveWorld", "World", "plan_from_global"]

PLAN_STEPS = 8  # poses of a plan, 0.5 s apart (the planners' output)
ROLLOUT_RADIUS_M = 120.0  # the expert's rollout simulates objects this close (30 m/s closing speed x 4 s)
STEPS_PER_PLAN_POSE = 5  # 10 Hz steps per 0.5 s


@dataclass
class EgoState:
    """The ego at one 10 Hz step: rear-axle pose (global), speed, acceleration, yaw rate (m/s, m/s², rad/s)."""

    x: float
    y: float
    yaw: float
    v: float
    accel: float = 0.0
    yaw_rate: float = 0.0

    @property
    def pose(self) -> Pose:
        return Pose.from_xy_yaw(self.x, self.y, self.yaw)


@dataclass
class AgentBoxes:
    """Every other object present at one step (global frame): ids (A,), centres (A, 2), yaw (A,), length / width
    (A,), speed (A,), kind (A,) 'vehicle' | 'pedestrian' | 'static', cls (A,) detection class, height (A,)."""

    ids: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed: np.ndarray
    kind: np.ndarray
    cls: np.ndarray
    height: np.ndarray


def plan_from_global(ego: EgoState, poses: np.ndarray) -> np.ndarray:
    """(8, 3) global (x, y, yaw) -> (8, 3) in the ego frame of `ego` (x forward, y left)."""
    inv = ego.pose.inverse()
    xy = inv.apply(np.asarray(poses, np.float64)[:, :2])
    return np.concatenate([xy, wrap_angle(poses[:, 2:3] - ego.yaw)], axis=1)


class World(abc.ABC):
    """What the loop needs of a world (module docstring)."""

    scenario: Scenario  # the logged scene (road, routes, the expert's log)
    record = None  # the loop's closedloop.pdm.StateRecord of the steps so far (set by run_closed_loop)
    lights: list[dict[str, str]] = []  # the lights' states at each step so far (set by run_closed_loop)

    @property
    def ego_agent(self) -> Agent:
        return self.scenario.agents[0]

    @abc.abstractmethod
    def set_ego(self, state: EgoState) -> None:
        """The ego's state now (the world reacts to it from the next step)."""

    @abc.abstractmethod
    def step(self) -> None:
        """Advance everyone but the ego 0.1 s."""

    @abc.abstractmethod
    def boxes(self) -> AgentBoxes:
        """Every other object present now."""

    @abc.abstractmethod
    def light_state(self, token: str) -> str:
        """A light's state now."""

    @abc.abstractmethod
    def expert_plan(self, ego: EgoState) -> np.ndarray:
        """(8, 3) the expert's next 4 s from `ego`, in its frame."""

    def route_s(self, ego: EgoState) -> float:
        """Arc length of the ego's rear axle projected on its route (m)."""
        return float(self._route_line.project(shapely.Point(ego.x, ego.y)))

    def _init_route(self) -> None:
        self._route_line = shapely.LineString(self.ego_agent.route.xy)


def _boxes_of(agents: list[Agent], skip_ego: bool = True) -> AgentBoxes:
    rows = [ag for ag in agents if ag.active and not (skip_ego and ag.is_ego)]
    if not rows:
        z = np.zeros(0)
        return AgentBoxes(z.astype(int), np.zeros((0, 2)), z, z, z, z, z.astype(object), z.astype(object), z)
    centres = np.array([ag.box_centre() for ag in rows])
    return AgentBoxes(np.array([ag.id for ag in rows]), centres[:, :2], centres[:, 2],
                      np.array([ag.size[0] for ag in rows]), np.array([ag.size[1] for ag in rows]),
                      np.array([ag.v if ag.kind != "static" else 0.0 for ag in rows]),
                      np.array([ag.kind for ag in rows], dtype=object), np.array([ag.cls for ag in rows], dtype=object),
                      np.array([ag.size[2] for ag in rows]))


class ReactiveWorld(World):
    """The generator's traffic simulator driving everyone but the ego (module docstring)."""

    def __init__(self, scenario: Scenario, sim: TrafficSimulator, rng: np.random.Generator) -> None:
        self.scenario, self.sim, self.rng = scenario, sim, rng
        self.ego = sim.agents[0]
        if not self.ego.is_ego:
            raise ValueError("ReactiveWorld: the simulator's agent 0 is not the ego")
        self.ego.external = True
        self._init_route()

    @property
    def ego_agent(self) -> Agent:
        return self.ego

    def set_ego(self, state: EgoState) -> None:
        ego = self.ego
        ego.pose, ego.v, ego.accel = (state.x, state.y, state.yaw), max(state.v, 0.0), state.accel
        ego.s = self.route_s(state)
        front = ego.s + ego.front_offset
        for j, st in enumerate(ego.route.stops):  # in the intersection: it holds the connector like a committed driver
            if j not in ego.committed and st.s - 0.5 <= front and ego.s - ego.rear_offset <= st.conn_s1:
                self.sim._commit(ego, j)

    def step(self) -> None:
        self.sim.step(self.rng)

    def boxes(self) -> AgentBoxes:
        return _boxes_of(self.sim.agents)

    def light_state(self, token: str) -> str:
        return self.sim._light(token)

    @property
    def t(self) -> float:
        return self.sim.t

    def expert_plan(self, ego: EgoState) -> np.ndarray:
        """The driver model's next 4 s from the ego's state (a copy of the simulator, no new arrivals)."""
        sim = copy.copy(self.sim)
        sim.agents = [copy.copy(ag) for ag in self.sim.agents]  # routes are shared: the simulator never edits them
        for ag in sim.agents:
            ag.committed = set(ag.committed)
        sim.occupancy = {k: set(v) for k, v in self.sim.occupancy.items()}
        sim.spawner = None
        me = sim.agents[0]
        for ag in sim.agents[1:]:  # what cannot reach the ego within the 4 s does not need simulating
            x, y, _ = ag.box_centre()
            if np.hypot(x - ego.x, y - ego.y) > ROLLOUT_RADIUS_M:
                ag.active = False
        me.external = False
        me.s = self.route_s(ego)
        me.v = max(ego.v, 0.0)
        me.pose = me.route.pose(me.s)
        poses = []
        for k in range(PLAN_STEPS * STEPS_PER_PLAN_POSE):
            sim.step(self.rng_for_rollout)
            if (k + 1) % STEPS_PER_PLAN_POSE == 0:
                poses.append(me.pose)
        return plan_from_global(ego, np.array(poses))

    @property
    def rng_for_rollout(self) -> np.random.Generator:
        # the rollout draws nothing (no spawner); a fixed generator keeps the world's own stream untouched
        return np.random.default_rng(0)


class LogReplayWorld(World):
    """Every other object on its logged states (module docstring)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.k = 0
        h = scenario.history
        self._init_route()
        agents = scenario.agents
        self._length = np.array([ag.size[0] for ag in agents])
        self._width = np.array([ag.size[1] for ag in agents])
        self._height = np.array([ag.size[2] for ag in agents])
        self._kind = np.array([ag.kind for ag in agents], dtype=object)
        self._cls = np.array([ag.cls for ag in agents], dtype=object)
        self._n = h.x.shape[0]

    def set_ego(self, state: EgoState) -> None:
        pass  # nobody reacts to it

    def step(self) -> None:
        self.k += 1

    @property
    def t(self) -> float:
        return self.k / SIM_HZ

    def light_state(self, token: str) -> str:
        return str(self.scenario.road.light_state(token, self.t))

    def boxes(self) -> AgentBoxes:
        h = self.scenario.history
        k = min(self.k, self._n - 1)
        keep = h.present[k].copy()
        keep[0] = False
        idx = np.flatnonzero(keep)
        return AgentBoxes(idx, np.stack([h.x[k, idx], h.y[k, idx]], 1), h.yaw[k, idx], self._length[idx],
                          self._width[idx], np.nan_to_num(h.speed[k, idx]), self._kind[idx], self._cls[idx],
                          self._height[idx])

    def logged_ego(self, k: int) -> EgoState:
        """The expert's logged state at step k (its last one beyond the log, rolled on at its last speed)."""
        h = self.scenario.history
        last = self._n - 1
        j = min(k, last)
        x, y, yaw, v = h.x[j, 0], h.y[j, 0], h.yaw[j, 0], h.speed[j, 0]
        if k > last:
            d = v * (k - last) / SIM_HZ
            x, y = x + d * np.cos(yaw), y + d * np.sin(yaw)
        return EgoState(float(x), float(y), float(yaw), float(v), float(np.nan_to_num(h.accel[j, 0])),
                        float(np.nan_to_num(h.yaw_rate[j, 0])))

    def expert_plan(self, ego: EgoState) -> np.ndarray:
        poses = [self.logged_ego(self.k + STEPS_PER_PLAN_POSE * (i + 1)) for i in range(PLAN_STEPS)]
        return plan_from_global(ego, np.array([(p.x, p.y, p.yaw) for p in poses]))


def ego_box_centre(state: EgoState) -> tuple[float, float]:
    return (state.x + EGO_ORIGIN_TO_BOX_CENTRE_M * np.cos(state.yaw),
            state.y + EGO_ORIGIN_TO_BOX_CENTRE_M * np.sin(state.yaw))
