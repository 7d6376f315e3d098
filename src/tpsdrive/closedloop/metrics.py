"""Closed-loop driving metrics, CARLA-leaderboard style: route completion x infraction penalties.

Per 10 Hz step of a rollout (`Referee.observe`), in the global frame:

- collision: the ego's box (EGO_LENGTH_M x EGO_WIDTH_M, centred EGO_ORIGIN_TO_BOX_CENTRE_M ahead of the
  rear axle) intersects another object's box. Each object counts once (its first contact). The
  ego is AT FAULT unless it is standing (speed < `STOPPED_SPEED_MPS`) or the other object's centre
  lies behind the ego's rear bumper (hit from behind): nuPlan's "no-at-fault-collisions" split
  (stopped ego / active rear are not at fault). Kinds by the object's class, as CARLA counts them:
  'pedestrian' (walkers), 'vehicle' (cars, trucks, buses, trailers, construction vehicles, motorcycles,
  bicycles: moving, stopped or parked), 'static' (traffic cones, barriers).
- off-road: a corner of the ego's box outside the road's drivable area.
- wrong way: the ego's centre lies on a lane (within half its width of the centre line) and its
  heading differs from every such lane's direction by more than 90 degrees.
- red light: the ego's front bumper crosses a stop line of its route while that light is red
  (the generator's own rule for its drivers, data/world/validate.py).

Route completion (RC): the ego's progress along its route (the projection of its rear axle) over
the expert's logged progress in the same time, clipped to [0, 1]; a step's progress counts only
while the ego is on the road and not driving the wrong way (CARLA: "the percentage of the route
driven off-road will not be counted"). A scene is about 20 s long, so the route to complete is the
stretch the expert drove in it (nuPlan's "ego progress along the expert route" ratio), with a
denominator of at least `MIN_EXPERT_PROGRESS_M` for an expert that waited at a red light.
`timeout` marks RC < 1 at the end (the ego did not get as far as the expert); it carries no
penalty of its own, RC already measures it.

Driving score = RC x product over infractions of their penalty, the CARLA Leaderboard 2.0
coefficients (leaderboard.carla.org, "Driving score"): collision with a pedestrian 0.50, with a
vehicle 0.60, with a static object 0.65, a red light 0.70. Only at-fault collisions are penalised.

Comfort: the ego's jerk (finite difference of its 10 Hz acceleration) and lateral acceleration
v * yaw_rate, max and mean of their absolute values.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely

from ..constants import EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M, SIM_DT_S
from ..frames import box_corners_2d, ego_footprint, wrap_angle
from .world import AgentBoxes, EgoState

__all__ = ["PENALTIES", "Referee", "RolloutMetrics", "driving_score"]

PENALTIES = {"collision_pedestrian": 0.50, "collision_vehicle": 0.60, "collision_static": 0.65, "red_light": 0.70}
STOPPED_SPEED_MPS = 0.05
STATIC_CLASSES = ("traffic_cone", "barrier")
MIN_EXPERT_PROGRESS_M = 5.0


@dataclass
class RolloutMetrics:
    """One rollout's scores (module docstring); counts are infractions, times in seconds."""

    route_completion: float
    driving_score: float
    collisions: dict[str, int]  # at fault, by kind
    collisions_not_at_fault: int
    red_lights: int
    off_road_s: float
    wrong_way_s: float
    timeout: bool
    progress_m: float
    expert_progress_m: float
    max_jerk: float
    mean_abs_jerk: float
    max_lateral_accel: float
    mean_abs_lateral_accel: float
    events: list[dict] = field(default_factory=list)  # each infraction: {"t", "type", ...}

    def to_dict(self) -> dict:
        return dict(self.__dict__)


def driving_score(route_completion: float, counts: dict[str, int]) -> float:
    """RC x prod penalty ** count over PENALTIES' keys."""
    score = float(route_completion)
    for name, n in counts.items():
        score *= PENALTIES[name] ** int(n)
    return score


