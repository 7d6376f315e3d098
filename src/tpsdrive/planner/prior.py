"""The ego-status prior trajectory a planner with `prior="cv_yaw_rate"` denoises the residual to.

    prior = cv_yaw_rate_prior(ego, horizon)        ego (B, 5) vx, vy, ax, ay, yaw rate -> (B, T, 3)
    residual = to_residual(poses, prior)            (B, T, 3) -> (B, T, 3)
    poses = from_residual(residual, prior)          the exact inverse (headings wrapped to [-pi, pi))

Positions are the constant-velocity + yaw-rate baseline's (`eval.baselines.
constant_velocity_yaw_rate_batch`: the velocity vector keeps its length and turns at the yaw
rate, integrated exactly along the arc), one function for both, so the planner's prior and the
baseline it is compared with cannot disagree; the heading of pose k is yaw_rate * k dt (the ego
frame at t has heading 0). Ego frame at t, metres / radians, poses 0.5 s apart.
"""

from __future__ import annotations

import torch

from ..constants import KEYFRAME_DT_S
from ..eval.baselines import constant_velocity_yaw_rate_batch, waypoint_times

EGO_VX, EGO_VY, EGO_YAW_RATE = 0, 1, 4  # columns of EgoKinematics.vector()


def cv_yaw_rate_prior(ego: torch.Tensor, horizon: int) -> torch.Tensor:
    """(B, 5) kinematics (vx, vy m/s, ax, ay m/s^2, yaw rate rad/s) -> (B, horizon, 3) prior poses."""
    e = ego.detach().double().cpu().numpy()
    xy = constant_velocity_yaw_rate_batch(e[:, [EGO_VX, EGO_VY]], e[:, EGO_YAW_RATE], steps=horizon)  # (B, T, 2)
    heading = e[:, EGO_YAW_RATE, None] * waypoint_times(horizon, KEYFRAME_DT_S)[None]  # (B, T)
    poses = torch.from_numpy(xy).to(ego.device, torch.float32)
    return torch.cat([poses, torch.from_numpy(heading).to(ego.device, torch.float32)[..., None]], -1)


def _wrap(a: torch.Tensor) -> torch.Tensor:
    """Angles wrapped to [-pi, pi) (frames.wrap_angle's rule, on tensors)."""
    return torch.remainder(a + torch.pi, 2 * torch.pi) - torch.pi


def to_residual(poses: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
    """(..., T, 3) poses - prior, the heading difference wrapped to [-pi, pi)."""
    d = poses - prior
    return torch.cat([d[..., :2], _wrap(d[..., 2:])], -1)


def from_residual(residual: torch.Tensor, prior: torch.Tensor) -> torch.Tensor:
    """Inverse of `to_residual`: (..., T, 3) prior + residual, heading wrapped to [-pi, pi)."""
    p = prior + residual
    return torch.cat([p[..., :2], _wrap(p[..., 2:])], -1)
