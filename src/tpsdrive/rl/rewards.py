"""Stage-3 offline reward: geometric error and motion smoothness of a planned trajectory (paper §3, Stage 3).

    r = -(sum_k w_k * term_k),   every term >= 0, 0 = perfect

    terms, total = reward(plans, gt, valid, RewardConfig())
        plans (..., T, 3)  (x, y, heading) in the ego frame at t: x forward, y left, metres / radians
        gt    (..., T, 3)  the logged future, broadcastable to plans (e.g. (B, 1, T, 3) vs (B, G, T, 3))
        valid (..., T)     bool, False = padding pose of gt; broadcastable like gt (e.g. (B, 1, T))
        total, each term   plans.shape[:-2]

Terms (pose i = 1..T at t_i = i * dt; pose 0 = the origin (0, 0, heading 0) at t = 0 is
prepended wherever a difference needs it):
- l2 (m): mean over the valid poses among the first `horizon_l2` of ||p_i - p_gt_i|| (xy only);
  a plan with no valid pose there scores 0.
- jerk (m/s^3): mean over i of ||third difference of the positions p_0..p_T|| / dt^3.
- curvature (1/m): mean over i of |wrap(h_i - h_{i-1})| / max(||p_i - p_{i-1}||, CURVATURE_MIN_STEP_M);
  the floor keeps a plan that turns in place from scoring infinity.
- yaw_rate (rad/s): mean over i of |wrap(h_i - h_{i-1})| / dt.
- reverse (m): sum over i of max(0, -(p_i - p_{i-1}) . (cos h_{i-1}, sin h_{i-1})), the distance
  driven backwards along the previous heading (the plans that reverse at the end of the horizon).
- collision (fraction, only when its weight is > 0): the fraction of the T steps at which the ego
  box (EGO_LENGTH_M x EGO_WIDTH_M, centred EGO_ORIGIN_TO_BOX_CENTRE_M ahead of the pose as in the
  collision metric, rotated by its heading) overlaps a valid
  GT agent box of that step (Stage 3 and the evaluation take the boxes from the keyframe's PDM
  scene: rl/scene_rewards.py).
- drivable and pdm (weights only here): the scene terms of rl/scene_rewards.py (drivable-area
  violation, 1 - PDMS), computed by the PDM scorer and added by `scene_rewards.full_reward`.

The smoothness terms (jerk, curvature, yaw_rate, reverse) read every plan pose, `valid` or not:
they judge the plan, not its match to the log.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch

from ..constants import EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M, EGO_WIDTH_M, NAVSIM_FUTURE_STEPS

__all__ = ["CURVATURE_MIN_STEP_M", "TERMS", "RewardConfig", "oriented_boxes_overlap", "reward", "reward_terms"]

# Curvature divides the heading change of a step by its length, floored at this (metres).
CURVATURE_MIN_STEP_M = 0.5
# Term names in the order they are computed; "collision" is only returned when its weight is > 0.
TERMS = ("l2", "jerk", "curvature", "yaw_rate", "reverse", "collision")


@dataclass(frozen=True)
class RewardConfig:
    """Weights of the offline reward r = -(sum_k w_k * term_k), every term >= 0 (0 = perfect).

    Units of each term in the module docstring; a weight of 0 switches its term off in the total
    (it is still returned, except collision, which is only computed when its weight is > 0).
    """

    l2: float = 1.0  # mean L2 to the GT over the valid poses among the first `horizon_l2` (m)
    jerk: float = 0.05  # mean |third difference of position| / dt^3, origin prepended (m/s^3)
    curvature: float = 0.5  # mean |heading change| / max(step length, CURVATURE_MIN_STEP_M) (1/m)
    yaw_rate: float = 0.5  # mean |wrapped heading change| / dt, heading 0 prepended (rad/s)
    reverse: float = 2.0  # sum over steps of the distance driven backwards along the previous heading (m)
    collision: float = 0.0  # fraction of steps where the ego box overlaps a GT agent box; off by default
    drivable: float = 0.0  # fraction of simulated states off the drivable area (rl/scene_rewards.py); off by default
    pdm: float = 0.0  # 1 - PDMS (NAVSIM v1) of the plan (rl/scene_rewards.py); off by default
    dt: float = 0.5  # seconds between poses (nuScenes / NAVSIM keyframes at 2 Hz)
    horizon_l2: int = NAVSIM_FUTURE_STEPS  # poses the l2 term reads (all of them when T is smaller)

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name in ("dt", "horizon_l2"):
                continue
            w = getattr(self, f.name)
            if not (math.isfinite(w) and w >= 0):
                raise ValueError(f"RewardConfig.{f.name}={w!r} must be a finite weight >= 0")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"RewardConfig.dt={self.dt!r} must be a finite number of seconds > 0")
        if self.horizon_l2 < 1:
            raise ValueError(f"RewardConfig.horizon_l2={self.horizon_l2!r} must be >= 1")

    def uses_scene(self) -> bool:
        """Whether a term needs the scene (agents or map): collision, drivable or pdm weighted > 0."""
        return self.collision > 0 or self.drivable > 0 or self.pdm > 0

    def weights(self) -> dict[str, float]:
        """{term: weight} for the terms `reward` sums (collision only when its weight is > 0).

        The scene terms drivable / pdm are not among them: rl/scene_rewards.py adds them.
        """
        names = TERMS if self.collision > 0 else TERMS[:-1]
        return {k: float(getattr(self, k)) for k in names}


def _wrap(a: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to [-pi, pi) (as frames.wrap_angle, for tensors)."""
    return torch.remainder(a + math.pi, 2.0 * math.pi) - math.pi