class Referee:
    """Watches a rollout step by step and scores it (module docstring).

    road: the scene's RoadMap (drivable area, lanes, lights); route: the ego's Route; expert_progress_m:
    the logged expert's progress over the rollout's duration.
    """

    def __init__(self, road, route, expert_progress_m: float) -> None:
        self.road, self.route = road, route
        self.expert_progress_m = float(expert_progress_m)
        lanes = list(road.lanes.values())
        self._lane_lines = [shapely.LineString(lane.path.polyline(0.5)[:, :2]) for lane in lanes]
        self._lane_paths = [lane.path for lane in lanes]
        self._lane_half_width = np.array([lane.width / 2 for lane in lanes])
        shapely.prepare(road.drivable)
        self.hit: set[int] = set()
        self.collisions = {"pedestrian": 0, "vehicle": 0, "static": 0}
        self.not_at_fault = 0
        self.red_lights = 0
        self.off_road_steps = 0
        self.wrong_way_steps = 0
        self.progress = 0.0
        self.events: list[dict] = []
        self._prev_s: float | None = None
        self._prev_front: float | None = None
        self._accel: list[float] = []
        self._lat: list[float] = []

    # -- one step ---------------------------------------------------------------------------------

    def observe(self, t: float, ego: EgoState, route_s: float, others: AgentBoxes, light_state) -> None:
        """The state at time t (s): the ego, its route arc length, every other object, light_state(token) -> str."""
        self._accel.append(ego.accel)
        self._lat.append(ego.v * ego.yaw_rate)
        corners = ego_footprint(np.array(ego.x), np.array(ego.y), np.array(ego.yaw))  # (4, 2)
        off = not bool(shapely.contains_xy(self.road.drivable, corners[:, 0], corners[:, 1]).all())
        wrong = self._wrong_way(ego)
        self.off_road_steps += off
        self.wrong_way_steps += wrong
        if off and (not self.events or self.events[-1]["type"] != "off_road"):
            self.events.append({"t": round(t, 2), "type": "off_road"})
        if self._prev_s is not None and not off and not wrong:
            self.progress += max(route_s - self._prev_s, 0.0)
        self._collisions(t, ego, corners, others)
        front = route_s + EGO_ORIGIN_TO_BOX_CENTRE_M + EGO_LENGTH_M / 2
        if self._prev_front is not None:
            for st in self.route.stops:
                if self._prev_front < st.s <= front and light_state(st.light) == "red":
                    self.red_lights += 1
                    self.events.append({"t": round(t, 2), "type": "red_light", "light": st.light})
        self._prev_s, self._prev_front = route_s, front

    def _wrong_way(self, ego: EgoState) -> bool:
        cx = ego.x + EGO_ORIGIN_TO_BOX_CENTRE_M * np.cos(ego.yaw)
        cy = ego.y + EGO_ORIGIN_TO_BOX_CENTRE_M * np.sin(ego.yaw)
        point = shapely.Point(cx, cy)
        d = shapely.distance(self._lane_lines, point)
        on = np.flatnonzero(d <= self._lane_half_width)
        if len(on) == 0:
            return False
        for i in on:
            s = float(self._lane_lines[i].project(point))
            heading = float(self._lane_paths[i].sample(np.array([min(s, self._lane_paths[i].length)]))[0, 2])
            if abs(float(wrap_angle(ego.yaw - heading))) <= np.pi / 2:
                return False
        return True

    def _collisions(self, t: float, ego: EgoState, corners: np.ndarray, others: AgentBoxes) -> None:
        if len(others.ids) == 0:
            return
        cx, cy = corners.mean(0)
        near = np.hypot(others.xy[:, 0] - cx, others.xy[:, 1] - cy) < (others.length + EGO_LENGTH_M) / 2 + 1.0
        idx = [i for i in np.flatnonzero(near) if int(others.ids[i]) not in self.hit]
        if not idx:
            return
        boxes = box_corners_2d(others.xy[idx, 0], others.xy[idx, 1], others.length[idx], others.width[idx],
                               others.yaw[idx])
        touching = shapely.intersects(shapely.polygons(corners), shapely.polygons(boxes))
        for i, touch in zip(idx, touching):
            if not touch:
                continue
            self.hit.add(int(others.ids[i]))
            # the other's centre in the ego's box frame: behind the rear bumper = hit from behind
            rel = others.xy[i] - np.array([cx, cy])
            along = rel[0] * np.cos(ego.yaw) + rel[1] * np.sin(ego.yaw)
            kind = ("pedestrian" if others.cls[i] == "pedestrian" else
                    "static" if others.cls[i] in STATIC_CLASSES else "vehicle")
            at_fault = ego.v >= STOPPED_SPEED_MPS and along > -EGO_LENGTH_M / 2
            event = {"t": round(t, 2), "type": f"collision_{kind}", "agent": int(others.ids[i]),
                     "class": str(others.cls[i]), "at_fault": bool(at_fault), "ego_speed": round(ego.v, 2)}
            self.events.append(event)
            if at_fault:
                self.collisions[kind] += 1
            else:
                self.not_at_fault += 1

    # -- the score ----------------------------------------------------------------------------------

    def result(self) -> RolloutMetrics:
        rc = float(np.clip(self.progress / max(self.expert_progress_m, MIN_EXPERT_PROGRESS_M), 0.0, 1.0))
        if self.expert_progress_m < MIN_EXPERT_PROGRESS_M and self.progress >= self.expert_progress_m:
            rc = 1.0  # the expert hardly moved (a red light): matching it is completing the route
        counts = {f"collision_{k}": v for k, v in self.collisions.items()}
        counts["red_light"] = self.red_lights
        acc = np.array(self._accel)
        jerk = np.diff(acc) / SIM_DT_S if len(acc) > 1 else np.zeros(1)
        lat = np.abs(np.array(self._lat)) if self._lat else np.zeros(1)
        return RolloutMetrics(
            route_completion=rc, driving_score=driving_score(rc, counts), collisions=dict(self.collisions),
            collisions_not_at_fault=self.not_at_fault, red_lights=self.red_lights,
            off_road_s=self.off_road_steps * SIM_DT_S, wrong_way_s=self.wrong_way_steps * SIM_DT_S,
            timeout=rc < 1.0 - 1e-9, progress_m=self.progress, expert_progress_m=self.expert_progress_m,
            max_jerk=float(np.abs(jerk).max()), mean_abs_jerk=float(np.abs(jerk).mean()),
            max_lateral_accel=float(lat.max()), mean_abs_lateral_accel=float(lat.mean()), events=self.events)
