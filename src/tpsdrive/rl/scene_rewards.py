"""The offline reward with the terms that need the scene: GT agents' boxes, drivable area, a PDM score.

    scene = SceneRewards.from_reader(reader)        # the PDM scenes of the reader's exportable keyframes
    total, terms = full_reward(plans, gt, valid, RewardConfig(...), tokens, scene)
        plans (B, G, 8, 3), gt (B, 1, 8, 3), valid (B, 1, 8): as rl/rewards.py; tokens: the B sample tokens
    extra = scene(tokens, plans)                    # {"drivable", "pdm"}: (B, G), >= 0, 0 = perfect (pdm: below)
    boxes, ok = scene.agent_boxes(tokens, 8)        # (B, 1, 8, A, 5), (B, 1, 8, A) for the collision term
    row = score(agent, reader, out, extra=[reward_metric(RewardConfig(...))])   # + "reward_mean", "reward_terms"

The three optional terms of the reward (rl/rewards.py: off by default, weight 0) take their
ground truth from the keyframe's PDM scene (eval/pdm/export.py), the scene the evaluation's
PDMS / EPDMS is scored in:
- collision: rl/rewards.py's term against the scene's agent boxes at the plan's times (the
  agents' 0.1 s states at steps 5, 10, ..., 40: t = 0.5 s .. 4 s);
- drivable (fraction): the fraction of the 41 simulated states at which a corner of the ego box
  lies outside the drivable area: the graded form of NAVSIM's DAC (which is 0 as soon as one
  state is off the road), so a plan that leaves the road late is penalised less than one that
  leaves it early and the advantages within a group can tell them apart;
- pdm: 1 - PDMS (NAVSIM v1: NC · DAC · (5 EP + 5 TTC + 2 C) / 12, EP against the scene's
  PDM-Closed reference). v1 because a training prompt has no plan 0.5 s earlier for v2's EC.
  In [0, 1] but for a plan that drives backwards: v1 does not clip EP, so a negative progress
  makes PDMS negative and the term exceeds 1 (it still orders such plans by how far back they go).

A keyframe without an exported PDM scene (the last keyframes of a log lack the 4 s future the
export needs) has no agents and scores 0 on the map terms for every rollout: within a group the
term is constant, so it moves no advantage. The scene geometry and the PDM-Closed reference are built the first
time a token is asked for and kept (ground truth only, the same for every rollout and round).
"""

from __future__ import annotations

import numpy as np
import torch

from ..eval.pdm.evaluate import PDMEvalConfig, scene_reference, score_plans, simulate
from ..eval.pdm.scene import PDM_DT_S, PDM_STEPS, PDMScene
from ..eval.pdm.scorer import SceneGeometry, ego_areas
from .rewards import RewardConfig, reward

__all__ = ["SCENE_TERMS", "SceneRewards", "add_scene_terms", "full_reward", "reward_metric"]

SCENE_TERMS = ("drivable", "pdm")


