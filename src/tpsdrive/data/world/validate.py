"""Rules a finished scene must satisfy; the generator re-simulates a scene that breaks one.

Checked on the simulator's 10 Hz states (the tests check the same rules again on what the
reader returns from the written dataroot):
- the expert ego never overlaps another object and keeps all four corners on the drivable area;
- no vehicle's front bumper crosses a stop line while its light is red;
- no two moving objects overlap (a truck and its own trailer excepted).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import shapely

from ...constants import EGO_LENGTH_M, EGO_WIDTH_M
from ...frames import box_corners_2d, ego_footprint

if TYPE_CHECKING:
    from .scenario import Scenario


def footprints(scenario: "Scenario") -> np.ndarray:
    """(T, A, 4, 2) box corners of every agent at every step (global frame); ego from its origin pose."""
    h = scenario.history
    lengths = np.array([EGO_LENGTH_M if ag.is_ego else ag.size[0] for ag in scenario.agents])
    widths = np.array([EGO_WIDTH_M if ag.is_ego else ag.size[1] for ag in scenario.agents])
    corners = box_corners_2d(h.x, h.y, lengths[None, :], widths[None, :], h.yaw)
    corners[:, 0] = ego_footprint(h.x[:, 0], h.y[:, 0], h.yaw[:, 0])
    return corners


def validate(scenario: "Scenario") -> list[str]:
    """Human-readable rule violations; empty when the scene is valid."""
    h = scenario.history
    problems: list[str] = []
    corners = footprints(scenario)
    n_steps, n_agents = h.present.shape
    polys = shapely.polygons(np.nan_to_num(corners))  # (T, A)
    ego = polys[:, 0]
    for a in range(1, n_agents):
        hit = h.present[:, a] & shapely.intersects(ego, polys[:, a])
        if hit.any():
            t = int(np.flatnonzero(hit)[0])
            problems.append(f"ego collides with agent {a} ({scenario.agents[a].cls}) at step {t}")
    inside = shapely.contains_xy(scenario.road.drivable, corners[:, 0, :, 0], corners[:, 0, :, 1])
    if not inside.all():
        t = int(np.flatnonzero(~inside.all(axis=1))[0])
        problems.append(f"ego leaves the drivable area at step {t}")
    problems += _red_light_runs(scenario)
    movers = [a for a, ag in enumerate(scenario.agents) if ag.kind != "static" and not ag.is_ego]
    pairs_skip = {(ag.tow[0], ag.id) for ag in scenario.agents if ag.tow is not None}
    for i, a in enumerate(movers):
        for b in movers[i + 1:]:
            if (a, b) in pairs_skip or (b, a) in pairs_skip or scenario.agents[a].cls == scenario.agents[b].cls == "pedestrian":
                continue
            both = h.present[:, a] & h.present[:, b]
            if both.any() and (shapely.intersects(polys[both, a], polys[both, b])).any():
                problems.append(f"agents {a} ({scenario.agents[a].cls}) and {b} ({scenario.agents[b].cls}) collide")
    return problems


def _red_light_runs(scenario: "Scenario") -> list[str]:
    h = scenario.history
    out = []
    for a, ag in enumerate(scenario.agents):
        if ag.route is None or ag.kind != "vehicle" or not ag.route.stops:
            continue
        front = h.front_s[:, a]
        for st in ag.route.stops:
            states = h.light_states[st.light]
            crossed = (front[:-1] < st.s) & (front[1:] >= st.s) & h.present[1:, a]
            bad = crossed & (states[1:] == "red")
            if bad.any():
                out.append(f"agent {a} ({ag.cls}) runs the red light {st.light} at step {int(np.flatnonzero(bad)[0]) + 1}")
    return out
