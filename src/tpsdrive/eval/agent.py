"""The one interface every planner is scored through (NAVSIM's `AbstractAgent.compute_trajectory`, in batches).

    class MyPlanner(Agent):
        name = "My planner"
        def plan(self, samples, targets=None) -> list[AgentOutput]: ...

    row = score(MyPlanner(), reader, out_dir)        # eval/score.py: L2 / CR, PDMS / EPDMS, NDS / mAP

An agent reads the keyframes at t (`Sample`: kinematics, command, BEV when `reads_bev`) and returns,
per sample, what it predicts: a trajectory (8, 3) (x, y, heading) in the ego frame at t, 0.5 s apart,
and / or the world codes of B_{t+dt} (L, H', W') it forecasts. Whatever it returns is scored; what it
does not return is skipped with the reason. TPS-Drive (vlm/inference.py `TPSDrive`) implements it, so
do the baselines (eval/baselines.py: constant velocity, + yaw rate, the ego-status MLP, the logged
expert) and the forecasting baselines (eval/forecasting.py: persistence, its ego-motion-compensated
form, the tokenizer's codes of the true future). The closed-loop driver and the NAVSIM agent plug in
here too.

Privileged agents (`requires_targets = True`: the expert, the forecast ceiling) get the keyframes'
`Targets` beside the samples, as NAVSIM's human agent gets the scene; no other agent sees them.
An agent that forecasts world codes names the decoder that turns them into boxes (`forecast_decoder`,
an object with `detect(codes, head)`, `head`, `frozen_head`): the one that produced them, so two
agents sharing a tokenizer are detected alike.
"""

from __future__ import annotations

import abc
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..types import Sample, Targets

__all__ = ["Agent", "AgentOutput"]


@dataclass
class AgentOutput:
    """One sample's prediction.

    token: the sample token (keyframe t).
    trajectory: (8, 3) float64 (x, y, heading), ego frame at t, 0.5 s steps; None: no plan.
    world_codes: (L, H', W') int64 forecast codes of B_{t+dt}; None: no forecast.
    """

    token: str
    trajectory: np.ndarray | None = None
    world_codes: np.ndarray | None = None


class Agent(abc.ABC):
    """A planner the evaluation scores (module docstring).

    name: the row's name in the tables.
    reads_bev: the samples need their BEV (the reader renders it); False lets the scorer skip the raster.
    requires_targets: privileged: `plan` gets the keyframes' targets.
    forecast_decoder: for an agent that returns world codes, the decoder of those codes (else None).
    """

    name: str = "agent"
    reads_bev: bool = False
    requires_targets: bool = False
    forecast_decoder = None

    @abc.abstractmethod
    def plan(self, samples: Sequence[Sample], targets: Sequence[Targets] | None = None) -> list:
        """One output per sample (an `AgentOutput`, or any object with `token`, `trajectory`, `world_codes`)."""

    def describe(self) -> dict:
        """Extra entries of the agent's metrics row (e.g. which detection head); none by default."""
        return {}