class SceneRewards:
    """The scene terms of plans at keyframes given by sample token (module docstring)."""

    def __init__(self, scenes: list[PDMScene], cfg: PDMEvalConfig = PDMEvalConfig()) -> None:
        self.scenes = {s.token: s for s in scenes}
        self.cfg = cfg
        self._cache: dict[str, tuple[SceneGeometry, dict]] = {}

    @classmethod
    def from_reader(cls, reader, cfg: PDMEvalConfig = PDMEvalConfig()) -> SceneRewards:
        """From the PDM scenes of every exportable keyframe of a NuScenesReader's split."""
        from ..eval.pdm.export import export_scenes
        from ..eval.score import gt_reader

        return cls(export_scenes(reader.dataroot, reader.split, version=reader.version, reader=gt_reader(reader)), cfg)

    def _scene(self, token: str) -> tuple[PDMScene, SceneGeometry, dict] | None:
        scene = self.scenes.get(token)
        if scene is None:
            return None
        if token not in self._cache:
            geom = SceneGeometry(scene)
            prev = self.scenes.get(scene.previous_token)
            self._cache[token] = geom, scene_reference(scene, geom, None if prev is None else prev.human, self.cfg)
        return (scene, *self._cache[token])

    def agent_boxes(self, tokens: list[str], horizon: int, dt: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
        """GT agent boxes at the plan's times t_i = i dt, i = 1..horizon, of the B keyframes `tokens`.

        Returns boxes (B, 1, horizon, A, 5) (x, y, length, width, yaw; ego frame at t) and valid
        (B, 1, horizon, A) bool, A the most agents of any of the B scenes (padding invalid).
        """
        steps = round(dt / PDM_DT_S) * np.arange(1, horizon + 1)
        if steps.max() > PDM_STEPS:
            raise ValueError(f"SceneRewards.agent_boxes: {horizon} poses at {dt} s reach past the scenes' "
                             f"{PDM_STEPS * PDM_DT_S:.0f} s of agent states")
        per = []
        for token in tokens:
            scene = self.scenes.get(token)
            agents = [] if scene is None else scene.agents
            rows = np.zeros((horizon, len(agents), 5))
            for j, a in enumerate(agents):
                st = a.states[steps]  # (horizon, 5) x, y, yaw, vx, vy; NaN rows = absent
                rows[:, j] = np.column_stack([st[:, 0], st[:, 1], np.full(horizon, a.length),
                                              np.full(horizon, a.width), st[:, 2]])
            per.append(rows)
        a_max = max([r.shape[1] for r in per] + [1])
        boxes = np.full((len(tokens), horizon, a_max, 5), np.nan)  # padding and absent agents stay NaN
        for b, rows in enumerate(per):
            boxes[b, :, :rows.shape[1]] = rows
        valid = np.isfinite(boxes).all(-1)
        return torch.from_numpy(np.nan_to_num(boxes)).float()[:, None], torch.from_numpy(valid)[:, None]

    def __call__(self, tokens: list[str], plans: torch.Tensor) -> dict[str, torch.Tensor]:
        """{"drivable", "pdm"}: (B, G) of `plans` (B, G, 8, 3) at the B keyframes `tokens`."""
        if plans.dim() != 4 or plans.shape[0] != len(tokens) or plans.shape[-1] != 3:
            raise ValueError(f"SceneRewards: plans must be ({len(tokens)}, G, T, 3) for {len(tokens)} tokens, "
                             f"got {tuple(plans.shape)}")
        p = plans.detach().double().cpu().numpy()
        if not np.isfinite(p).all():
            raise ValueError("SceneRewards: plans hold NaN / inf poses")
        out = {k: np.zeros(p.shape[:2]) for k in SCENE_TERMS}
        for b, token in enumerate(tokens):
            found = self._scene(token)
            if found is None:
                continue
            scene, geom, ref = found
            states = simulate(p[b], scene.ego)  # (G, 41, STATE_DIM)
            out["drivable"][b] = ego_areas(geom, states).off_road.mean(axis=1)
            out["pdm"][b] = 1.0 - score_plans(scene, p[b], None, "v1", ref, self.cfg, geom, states)["pdms"]
        return {k: torch.as_tensor(v, dtype=plans.dtype, device=plans.device) for k, v in out.items()}


def add_scene_terms(total: torch.Tensor, terms: dict[str, torch.Tensor], extra: dict[str, torch.Tensor],
                    cfg) -> torch.Tensor:
    """total - sum_k w_k extra_k over the scene terms (RewardConfig `cfg`); `terms` gains `extra`."""
    terms.update(extra)
    for k in SCENE_TERMS:
        w = float(getattr(cfg, k))
        if w > 0:
            total = total - w * extra[k]
    return total


def full_reward(plans: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, cfg, tokens: list[str] | None = None,
                scene: SceneRewards | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """rl/rewards.py's `reward` of (B, G, T, 3) plans plus the scene terms their weights switch on.

    tokens / scene: the B keyframes' sample tokens and their SceneRewards, required (one-line
    error otherwise) when cfg.uses_scene(). Returns the total (B, G) and every term computed.
    """
    if not cfg.uses_scene():
        return reward(plans, gt, valid, cfg)
    if scene is None or tokens is None:
        raise ValueError("the reward's collision / drivable / pdm weights are on but no scene was given "
                         "(expected the keyframes' tokens and their SceneRewards)")
    boxes = scene.agent_boxes(tokens, plans.shape[-2], cfg.dt) if cfg.collision > 0 else (None, None)
    total, terms = reward(plans, gt, valid, cfg, *boxes)
    if cfg.drivable > 0 or cfg.pdm > 0:
        total = add_scene_terms(total, terms, scene(tokens, plans), cfg)
    return total, terms


def reward_metric(cfg=None):
    """Stage 3's offline reward of an agent's plans as an extra column of eval/score.py's row.

    Returns a `RowMetric`: `ScoredPlans` -> ({"reward_mean": mean total reward, "reward_terms": {term: mean}},
    skipped). The plans are scored against the GT trajectory (all 8 poses, the valid ones for L2), the scene
    terms against the same PDM scenes the PDMS is scored in when their weights are on (skipped, with the
    reason, when those scenes are missing). cfg: the RewardConfig (default RewardConfig()).
    """
    rcfg = cfg or RewardConfig()

    def metric(scored) -> tuple[dict, dict]:
        if rcfg.uses_scene() and scored.scenes is None:
            return ({"reward_mean": None, "reward_terms": None},
                    {"reward_mean": f"its scene terms need the PDM scenes: {scored.scenes_reason}"})
        plans = torch.from_numpy(scored.plans).float()[:, None]  # (N, 1, 8, 3)
        gt = torch.from_numpy(scored.gt).float()[:, None]
        valid = torch.from_numpy(scored.gt_valid)[:, None]
        total, terms = full_reward(plans, gt, valid, rcfg, list(scored.tokens),
                                   SceneRewards(scored.scenes) if rcfg.uses_scene() else None)
        return {"reward_mean": float(total.mean()), "reward_terms": {k: float(v.mean()) for k, v in terms.items()}}, {}

    return metric
