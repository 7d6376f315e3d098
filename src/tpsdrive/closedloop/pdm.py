"""NAVSIM's scorer in the loop: PDM scenes built from a rollout, for PDMS / EPDMS along it and for PDM-Closed.

    record = rollout.record                         # closedloop/record.py: every 10 Hz step of the loop
    pdm = RolloutPDM(scenario, record, workdir)     # after (or during) the rollout
    scene = pdm.scene(step)                         # eval/pdm's PDMScene of keyframe step / 5 (future: as recorded)
    rows = per_step_scores(scenario, record, rollout.plans_local, workdir)   # PDMS / EPDMS of every plan

The scenes are the ones `tpsdrive eval pdm-export` builds from a generated dataset (eval/pdm/export.py
`scene_at`, the same code), with the rollout in place of the generator's log: the 10 Hz states are the
loop's record (the ego where the planner drove it, every other object where the world moved it, in
reaction to that ego), the map is the scene's road in the map-expansion schema, the route is the lanes
the logged expert drove (`map_matching.route_lanes` on its path: the route a route planner would give),
the lights' states are the world's.

Per-step PDMS / EPDMS (`per_step_scores`): every plan made at a step with 4 s of recorded future is scored
in the scene of that step, against what the other objects then actually did. EPDMS is computed without
the human filter (v2 excuses a sub-score the human fails too): there is no human in the loop's world (the
logged expert's future belongs to another one, and the driven future would excuse the planner's own
mistakes). EP is normalised by PDM-Closed in that scene, as offline.

PDM-Closed as a planner (`PDMClosedPlanner`): at each replanning step the scene is built from the record so
far, every object's future filled by constant velocity from its current state (PDM-Closed's own forecast;
nothing after t is read), the lights held at their current state, and `eval.pdm.evaluate.pdm_closed_plan`
picks the best of its proposals by PDMS.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..data.map_matching import map_info, route_lanes, route_neighbourhood, route_polyline
from ..data.world.world_states import WorldStates, ego_series
from ..data.world.writer import write_map_expansion
from ..eval.pdm.evaluate import PDMEvalConfig, pdm_closed_plan, scene_reference, score_scene
from ..eval.pdm.export import DEFAULT_RADIUS_M, DEFAULT_SPEED_LIMIT_MPS, SceneContext, scene_at
from ..eval.pdm.scene import PDM_STEPS
from ..eval.pdm.scorer import SceneGeometry
from ..frames import Pose
from .loop import ClosedLoopPlanner, Observation
from .record import STEP_US, StateRecord
from .world import STEPS_PER_PLAN_POSE

__all__ = ["PDMClosedPlanner", "RolloutPDM", "per_step_scores"]


class RolloutPDM:
    """PDM scenes of one rollout (module docstring). light_states(step) -> {token: state} of the world's lights."""

    def __init__(self, scenario, workdir: str | Path, speed_limit_mps: float = DEFAULT_SPEED_LIMIT_MPS,
                 radius_m: float = DEFAULT_RADIUS_M) -> None:
        path = Path(workdir) / f"{scenario.name}.json"
        if not path.is_file():
            write_map_expansion(scenario, str(path))
        self.info = map_info(str(path))
        h = scenario.history
        expert = np.stack([h.x[:, 0], h.y[:, 0], h.yaw[:, 0]], 1)
        route = route_lanes(self.info, expert)
        self.route = route_polyline(self.info, route, expert)
        self.on_route = route_neighbourhood(self.info, [r.token for r in route])
        self.scenario, self.speed_limit, self.radius = scenario, float(speed_limit_mps), float(radius_m)

    def context(self, ws: WorldStates, light_changes: dict) -> SceneContext:
        n = len(ws.timestamp_us)
        steps = np.arange(0, n, STEPS_PER_PLAN_POSE)
        poses = [Pose.from_xy_yaw(float(ws.x[s, 0]), float(ws.y[s, 0]), float(ws.yaw[s, 0])) for s in steps]
        return SceneContext(self.scenario.name, [f"{self.scenario.name}-{s:04d}" for s in steps], ws.timestamp_us[steps],
                            poses, ws, ego_series(ws), self.info, self.on_route, self.route, light_changes,
                            self.speed_limit, self.radius)


