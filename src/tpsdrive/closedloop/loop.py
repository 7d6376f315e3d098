"""The closed loop: every 0.5 s the planner plans from the simulator's current state, the ego drives the plan.

    start = ScenarioSpec(...).build()
    rollout = run_closed_loop(start, planner, mode="reactive")     # or "log_replay"
    rollout.metrics.driving_score, rollout.ego (T, 6), rollout.plans

Timing (10 Hz world steps, k = 0 .. T-1, T = the scene's logged length, t = k / 10 s):

    k % 5 == 0:  obs_k -> planner.plan(obs_k) -> (8, 3) poses (x, y, heading) at 0.5 .. 4 s, ego frame at t
                 -> the project's kinematic tracker (eval/pdm/tracker.py: the plan interpolated to 0.1 s,
                    driven by the LQR-controlled bicycle from the ego's current speed, acceleration and
                    yaw rate) -> the ego's states at t + 0.1 .. t + 0.5 s
    every k:     the referee scores the state at k (metrics.py); the world advances 0.1 s (the ego's
                 box at k is what everyone else reacts to); the ego takes its next tracked state.

What a planner observes (`Observation`): the ego's kinematics at t as the dataset gives them
(velocity and acceleration in the ego frame, yaw rate: the CAN bus), the navigation command, and
the ego pose (for planners that work in the global frame). The command comes from the ego's route,
as a route planner's instruction would: the lateral offset, in the current ego frame, of the route
point the ego would reach in 3 s at its current speed (the dataset's rule, data/nuscenes.py
`navigation_command`, applied to the route instead of the logged future). Privileged planners
(`requires_world = True`: the expert) also get the world.

Planners of the open-loop evaluation plug in through `AgentPlanner`: an `eval.agent.Agent` gets a
`Sample` built from the observation (kinematics, command, ego pose), without a BEV or images, so an
agent that reads either is refused with that reason. TPS-Drive reads the BEV and goes through
closedloop/sensing.py `TPSDrivePlanner`, which renders it from the simulator's state; the cameras are
not rendered in the loop.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass, field

import numpy as np

from ..constants import CAMERA_CHANNELS, COMMAND_LATERAL_THRESHOLD_M, COMMANDS, SIM_DT_S, SIM_HZ
from ..eval.pdm.scene import PDMEgo
from ..eval.pdm.tracker import StateIndex, TrackerConfig, simulate_plans
from ..frames import Pose, wrap_angle
from ..types import CameraImage, EgoKinematics, Sample
from .metrics import Referee, RolloutMetrics
from .record import StateRecord
from .scenarios import Start
from .world import STEPS_PER_PLAN_POSE, EgoState, LogReplayWorld, ReactiveWorld, World

__all__ = ["MODES", "AgentPlanner", "ClosedLoopPlanner", "Observation", "Rollout", "run_closed_loop"]

MODES = ("reactive", "log_replay")
COMMAND_HORIZON_S = 3.0
# navsim's tracker with 10x its lateral-error weight (q_lateral (1, 10, 0) -> (10, 10, 0)). navsim drives a plan
# once for 4 s; here every plan is driven for 0.5 s and replaced, and with navsim's weight the lateral error
# the lag leaves after a turn was not corrected in time: the expert, driving its own log, put a corner of its
# box off the road for 5.2 s over the first 9 standard scenes (max deviation from its log 1.54 m); with 10 it
# never left the road (max deviation 1.54 m, along the track). Chosen on those 9 scenes, on the expert only.
CLOSED_LOOP_TRACKER = TrackerConfig(q_lateral=(10.0, 10.0, 0.0))


@dataclass
class Observation:
    """What a planner sees at one replanning step (module docstring)."""

    scene: str
    step: int
    t: float
    ego: EgoState
    kinematics: EgoKinematics
    command: int
    world: World | None = None  # privileged planners only


class ClosedLoopPlanner(abc.ABC):
    """A planner the loop calls: `plan(obs)` -> (8, 3) float poses (x, y, heading), ego frame at obs.t, 0.5 s apart."""

    name = "planner"
    requires_world = False

    @abc.abstractmethod
    def plan(self, obs: Observation) -> np.ndarray:
        """The plan at obs.t."""

    def reset(self, scene: str) -> None:
        """Called before each rollout (planners with memory start afresh)."""


class AgentPlanner(ClosedLoopPlanner):
    """An open-loop evaluation agent (`eval.agent.Agent`) in the loop, through a `Sample` (module docstring)."""

    def __init__(self, agent) -> None:
        if getattr(agent, "reads_bev", False):
            raise ValueError(f"closed loop: agent {agent.name!r} reads the BEV, which AgentPlanner does not give; "
                             "a BEV planner needs a sensing wrapper (closedloop/sensing.py TPSDrivePlanner)")
        if getattr(agent, "requires_targets", False):
            raise ValueError(f"closed loop: agent {agent.name!r} reads the logged targets; use the 'expert' planner")
        self.agent = agent
        self.name = agent.name

    def plan(self, obs: Observation) -> np.ndarray:
        sample = Sample(token=f"{obs.scene}-{obs.step:04d}", scene_token=obs.scene, timestamp_us=int(obs.step * 100_000),
                        cameras=_NO_CAMERAS, bev=None, command=obs.command, kinematics=obs.kinematics,
                        ego_pose=obs.ego.pose)
        out = self.agent.plan([sample])[0]
        if out.trajectory is None:
            raise ValueError(f"closed loop: agent {self.name!r} returned no trajectory")
        return np.asarray(out.trajectory, np.float64)


# The loop renders no images: a Sample still names all six cameras (an agent that reads them is refused above).
_NO_CAMERAS = {ch: CameraImage(ch, np.zeros((0, 0, 3), np.uint8), np.eye(3), Pose.from_xy_yaw(0.0, 0.0, 0.0))
               for ch in CAMERA_CHANNELS}


@dataclass
class Rollout:
    """One closed-loop run: the ego's states (T, 6: x, y, yaw, v, accel, yaw_rate), each plan (step, (8, 3) in
    the global frame), the logged expert's states (T, 3) and the scores."""

    scene: str
    planner: str
    mode: str
    ego: np.ndarray
    plans: list[tuple[int, np.ndarray]]
    expert: np.ndarray
    metrics: RolloutMetrics
    planner_seconds: float = 0.0
    world_seconds: float = 0.0
    meta: dict = field(default_factory=dict)
    road: object = None  # the scene's RoadMap (for pictures)
    plans_local: list[tuple[int, np.ndarray]] = field(default_factory=list)  # each plan as the planner gave it
    record: object = None  # closedloop.pdm.StateRecord: every object's 10 Hz state
    lights: list = field(default_factory=list)  # per step {light token: state}
    scenario: object = None  # the logged scene
    frames: dict = field(default_factory=dict)  # step -> AgentBoxes, for pictures (closedloop/evaluate.py)

    def to_dict(self) -> dict:
        return {"scene": self.scene, "planner": self.planner, "mode": self.mode, **self.metrics.to_dict(),
                "planner_seconds": self.planner_seconds, "world_seconds": self.world_seconds, **self.meta}


