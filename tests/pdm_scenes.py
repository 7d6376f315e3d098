"""Hand-built PDM scenes for the scorer's rule tests (eval) and the reward's scene terms (rl): a straight road
with a speed limit, agents, lights and plans at the limit."""

from __future__ import annotations

import numpy as np

from tpsdrive.eval.pdm.evaluate import PDMEvalConfig, scene_reference, score_scene
from tpsdrive.eval.pdm.scene import PDM_STEPS, PDMAgent, PDMEgo, PDMLane, PDMScene
from tpsdrive.eval.pdm.scorer import SceneGeometry

LIMIT = 10.0
T = np.arange(PDM_STEPS + 1) * 0.1  # (41,)
PLAN_T = np.arange(1, 9) * 0.5  # (8,)
CFG = PDMEvalConfig()


def rect(x0, x1, y0, y1) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def line(x0, x1, y, heading) -> np.ndarray:
    x = np.linspace(x0, x1, int((x1 - x0) / 0.5) + 1)
    if heading:
        x = x[::-1]
    return np.column_stack([x, np.full_like(x, y), np.full_like(x, heading)])


def cruise(v: float = LIMIT, y: float = 0.0) -> np.ndarray:
    """(8, 3) constant speed v along the lane at lateral offset y."""
    return np.column_stack([v * PLAN_T, np.full(8, y), np.zeros(8)])


def agent(token, x, y, vx, category="vehicle", length=4.5, width=1.9, yaw=0.0) -> PDMAgent:
    """An object moving at constant velocity (vx along +x) from (x, y) at t."""
    states = np.column_stack([x + vx * T, np.full_like(T, y), np.full_like(T, yaw), np.full_like(T, vx), np.zeros_like(T)])
    return PDMAgent(token, category, length, width, states)


def make_scene(v0: float = LIMIT, agents=(), lights=None, extra_lanes=(), human=None, previous_pose=None) -> PDMScene:
    past_t = np.arange(-20, 0) * 0.1
    past = np.column_stack([past_t, v0 * past_t, np.zeros(20), np.zeros(20), np.full(20, v0), np.zeros(20),
                            np.zeros(20), np.zeros(20)])
    lanes = [PDMLane("ego_lane", line(-60, 160, 0.0, 0.0), rect(-60, 160, -1.75, 1.75), LIMIT, True, False),
             PDMLane("oncoming", line(-60, 160, 3.5, np.pi), rect(-60, 160, 1.75, 5.25), LIMIT, False, False),
             *extra_lanes]
    return PDMScene(token="s", ego=PDMEgo(np.array([v0, 0.0]), np.zeros(2), 0.0, past),
                    drivable_area=[(rect(-60, 160, -1.75, 5.25), [])], lanes=lanes, intersections=[],
                    route_centerline=line(-60, 160, 0.0, 0.0), lights=lights or {}, agents=list(agents),
                    human=cruise(v0) if human is None else human, previous_token=None if previous_pose is None else "p",
                    previous_pose=previous_pose)


def score(scene: PDMScene, plan: np.ndarray, version: str = "v1", previous_plan=None) -> dict:
    geom = SceneGeometry(scene)
    ref = scene_reference(scene, geom, None, CFG)
    return score_scene(scene, plan, previous_plan, version, ref, CFG, geom)


def stop_at(x_stop: float, v0: float = LIMIT) -> np.ndarray:
    """(8, 3) a smooth stop at x_stop from speed v0 (constant deceleration v0² / (2 x_stop))."""
    a = v0 ** 2 / (2 * x_stop)
    t_stop = v0 / a
    t = np.minimum(PLAN_T, t_stop)
    return np.column_stack([v0 * t - 0.5 * a * t ** 2, np.zeros(8), np.zeros(8)])


def save_scenes_file(scenes: list[PDMScene], path) -> str:
    """Write scenes as a tpsdrive.pdm_scenes/1 file; its path."""
    from tpsdrive.eval.pdm.scene import save_scenes

    save_scenes(scenes, str(path))
    return str(path)