def light_changes(states: list[dict[str, str]]) -> dict[str, tuple[list[int], list[str]]]:
    """[per step {token: state}] -> {token: (change times µs, states)} (the reader's sidecar form)."""
    out: dict[str, tuple[list[int], list[str]]] = {}
    for k, row in enumerate(states):
        for tok, st in row.items():
            times, values = out.setdefault(tok, ([], []))
            if not values or values[-1] != st:
                times.append(k * STEP_US)
                values.append(st)
    return out


def per_step_scores(scenario, record: StateRecord, lights: list[dict[str, str]], plans: list[tuple[int, np.ndarray]],
                    workdir: str | Path, cfg: PDMEvalConfig = PDMEvalConfig()) -> list[dict]:
    """PDMS (v1) and EPDMS (v2) of every plan (step, (8, 3) in the ego frame at that step) with 4 s of recorded
    future (module docstring); one row per scored plan."""
    pdm = RolloutPDM(scenario, workdir)
    ws = record.world_states(scenario.name)
    ctx = pdm.context(ws, light_changes(lights))
    n = len(ws.timestamp_us)
    rows, previous = [], {}
    by_step = dict(plans)
    for step, plan in plans:
        if step + PDM_STEPS >= n or step % STEPS_PER_PLAN_POSE:
            continue
        scene = scene_at(ctx, step // STEPS_PER_PLAN_POSE, step)
        scene.human = _driven_future(ws, step)
        geom = SceneGeometry(scene)
        prev_plan = by_step.get(step - STEPS_PER_PLAN_POSE)
        ref = scene_reference(scene, geom, previous.get("human"), cfg)
        ref["human"] = {v: {k: 1.0 for k in subs} for v, subs in ref["human"].items()}  # no human filter (docstring)
        row = {"step": step}
        for version in ("v1", "v2"):
            row.update({f"{version}_{k}": v for k, v in score_scene(scene, plan, prev_plan, version, ref, cfg, geom).items()
                        if k != "token"})
        previous["human"] = scene.human
        rows.append(row)
    return rows


def _driven_future(ws: WorldStates, step: int) -> np.ndarray:
    """(8, 3) the ego's recorded poses at +0.5 .. +4 s in its frame at `step`."""
    pose = Pose.from_xy_yaw(float(ws.x[step, 0]), float(ws.y[step, 0]), float(ws.yaw[step, 0]))
    idx = step + STEPS_PER_PLAN_POSE * np.arange(1, 9)
    xy = pose.inverse().apply(np.stack([ws.x[idx, 0], ws.y[idx, 0]], 1))
    return np.column_stack([xy, np.unwrap(ws.yaw[idx, 0] - ws.yaw[step, 0])])


class PDMClosedPlanner(ClosedLoopPlanner):
    """PDM-Closed from the record so far (module docstring); the loop hands it the record through the world."""

    name = "PDM-Closed"
    requires_world = True

    def __init__(self, workdir: str | Path, cfg: PDMEvalConfig = PDMEvalConfig()) -> None:
        self.workdir, self.cfg = Path(workdir), cfg
        self._pdm: RolloutPDM | None = None

    def reset(self, scene: str) -> None:
        self._pdm = None

    def plan(self, obs: Observation) -> np.ndarray:
        world = obs.world
        if self._pdm is None or self._pdm.scenario.name != obs.scene:
            self._pdm = RolloutPDM(world.scenario, self.workdir)
        record, lights = world.record, world.lights
        ws = record.world_states(obs.scene, extend_to=obs.step + PDM_STEPS + 1)
        held = lights + [lights[-1]] * (PDM_STEPS + 1)  # no foresight: the current states held
        ctx = self._pdm.context(ws, light_changes(held))
        scene = scene_at(ctx, obs.step // STEPS_PER_PLAN_POSE, obs.step)
        return pdm_closed_plan(scene, self.cfg, "v1")