def route_command(route, route_s: float, ego: EgoState) -> int:
    """The navigation command from the route (module docstring): left / right / straight."""
    ahead = route.pose(route_s + COMMAND_HORIZON_S * max(ego.v, 0.0))
    y = float(ego.pose.inverse().apply(np.array([ahead[:2]]))[0, 1])
    if y >= COMMAND_LATERAL_THRESHOLD_M:
        return COMMANDS.index("left")
    if y <= -COMMAND_LATERAL_THRESHOLD_M:
        return COMMANDS.index("right")
    return COMMANDS.index("straight")


def track_plan(ego: EgoState, plan: np.ndarray) -> list[EgoState]:
    """The ego's states at +0.1 .. +0.5 s driving `plan` (8, 3) (ego frame at `ego`) with the kinematic tracker."""
    pdm_ego = PDMEgo(velocity=np.array([ego.v, 0.0]), acceleration=np.array([ego.accel, ego.v * ego.yaw_rate]),
                     yaw_rate=float(ego.yaw_rate))
    states = simulate_plans(plan[None], pdm_ego, config=CLOSED_LOOP_TRACKER)[0]  # (41, STATE_DIM), ego frame at t
    pose = ego.pose
    out = []
    for row in states[1:STEPS_PER_PLAN_POSE + 1]:
        x, y = pose.apply(np.array([row[[StateIndex.X, StateIndex.Y]]]))[0]
        out.append(EgoState(float(x), float(y), float(wrap_angle(ego.yaw + row[StateIndex.YAW])),
                            float(row[StateIndex.VX]), float(row[StateIndex.AX]), float(row[StateIndex.YAW_RATE])))
    return out


