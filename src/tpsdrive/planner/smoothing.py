"""The plan's optional output smoothing (`policy_smoothing`): projected onto low-degree polynomials in time.

    smoothed = polynomial_projection(poses, dt=0.5, degree=3)   # (B, T, 3) -> (B, T, 3)

Why. A plan of T = 8 waypoints denoised from cached, teacher-free conditions carries waypoint-to-waypoint
wiggle that no driver makes. The PDM tracker follows it, so the simulated acceleration, jerk and yaw
rate inherit it, and NAVSIM v2's extended comfort (EC: the simulated states of the plan at t against those
of the plan made 0.5 s earlier, `eval/pdm/comfort.py`) fails even when consecutive plans agree on where
they go. Least squares onto x(t), y(t) = sum_{k=1..degree} a_k t^k (through the ego at t = 0) keeps
the plan's course and drops the wiggle; "cubic" is constant jerk, the class of a smooth manoeuvre
over 4 s. Measured (README, "The plan's wiggle and extended comfort"): on the demo's TPS-Drive* of
world 1, EC 7.8 -> 60.9 %, EPDMS 77.8 -> 84.1, L2 0.362 -> 0.347 m.

Frames: poses are (x, y, heading) in the ego frame at t (x forward, y left, heading from +x), waypoint
k at time (k + 1) dt. A polynomial cannot brake to a stop and stay there (it overshoots, then comes
back), so no waypoint may step back along the planned heading: it holds the previous waypoint. The
heading is kept as planned: it is a learned output, and replacing it by the fitted velocity's direction
cost drivable-area compliance on the demo's world 1 (DAC 95.3 -> 87.5 %) while the planned one kept it
(README). numpy's least squares would do; this is torch so the policy stays on its device and batch.
"""

from __future__ import annotations

import torch

__all__ = ["POLICY_SMOOTHINGS", "SMOOTHING_DEGREES", "polynomial_projection"]

SMOOTHING_DEGREES = {"cubic": 3, "quadratic": 2}
POLICY_SMOOTHINGS = ("none", *SMOOTHING_DEGREES)


def polynomial_projection(poses: torch.Tensor, dt: float, degree: int) -> torch.Tensor:
    """(B, T, 3) poses -> (B, T, 3): x(t), y(t) replaced by their least-squares polynomial of `degree`
    through the origin, never stepping back along the planned heading; the heading as planned
    (module docstring)."""
    if poses.ndim != 3 or poses.shape[-1] != 3:
        raise ValueError(f"polynomial_projection: poses must be (B, T, 3), got {tuple(poses.shape)}")
    t_steps = poses.shape[1]
    if not 1 <= degree <= t_steps:
        raise ValueError(f"polynomial_projection: degree={degree} must lie in [1, T={t_steps}]")
    p = poses.double()
    t = dt * torch.arange(1, t_steps + 1, dtype=torch.float64, device=poses.device)  # (T,)
    basis = t[:, None] ** torch.arange(1, degree + 1, dtype=torch.float64, device=poses.device)  # (T, D): t^1..t^D
    fitted = basis @ (torch.linalg.pinv(basis) @ p[..., :2])  # (B, T, 2)
    ahead = torch.stack([torch.cos(p[..., 2]), torch.sin(p[..., 2])], -1)  # (B, T, 2) planned heading
    # A polynomial cannot stop and stay: through a stop it overshoots and comes back. No waypoint may lie
    # behind the previous one along the planned heading (it holds the previous one instead).
    xy, prev = [], torch.zeros_like(fitted[:, 0])
    for k in range(t_steps):
        back = ((fitted[:, k] - prev) * ahead[:, k]).sum(-1) < 0  # (B,)
        prev = torch.where(back[:, None], prev, fitted[:, k])
        xy.append(prev)
    return torch.cat([torch.stack(xy, 1), p[..., 2:]], -1).to(poses.dtype)
