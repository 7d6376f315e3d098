"""Planners for the closed loop besides the open-loop agents (closedloop/loop.py `AgentPlanner`).

- `ExpertPlanner`: the world's own driver model (data/world/traffic.py: IDM car following, lights,
  yielding) as the upper reference. It reads the world (`requires_world`): in reactive mode the
  driver model's next 4 s from the ego's state, in log replay the logged expert's next 4 s
  (closedloop/world.py `expert_plan`).
- `StopPlanner`: brakes to a standstill where it is and stays (every pose at the current position);
  the sanity floor: route completion ~0, and it can only be hit, never at fault.
- `RoutePlanner`: follows its route's centre line at a fixed speed (default: the ego's current
  speed), blind to lights and traffic; the probe that red lights and stopped cars must punish.
"""

from __future__ import annotations

import numpy as np

from .loop import ClosedLoopPlanner, Observation
from .world import PLAN_STEPS, plan_from_global

__all__ = ["ExpertPlanner", "RoutePlanner", "StopPlanner"]


class ExpertPlanner(ClosedLoopPlanner):
    name = "Expert (driver model)"
    requires_world = True

    def plan(self, obs: Observation) -> np.ndarray:
        return obs.world.expert_plan(obs.ego)


class StopPlanner(ClosedLoopPlanner):
    name = "Always stop"

    def plan(self, obs: Observation) -> np.ndarray:
        return np.zeros((PLAN_STEPS, 3))


class RoutePlanner(ClosedLoopPlanner):
    """Its route at `speed` m/s (None: the ego's speed at each replanning), lights and traffic ignored."""

    name = "Route follower (blind)"
    requires_world = True

    def __init__(self, speed: float | None = None) -> None:
        self.speed = speed

    def plan(self, obs: Observation) -> np.ndarray:
        route = obs.world.ego_agent.route
        s = obs.world.route_s(obs.ego)
        v = obs.ego.v if self.speed is None else float(self.speed)
        poses = np.array([route.pose(s + v * 0.5 * (i + 1)) for i in range(PLAN_STEPS)])
        return plan_from_global(obs.ego, poses)