def oriented_boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Whether oriented rectangles overlap (touching counts), by the separating axis theorem.

    a, b: (..., 5) (x, y, length, width, yaw), broadcastable to each other; length along the yaw
    direction. Returns bool (broadcast shape of a[..., 0] and b[..., 0]).

    Written in torch rather than with shapely: shapely tests one polygon pair per Python call,
    far too slow for the B * G * T * A tests of every training step; this is a few broadcast ops.
    Two rectangles are disjoint iff one of their 4 edge normals separates them: along axis u the
    centre distance |(c_b - c_a) . u| exceeds the sum of their half-extents (L/2)|e_l . u| + (W/2)|e_w . u|.
    """
    def axes(box: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        c, s = torch.cos(box[..., 4]), torch.sin(box[..., 4])
        return torch.stack([c, s], -1), torch.stack([-s, c], -1)  # (..., 2) length / width directions

    def half_extent(box: torch.Tensor, el: torch.Tensor, ew: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return 0.5 * box[..., 2] * (el * u).sum(-1).abs() + 0.5 * box[..., 3] * (ew * u).sum(-1).abs()

    al, aw = axes(a)
    bl, bw = axes(b)
    d = b[..., :2] - a[..., :2]  # (..., 2)
    separated = None
    for u in (al, aw, bl, bw):
        sep = (d * u).sum(-1).abs() > half_extent(a, al, aw, u) + half_extent(b, bl, bw, u)
        separated = sep if separated is None else separated | sep
    return ~separated


def _check_inputs(plans: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> None:
    if plans.ndim < 2 or plans.shape[-1] != 3:
        raise ValueError(f"plans shape {tuple(plans.shape)}: expected (..., T, 3) (x, y, heading)")
    t = plans.shape[-2]
    if t < 3:
        raise ValueError(f"plans have T={t} poses: the jerk term needs at least 3")
    if gt.ndim < 2 or gt.shape[-2:] != (t, 3):
        raise ValueError(f"gt shape {tuple(gt.shape)}: expected (..., {t}, 3) like plans {tuple(plans.shape)}")
    if valid.dtype != torch.bool or valid.ndim < 1 or valid.shape[-1] != t:
        raise ValueError(f"valid {valid.dtype} {tuple(valid.shape)}: expected a bool (..., {t}) mask")
    try:
        torch.broadcast_shapes(gt.shape[:-1], plans.shape[:-1])
        torch.broadcast_shapes(valid.shape, plans.shape[:-1])
    except RuntimeError:
        raise ValueError(f"gt {tuple(gt.shape)} / valid {tuple(valid.shape)} do not broadcast to plans "
                         f"{tuple(plans.shape)}: expected e.g. (B, 1, T, 3) / (B, 1, T) for (B, G, T, 3)") from None
    finite = torch.isfinite(plans).flatten(-2).all(-1)  # (...)
    if not bool(finite.all()):
        raise ValueError(f"{int((~finite).sum())} of {finite.numel()} plans are not finite (NaN or inf poses)")


def _collision(plans: torch.Tensor, agent_boxes: torch.Tensor, agent_valid: torch.Tensor) -> torch.Tensor:
    """Fraction of the T steps where the ego box overlaps a valid agent box: (..., T, 3) -> (...)."""
    t = plans.shape[-2]
    if agent_boxes.ndim < 3 or agent_boxes.shape[-1] != 5 or agent_boxes.shape[-3] != t:
        raise ValueError(f"agent_boxes shape {tuple(agent_boxes.shape)}: expected (..., {t}, A, 5) "
                         "(x, y, length, width, yaw)")
    if agent_valid.dtype != torch.bool or agent_valid.shape != agent_boxes.shape[:-1]:
        raise ValueError(f"agent_valid {agent_valid.dtype} {tuple(agent_valid.shape)}: expected a bool mask "
                         f"shaped like agent_boxes[..., 0] {tuple(agent_boxes.shape[:-1])}")
    size = plans.new_tensor([EGO_LENGTH_M, EGO_WIDTH_M]).expand(*plans.shape[:-1], 2)
    heading = plans[..., 2:3]
    # the box centre sits EGO_ORIGIN_TO_BOX_CENTRE_M ahead of the pose origin, as in the collision metric
    centre = plans[..., :2] + EGO_ORIGIN_TO_BOX_CENTRE_M * torch.cat([torch.cos(heading), torch.sin(heading)], -1)
    ego = torch.cat([centre, size, heading], -1)  # (..., T, 5)
    hit = oriented_boxes_overlap(ego.unsqueeze(-2), agent_boxes.to(plans.dtype)) & agent_valid  # (..., T, A)
    return hit.any(-1).to(plans.dtype).mean(-1)


def reward_terms(plans: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, cfg: RewardConfig,
                 agent_boxes: torch.Tensor | None = None,
                 agent_valid: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """The reward terms (module docstring), each >= 0 and shaped plans.shape[:-2].

    plans (..., T, 3), gt (..., T, 3) broadcastable to plans, valid (..., T) bool broadcastable
    to plans.shape[:-1]. agent_boxes (..., T, A, 5) (x, y, length, width, yaw) and agent_valid
    (..., T, A) bool, same frame, broadcastable to plans: only read (and then required) when
    cfg.collision > 0. Keys: TERMS, "collision" only when cfg.collision > 0.
    """
    _check_inputs(plans, gt, valid)
    gt = gt.to(plans.dtype)
    xy, h = plans[..., :2], plans[..., 2]  # (..., T, 2), (..., T)
    batch = plans.shape[:-2]

    h_l2 = min(cfg.horizon_l2, plans.shape[-2])
    err = torch.linalg.vector_norm(xy[..., :h_l2, :] - gt[..., :h_l2, :2], dim=-1)  # (..., H)
    m = torch.broadcast_to(valid, plans.shape[:-1])[..., :h_l2].to(plans.dtype)
    l2 = (err * m).sum(-1) / m.sum(-1).clamp(min=1.0)

    p = torch.cat([xy.new_zeros(*batch, 1, 2), xy], -2)  # (..., T+1, 2) origin prepended
    hh = torch.cat([h.new_zeros(*batch, 1), h], -1)  # (..., T+1) heading 0 prepended
    d3 = p[..., 3:, :] - 3 * p[..., 2:-1, :] + 3 * p[..., 1:-2, :] - p[..., :-3, :]  # (..., T-2, 2)
    jerk = torch.linalg.vector_norm(d3, dim=-1).mean(-1) / cfg.dt**3

    step = p[..., 1:, :] - p[..., :-1, :]  # (..., T, 2)
    dh = _wrap(hh[..., 1:] - hh[..., :-1]).abs()  # (..., T)
    curvature = (dh / torch.linalg.vector_norm(step, dim=-1).clamp(min=CURVATURE_MIN_STEP_M)).mean(-1)
    yaw_rate = dh.mean(-1) / cfg.dt

    forward = step[..., 0] * torch.cos(hh[..., :-1]) + step[..., 1] * torch.sin(hh[..., :-1])  # (..., T)
    reverse = torch.relu(-forward).sum(-1)

    terms = {"l2": l2, "jerk": jerk, "curvature": curvature, "yaw_rate": yaw_rate, "reverse": reverse}
    if cfg.collision > 0:
        if agent_boxes is None or agent_valid is None:
            raise ValueError(f"RewardConfig.collision={cfg.collision} > 0 needs agent_boxes and agent_valid")
        terms["collision"] = _collision(plans, agent_boxes, agent_valid).expand(batch)
    return {k: v.expand(batch) for k, v in terms.items()}


def reward(plans: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor, cfg: RewardConfig,
           agent_boxes: torch.Tensor | None = None,
           agent_valid: torch.Tensor | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Total reward -(sum_k w_k term_k) (plans.shape[:-2]) and the terms of `reward_terms`."""
    terms = reward_terms(plans, gt, valid, cfg, agent_boxes=agent_boxes, agent_valid=agent_valid)
    total = -sum(w * terms[k] for k, w in cfg.weights().items())
    return total, terms
