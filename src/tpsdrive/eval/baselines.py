"""Open-loop planning baselines for the nuScenes L2 / CR metrics (docs/metrics.md §1).

Every baseline outputs ``NUSCENES_FUTURE_STEPS`` (x, y) waypoints at ``KEYFRAME_DT_S`` spacing in
the current ego frame, from the ego kinematics at the keyframe only (and, for the MLP, the
navigation command) — never from the GT future. ``expert`` is the exception on purpose: it returns
the GT trajectory and serves as the metric's reference point (L2 = 0, CR = 0 by construction).

- ``constant_velocity``: straight line at the current ego-frame velocity.
- ``constant_velocity_yaw_rate``: constant speed and yaw rate (the velocity vector turns at the
  yaw rate), integrated exactly along the arc; straight when |yaw_rate| < ``planner.kinematic.YAW_RATE_EPS``.
- ``EgoStatusMLP``: the "ego status" MLP baseline (AD-MLP style), features
  [vx, vy, ax, ay, yaw_rate, one-hot command (3)] -> 6 × (x, y).

As agents (eval/agent.py, scored by eval/score.py like TPS-Drive), each plans 8 poses (4 s, so that
PDM scoring gets the full horizon), the headings of the model baselines from consecutive waypoints
(``heading_from_waypoints``: 0 below 1 m of displacement), the expert's logged:
``ConstantVelocityAgent(yaw_rate=False | True)``, ``EgoStatusMLPAgent.fitted(train_reader)``,
``ExpertAgent()`` (privileged: it reads the targets). ``BASELINES`` names them in the tables' order.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from tpsdrive.constants import COMMANDS, NAVSIM_FUTURE_STEPS, NUSCENES_FUTURE_STEPS
from tpsdrive.planner.kinematic import constant_velocity_batch, constant_velocity_yaw_rate_batch
from tpsdrive.types import EgoKinematics, Sample, Targets

from .agent import Agent, AgentOutput
from .planning import heading_from_waypoints

N_FEATURES = 5 + len(COMMANDS)
BASELINES = ("Constant velocity", "Constant velocity + yaw rate", "Ego status MLP", "Human (expert)")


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


def with_heading(xy: np.ndarray) -> np.ndarray:
    """(N, T, 2) waypoints -> (N, T, 3) poses, headings from consecutive waypoints (`heading_from_waypoints`)."""
    return np.concatenate([xy, heading_from_waypoints(xy)[..., None]], axis=-1)


def _outputs(samples: Sequence[Sample], poses: np.ndarray) -> list[AgentOutput]:
    return [AgentOutput(s.token, p) for s, p in zip(samples, poses)]


class ConstantVelocityAgent(Agent):
    """Constant velocity (``yaw_rate=False``) or constant velocity + yaw rate, 8 poses."""

    def __init__(self, yaw_rate: bool = False) -> None:
        self.yaw_rate = yaw_rate
        self.name = BASELINES[1] if yaw_rate else BASELINES[0]

    def plan(self, samples, targets=None) -> list[AgentOutput]:
        if not samples:
            return []
        v = np.stack([np.asarray(s.kinematics.velocity, np.float64) for s in samples])
        if self.yaw_rate:
            w = np.array([float(s.kinematics.yaw_rate) for s in samples])
            xy = constant_velocity_yaw_rate_batch(v, w, steps=NAVSIM_FUTURE_STEPS)
        else:
            xy = constant_velocity_batch(v, steps=NAVSIM_FUTURE_STEPS)
        return _outputs(samples, with_heading(xy))


class EgoStatusMLPAgent(Agent):
    """The ego-status MLP, 8 waypoints, fitted on a train split's keyframes with a full 4 s future."""

    name = BASELINES[2]

    def __init__(self, mlp: EgoStatusMLP) -> None:
        if mlp.net is None:
            raise ValueError("EgoStatusMLPAgent needs a fitted EgoStatusMLP (EgoStatusMLPAgent.fitted)")
        self.mlp = mlp

    @classmethod
    def fitted(cls, train_reader, steps: int = 500, seed: int = 0) -> EgoStatusMLPAgent:
        """Fit on every keyframe of `train_reader` whose 8 future poses are valid (GT reads, no BEV)."""
        feats, gt = [], []
        for i in range(len(train_reader)):
            sample, targets = train_reader[i]
            if targets.trajectory.valid[:NAVSIM_FUTURE_STEPS].all():
                feats.append(ego_features(sample))
                gt.append(np.asarray(targets.trajectory.poses[:NAVSIM_FUTURE_STEPS, :2], np.float64))
        if not feats:
            raise ValueError(f"split {getattr(train_reader, 'split', '?')!r} has no keyframe with a full 4 s future "
                             "to fit the ego-status MLP on")
        mlp = EgoStatusMLP(steps_out=NAVSIM_FUTURE_STEPS)
        mlp.fit(np.stack(feats), np.stack(gt), steps=steps, seed=seed)
        return cls(mlp)

    def plan(self, samples, targets=None) -> list[AgentOutput]:
        if not samples:
            return []
        return _outputs(samples, with_heading(self.mlp.predict(ego_features_batch(samples))))


class ExpertAgent(Agent):
    """The logged human trajectory (privileged: the metric's reference point, L2 = 0 by construction)."""

    name = BASELINES[3]
    requires_targets = True

    def plan(self, samples, targets=None) -> list[AgentOutput]:
        if targets is None:
            raise ValueError("ExpertAgent.plan needs the targets (it replays the logged trajectory)")
        return [AgentOutput(s.token, np.array(t.trajectory.poses[:NAVSIM_FUTURE_STEPS], dtype=np.float64))
                for s, t in zip(samples, targets)]
