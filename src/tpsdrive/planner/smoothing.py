"""The deterministic policy's optional output smoothing: the plan projected onto low-degree polynomials in time.

    smoothed = polynomial_projection(poses, dt=0.5, degree=3)   # (B, T, 3) -> (B, T, 3)

Why. A plan of T = 8 waypoints denoised from cached, teacher-free conditions carries waypoint-to-waypoint
wiggle that no driver makes. The PDM tracker follows it, so the simulated acceleration, jerk and yaw
rate inherit it, and NAVSIM v2's extended comfort (EC: the simulated states of the plan at t against those
of the plan made 0.5 s earlier, `eval/pdm/comfort.py`) fails even when consecutive plans agree on where
they go. Least squares onto x(t), y(t) = sum_{k=1..degree} a_k t^k (through the ego at t = 0) keeps
the plan's course and drops the wiggle; "cubic" is constant jerk, the class of a smooth manoeuvre
over 4 s. Measured on the demo's TPS-Drive* (synthetic_val, world 0; README "EC: the plan's wiggle"):
EC 32.8 -> 64.1 %, EPDMS 49.3 -> 53.5, L2 0.668 -> 0.667 m.

Frames: poses are (x, y, heading) in the ego frame at t (x forward, y left, heading from +x), waypoint
k at time (k + 1) dt. The heading is the direction of the fitted velocity where the fitted speed is
at least `min_speed_mps`; below it (a stop, where a velocity's direction is noise) the planned heading
is kept. numpy's least squares would do; this is torch so the policy stays on its device and batch.
"""

from __future__ import annotations

import torch

__all__ = ["POLICY_SMOOTHINGS", "SMOOTHING_DEGREES", "polynomial_projection"]

SMOOTHING_DEGREES = {"cubic": 3, "quadratic": 2}
POLICY_SMOOTHINGS = ("none", *SMOOTHING_DEGREES)


def polynomial_projection(poses: torch.Tensor, dt: float, degree: int, min_speed_mps: float = 0.5) -> torch.Tensor:
    """(B, T, 3) poses -> (B, T, 3): x(t), y(t) replaced by their least-squares polynomial of `degree`
    through the origin, the heading by the fitted velocity's direction (module docstring)."""
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"polynomial_projection: poses must be (B, T, 3), got {tuple(poses.shape)}")
    t_steps = poses.shape[1]
    if not 1 <= degree <= t_steps:
        raise ValueError(f"polynomial_projection: degree={degree} must lie in [1, T={t_steps}]")
    p = poses.double()
    t = dt * torch.arange(1, t_steps + 1, dtype=torch.float64, device=poses.device)  # (T,)
    powers = torch.arange(1, degree + 1, dtype=torch.float64, device=poses.device)  # (D,)
    basis = t[:, None] ** powers  # (T, D): t^1 .. t^D
    d_basis = powers * t[:, None] ** (powers - 1)  # (T, D): d/dt
    coef = torch.linalg.pinv(basis) @ p[..., :2]  # (B, D, 2)
    xy = basis @ coef  # (B, T, 2)
    vel = d_basis @ coef  # (B, T, 2)
    heading = torch.where(vel.norm(dim=-1) >= min_speed_mps, torch.atan2(vel[..., 1], vel[..., 0]), p[..., 2])
    return torch.cat([xy, heading[..., None]], -1).to(poses.dtype)
