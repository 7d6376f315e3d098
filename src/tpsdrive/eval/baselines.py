"""Open-loop planning baselines for the nuScenes L2 / CR metrics (docs/metrics.md §1).

Every baseline outputs ``NUSCENES_FUTURE_STEPS`` (x, y) waypoints at ``KEYFRAME_DT_S`` spacing in
the current ego frame, from the ego kinematics at the keyframe only (and, for the MLP, the
navigation command) — never from the GT future. ``expert`` is the exception on purpose: it returns
the GT trajectory and serves as the metric's reference point (L2 = 0, CR = 0 by construction).

- ``constant_velocity``: straight line at the current ego-frame velocity.
- ``constant_velocity_yaw_rate``: constant speed and yaw rate (the velocity vector turns at the
  yaw rate), integrated exactly along the arc; straight when |yaw_rate| < ``YAW_RATE_EPS``.
- ``EgoStatusMLP``: the "ego status" MLP baseline (AD-MLP style), features
  [vx, vy, ax, ay, yaw_rate, one-hot command (3)] -> 6 × (x, y).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tpsdrive.constants import COMMANDS, KEYFRAME_DT_S, NUSCENES_FUTURE_STEPS
from tpsdrive.types import EgoKinematics, Sample, Targets

YAW_RATE_EPS = 1e-6  # rad/s: below this |yaw rate| the arc is replaced by a straight line
N_FEATURES = 5 + len(COMMANDS)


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


def constant_velocity(kin: EgoKinematics) -> np.ndarray:
    """(6, 2) straight-line waypoints at the current ego-frame velocity."""
    return constant_velocity_batch(kin.velocity)


def constant_velocity_yaw_rate(kin: EgoKinematics) -> np.ndarray:
    """(6, 2) waypoints at constant speed and yaw rate (exact arc; straight when |yaw_rate| < 1e-6)."""
    return constant_velocity_yaw_rate_batch(kin.velocity, np.float64(kin.yaw_rate))


def expert(targets: Targets) -> np.ndarray:
    """(6, 2) the GT future waypoints (the metric's reference; L2 = 0 by construction)."""
    return np.array(targets.trajectory.xy[:NUSCENES_FUTURE_STEPS], dtype=np.float64)


def kinematics_features(kin: EgoKinematics, command: int) -> np.ndarray:
    """(8,) [vx, vy, ax, ay, yaw_rate, one-hot command (3)]."""
    if not 0 <= int(command) < len(COMMANDS):
        raise ValueError(f"command={command}, expected an index into {COMMANDS}")
    one_hot = np.zeros(len(COMMANDS), np.float64)
    one_hot[int(command)] = 1.0
    return np.concatenate([np.asarray(kin.velocity, np.float64), np.asarray(kin.acceleration, np.float64),
                           [float(kin.yaw_rate)], one_hot])


def ego_features(sample: Sample) -> np.ndarray:
    """(8,) MLP features of one sample: its kinematics and navigation command."""
    return kinematics_features(sample.kinematics, sample.command)


def ego_features_batch(samples: Sequence[Sample]) -> np.ndarray:
    """(N, 8) features of several samples."""
    if not samples:
        return np.zeros((0, N_FEATURES), np.float64)
    return np.stack([ego_features(s) for s in samples])


class EgoStatusMLP:
    """Small MLP from ego status to 6 waypoints, trained full-batch with Adam.

    Features are standardised with the training set's mean / std (kept on the model); the output
    is the flattened (6, 2) trajectory in metres. Training is deterministic for a given seed
    (CPU, float64, seeded initialisation, full batch: no sampling order).
    """

    def __init__(self, hidden: int = 64, layers: int = 2, steps_out: int = NUSCENES_FUTURE_STEPS):
        if hidden < 1 or layers < 1:
            raise ValueError(f"hidden={hidden}, layers={layers}: both must be >= 1")
        self.hidden = hidden
        self.layers = layers
        self.steps_out = steps_out
        self.net = None
        self.mean: np.ndarray | None = None
        self.std: np.ndarray | None = None
        self.losses: list[float] = []

    def _build(self, seed: int):
        import torch

        gen_state = torch.random.get_rng_state()
        try:
            torch.manual_seed(seed)
            mods: list = []
            width = N_FEATURES
            for _ in range(self.layers):
                mods += [torch.nn.Linear(width, self.hidden), torch.nn.ReLU()]
                width = self.hidden
            mods.append(torch.nn.Linear(width, 2 * self.steps_out))
            net = torch.nn.Sequential(*mods).double()
        finally:
            torch.random.set_rng_state(gen_state)  # leave the caller's global RNG untouched
        return net

    @staticmethod
    def _check_features(features) -> np.ndarray:
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != N_FEATURES:
            raise ValueError(f"features must be (N, {N_FEATURES}), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError("features hold non-finite values")
        return x

    def fit(self, features, targets, steps: int = 500, lr: float = 1e-2, seed: int = 0) -> list[float]:
        """Full-batch Adam on the MSE over all 12 outputs; returns (and keeps) the loss per step."""
        import torch

        x = self._check_features(features)
        y = np.asarray(targets, dtype=np.float64)
        if y.shape != (len(x), self.steps_out, 2):
            raise ValueError(f"targets must be ({len(x)}, {self.steps_out}, 2), got {y.shape}")
        if len(x) == 0:
            raise ValueError("fit needs at least one sample")
        if steps < 1:
            raise ValueError(f"steps={steps}, expected >= 1")
        self.mean = x.mean(0)
        std = x.std(0)
        self.std = np.where(std > 1e-12, std, 1.0)  # constant features (e.g. an unused command) stay put
        self.net = self._build(seed)
        xt = torch.from_numpy((x - self.mean) / self.std)
        yt = torch.from_numpy(y.reshape(len(y), -1))
        opt = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.losses = []
        for _ in range(steps):
            opt.zero_grad()
            loss = torch.mean((self.net(xt) - yt) ** 2)
            loss.backward()
            opt.step()
            self.losses.append(float(loss.detach()))
        return self.losses

    def predict(self, features) -> np.ndarray:
        """(N, 8) features -> (N, 6, 2) waypoints; a single (8,) vector gives (6, 2)."""
        import torch

        if self.net is None:
            raise RuntimeError("EgoStatusMLP.predict called before fit")
        single = np.ndim(features) == 1
        x = self._check_features(np.atleast_2d(features))
        with torch.no_grad():
            out = self.net(torch.from_numpy((x - self.mean) / self.std)).numpy()
        out = out.reshape(len(x), self.steps_out, 2)
        return out[0] if single else out
