"""Kinematic roll-outs of the ego state: constant velocity, and constant velocity + yaw rate (exact arc).

    xy = constant_velocity_batch(velocity, steps)                     (..., 2) -> (..., steps, 2)
    xy = constant_velocity_yaw_rate_batch(velocity, yaw_rate, steps)  (..., 2), (...,) -> (..., steps, 2)

Ego frame at t (x forward, y left), metres; waypoints at dt, 2 dt, ... (`waypoint_times`). One
definition for the two users that must agree: the constant-velocity baselines (eval/baselines.py) and
the planner's ego-status prior (planner/prior.py).
"""

from __future__ import annotations

import numpy as np

from ..constants import KEYFRAME_DT_S, NUSCENES_FUTURE_STEPS

YAW_RATE_EPS = 1e-6  # rad/s: below this |yaw rate| the arc is replaced by a straight line


def waypoint_times(steps: int = NUSCENES_FUTURE_STEPS, dt: float = KEYFRAME_DT_S) -> np.ndarray:
    """(steps,) times of the future waypoints, seconds: dt, 2 dt, ..."""
    return dt * np.arange(1, steps + 1, dtype=np.float64)


def _as_arrays(velocity, yaw_rate) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(velocity, dtype=np.float64)
    w = np.asarray(yaw_rate, dtype=np.float64)
    if v.shape[-1] != 2:
        raise ValueError(f"velocity must end in 2 (vx, vy), got shape {v.shape}")
    if w.shape != v.shape[:-1]:
        raise ValueError(f"yaw_rate shape {w.shape} does not match velocity batch shape {v.shape[:-1]}")
    return v, w


def constant_velocity_batch(velocity, steps: int = NUSCENES_FUTURE_STEPS,
                            dt: float = KEYFRAME_DT_S) -> np.ndarray:
    """(..., 2) ego-frame velocities -> (..., steps, 2) waypoints p(t) = v t."""
    v = np.asarray(velocity, dtype=np.float64)
    if v.shape[-1] != 2:
        raise ValueError(f"velocity must end in 2 (vx, vy), got shape {v.shape}")
    t = waypoint_times(steps, dt)
    return v[..., None, :] * t[:, None]


def constant_velocity_yaw_rate_batch(velocity, yaw_rate, steps: int = NUSCENES_FUTURE_STEPS,
                                     dt: float = KEYFRAME_DT_S, eps: float = YAW_RATE_EPS) -> np.ndarray:
    """(..., 2) velocities and (...,) yaw rates -> (..., steps, 2) waypoints.

    The velocity vector keeps its length and turns at rate w: v(t) = R(w t) v0, so
    p(t) = ∫0^t R(w s) v0 ds = [sin(w t)/w, -(1 - cos(w t))/w; (1 - cos(w t))/w, sin(w t)/w] v0.
    Entries with |w| < eps use the straight line p(t) = v0 t.
    """
    v, w = _as_arrays(velocity, yaw_rate)
    t = waypoint_times(steps, dt)  # (T,)
    straight = np.abs(w) < eps
    w_safe = np.where(straight, 1.0, w)[..., None]  # (..., 1)
    wt = w_safe * t  # (..., T)
    a = np.sin(wt) / w_safe  # ∫ cos
    b = (1.0 - np.cos(wt)) / w_safe  # ∫ sin
    vx, vy = v[..., 0:1], v[..., 1:2]
    x = a * vx - b * vy
    y = b * vx + a * vy
    arc = np.stack([x, y], axis=-1)
    line = v[..., None, :] * t[:, None]
    return np.where(straight[..., None, None], line, arc)
