"""Every object's 10 Hz state along a closed-loop rollout, as eval/pdm's WorldStates (closedloop/pdm.py scores from it)."""

from __future__ import annotations

import numpy as np

from ..constants import EGO_HEIGHT_M, EGO_LENGTH_M, EGO_WIDTH_M, SIM_DT_S
from ..data.world.world_states import WorldStates
from .world import AgentBoxes, EgoState

__all__ = ["STEP_US", "StateRecord"]

STEP_US = int(round(SIM_DT_S * 1e6))


class StateRecord:
    """Every object's 10 Hz state along a rollout (object 0 = the ego, its rear axle; others their box centre)."""

    def __init__(self) -> None:
        self.rows: list[tuple[EgoState, AgentBoxes]] = []
        self.meta: dict[int, tuple[tuple[float, float, float], str]] = {0: ((EGO_LENGTH_M, EGO_WIDTH_M, EGO_HEIGHT_M), "ego")}

    def add(self, k: int, ego: EgoState, boxes: AgentBoxes) -> None:
        if k != len(self.rows):
            raise ValueError(f"StateRecord.add: step {k} after {len(self.rows)} recorded steps")
        self.rows.append((ego, boxes))
        for i, l, w, h, c in zip(boxes.ids, boxes.length, boxes.width, boxes.height, boxes.cls):
            self.meta.setdefault(int(i) + 1, ((float(l), float(w), float(h)), str(c)))  # world ids 0.. -> objects 1..

    def world_states(self, name: str, extend_to: int | None = None) -> WorldStates:
        """The record as eval/pdm's WorldStates; `extend_to` > the record's length rolls every object present at
        the last step on at constant velocity (the ego too) up to that many steps."""
        n = len(self.rows)
        total = max(n, extend_to or 0)
        a = max(self.meta) + 1
        x, y, yaw, speed = (np.full((total, a), np.nan) for _ in range(4))
        present = np.zeros((total, a), bool)
        for k, (ego, b) in enumerate(self.rows):
            x[k, 0], y[k, 0], yaw[k, 0], speed[k, 0], present[k, 0] = ego.x, ego.y, ego.yaw, ego.v, True
            cols = b.ids.astype(int) + 1
            x[k, cols], y[k, cols], yaw[k, cols], speed[k, cols], present[k, cols] = b.xy[:, 0], b.xy[:, 1], b.yaw, b.speed, True
        for k in range(n, total):  # constant velocity from the last recorded step
            dt = (k - n + 1) * SIM_DT_S
            last = n - 1
            on = present[last]
            x[k, on] = x[last, on] + dt * speed[last, on] * np.cos(yaw[last, on])
            y[k, on] = y[last, on] + dt * speed[last, on] * np.sin(yaw[last, on])
            yaw[k, on], speed[k, on], present[k, on] = yaw[last, on], speed[last, on], True
        size = np.array([self.meta.get(i, ((1.0, 1.0, 1.0), "car"))[0] for i in range(a)])
        cls = np.array([self.meta.get(i, ((1.0, 1.0, 1.0), "car"))[1] for i in range(a)])
        tokens = np.array([f"{name}/object-{i}" for i in range(a)])
        return WorldStates(f"<closed loop {name}>", np.arange(total, dtype=np.int64) * STEP_US, x, y, yaw, speed,
                           present, size, cls, tokens)