def _check_plan(plan: np.ndarray, name: str) -> np.ndarray:
    plan = np.asarray(plan, np.float64)
    if plan.shape != (8, 3):
        raise ValueError(f"closed loop: planner {name!r} returned a plan of shape {plan.shape}, expected (8, 3)")
    if not np.isfinite(plan).all():
        raise ValueError(f"closed loop: planner {name!r} returned a non-finite plan")
    return plan


def run_closed_loop(start: Start, planner: ClosedLoopPlanner, mode: str = "reactive",
                    n_steps: int | None = None) -> Rollout:
    """Drive one scene with `planner` (module docstring); n_steps defaults to the scene's logged length."""
    import time

    if mode not in MODES:
        raise ValueError(f"closed loop: mode={mode!r}, expected one of {MODES}")
    scen = start.scenario
    h = scen.history
    n = scen.n_steps if n_steps is None else int(n_steps)
    if not 1 <= n <= scen.n_steps:
        raise ValueError(f"closed loop: n_steps={n_steps}, expected 1..{scen.n_steps} (the scene's length)")
    world: World = ReactiveWorld(scen, start.sim, start.rng) if mode == "reactive" else LogReplayWorld(scen)
    route = world.ego_agent.route
    ego_agent = scen.agents[0]
    logged_s = h.front_s[:n, 0] - ego_agent.front_offset
    referee = Referee(scen.road, route, float(logged_s[-1] - logged_s[0]))
    ego = EgoState(float(h.x[0, 0]), float(h.y[0, 0]), float(h.yaw[0, 0]), float(h.speed[0, 0]),
                   float(np.nan_to_num(h.accel[0, 0])), float(np.nan_to_num(h.yaw_rate[0, 0])))
    planner.reset(scen.name)
    world.record, world.lights = StateRecord(), []
    light_tokens = [lt.token for lt in scen.road.lights]
    states, plans, plans_local, queue = [], [], [], []
    t_plan = t_world = 0.0
    for k in range(n):
        world.set_ego(ego)
        s = world.route_s(ego)
        boxes = world.boxes()
        referee.observe(k * SIM_DT_S, ego, s, boxes, world.light_state)
        world.record.add(k, ego, boxes)
        world.lights.append({tok: world.light_state(tok) for tok in light_tokens})
        states.append((ego.x, ego.y, ego.yaw, ego.v, ego.accel, ego.yaw_rate))
        if k == n - 1:
            break
        if k % STEPS_PER_PLAN_POSE == 0:
            kin = EgoKinematics(np.array([ego.v, 0.0]), np.array([ego.accel, ego.v * ego.yaw_rate]), float(ego.yaw_rate),
                                "can_bus")
            obs = Observation(scen.name, k, k / SIM_HZ, ego, kin, route_command(route, s, ego),
                              world if planner.requires_world else None)
            t0 = time.perf_counter()
            plan = _check_plan(planner.plan(obs), planner.name)
            t_plan += time.perf_counter() - t0
            xy = ego.pose.apply(plan[:, :2])
            plans.append((k, np.concatenate([xy, wrap_angle(plan[:, 2:3] + ego.yaw)], 1)))
            plans_local.append((k, plan))
            queue = track_plan(ego, plan)
        t0 = time.perf_counter()
        world.step()
        t_world += time.perf_counter() - t0
        ego = queue[k % STEPS_PER_PLAN_POSE]
    expert = np.stack([h.x[:n, 0], h.y[:n, 0], h.yaw[:n, 0]], 1)
    return Rollout(scen.name, planner.name, mode, np.array(states), plans, expert, referee.result(),
                   planner_seconds=t_plan, world_seconds=t_world, road=scen.road, plans_local=plans_local,
                   record=world.record, lights=world.lights, scenario=scen,
                   meta={"description": scen.description(), "duration_s": round((n - 1) * SIM_DT_S, 2),
                         "seeds": list(start.spec.seeds), "attempt": scen.attempt})
