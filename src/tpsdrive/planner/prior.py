"""The ego-status prior trajectory a planner with `prior="cv_yaw_rate"` / `"ego_mlp"` denoises the residual to.

    prior = cv_yaw_rate_prior(ego, horizon)        ego (B, 5) vx, vy, ax, ay, yaw rate -> (B, T, 3)
    residual = to_residual(poses, prior)            (B, T, 3) -> (B, T, 3)
    poses = from_residual(residual, prior)          the exact inverse (headings wrapped to [-pi, pi))

    mlp = EgoPriorMLP(ego_dim, num_commands, horizon, hidden)            "ego_mlp": a learned prior
    mlp.fit(ego_normalised, command, poses, valid, steps)                 full-batch Adam, then frozen
    prior = mlp(ego_normalised, command)                                  (B, T, 3)

    lin = ConditionPrior(cond_dim, num_commands, horizon)                "condition": no ego status
    lin.fit(pooled, command, poses, valid)                                ridge, lambda by blocked CV
    prior = lin(pooled, command)                                          pooled (B, D) = pool_condition(f_t, ...)

Positions are the constant-velocity + yaw-rate baseline's (`planner.kinematic.
constant_velocity_yaw_rate_batch`: the velocity vector keeps its length and turns at the yaw
rate, integrated exactly along the arc), one function for both, so the planner's prior and the
baseline it is compared with cannot disagree; the heading of pose k is yaw_rate * k dt (the ego
frame at t has heading 0). Ego frame at t, metres / radians, poses 0.5 s apart.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from ..constants import KEYFRAME_DT_S
from .kinematic import constant_velocity_yaw_rate_batch, waypoint_times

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


class EgoPriorMLP(nn.Module):
    """The learned ego-status prior of `prior="ego_mlp"`: (B, ego_dim) standardised kinematics and the
    (B,) navigation command -> (B, T, 3) prior poses (ego frame, m / rad).

    It is the ego-status MLP baseline's model (eval/baselines.py `EgoStatusMLP`: the same inputs, a
    2-layer ReLU MLP, full-batch Adam on the training split; here with the heading as a third output
    and the padding poses past a scene's end left out), so the planner built on it starts from that
    baseline's plan and its denoiser learns what the scene adds. It predicts the poses themselves:
    a correction to the CV + yaw-rate rollout was measured worse on both demo worlds (train-fitted,
    val L2 1.65 / 0.35 m against 0.89 / 0.30 m on worlds 0 / 1: the rollout's curls at high yaw rate
    are a heavy-tailed target). `fit` trains it once before the planner (the denoiser's normaliser
    is fitted on the residuals to it) and freezes it: the planner's losses never move it
    (`DiffusionPlanner.prior` evaluates it without gradients).
    """

    def __init__(self, ego_dim: int, num_commands: int, horizon: int, hidden: int, layers: int = 2) -> None:
        super().__init__()
        self.num_commands, self.horizon = num_commands, horizon
        mods: list[nn.Module] = []
        width = ego_dim + num_commands
        for _ in range(layers):
            mods += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        mods.append(nn.Linear(width, horizon * 3))
        self.net = nn.Sequential(*mods)
        nn.init.zeros_(self.net[-1].weight)  # an unfitted prior plans standing still
        nn.init.zeros_(self.net[-1].bias)

    def features(self, ego_normalised: torch.Tensor, command: torch.Tensor | None) -> torch.Tensor:
        """(B, ego_dim) [+ (B,) command ids] -> (B, ego_dim + num_commands) network input."""
        if not self.num_commands:
            return ego_normalised
        one_hot = nn.functional.one_hot(command.long(), self.num_commands).to(ego_normalised.dtype)
        return torch.cat([ego_normalised, one_hot], -1)

    def forward(self, ego_normalised: torch.Tensor, command: torch.Tensor | None) -> torch.Tensor:
        """(B, ego_dim), (B,) -> (B, T, 3) prior poses, headings wrapped to [-pi, pi)."""
        out = self.net(self.features(ego_normalised, command)).view(-1, self.horizon, 3)
        return torch.cat([out[..., :2], _wrap(out[..., 2:])], -1)

    def fit(self, ego_normalised: torch.Tensor, command: torch.Tensor | None, poses: torch.Tensor,
            valid: torch.Tensor | None, steps: int, lr: float = 1e-2, seed: int = 0) -> list[float]:
        """Full-batch Adam on the MSE of (x, y, heading) over the valid poses (N, T) of (N, T, 3) `poses`
        (the heading error wrapped); re-initialised from `seed` (the caller's RNG is left untouched),
        then frozen. Returns the loss per step."""
        target = poses.float()  # (N, T, 3)
        weight = torch.ones(target.shape[:2]) if valid is None else valid.float()  # (N, T)
        weight = weight[..., None] / weight.sum().clamp_min(1.0) / 3
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            for layer in self.net:
                if isinstance(layer, nn.Linear):
                    layer.reset_parameters()
        self.requires_grad_(True)
        x = self.features(ego_normalised.float(), command).detach()
        opt = torch.optim.Adam(self.parameters(), lr=lr)
        losses = []
        with torch.enable_grad():
            for _ in range(steps):
                opt.zero_grad()
                err = to_residual(self.net(x).view_as(target), target)  # heading difference wrapped
                loss = (err.square() * weight).sum()
                loss.backward()
                opt.step()
                losses.append(float(loss.detach()))
        self.zero_grad(set_to_none=True)  # a stale .grad would let the planner's optimiser step the prior
        self.requires_grad_(False)
        return losses


def pool_condition(cond: torch.Tensor, pooled: torch.Tensor) -> torch.Tensor:
    """(B, S, D) f_t and (B, S) bool, True = a state to pool -> (B, D) float32 mean of those states."""
    w = pooled.to(cond.device, torch.float32)[..., None]  # (B, S, 1)
    return (cond.float() * w).sum(1) / w.sum(1).clamp_min(1.0)


RIDGE_LAMBDAS = (1e-2, 1e-1, 1.0, 10.0, 100.0, 1000.0)  # the grid the cross-validation picks from


class ConditionPrior(nn.Module):
    """The prior of `prior="condition"`: a linear map of the pooled condition, so a planner WITHOUT ego status
    starts from the plan its own f_t predicts linearly and the denoiser learns the rest.

        phi = [(pool(f_t) - mu) / sigma, one_hot(command), 1]        (B, D + C + 1)
        prior = phi W, reshaped (B, T, 3)                               ego frame at t, m / rad

    pool(f_t) is the mean of the scene and action states (`DiffusionPlanner.condition_features`), or with
    `prior_pool="scene_action_world"` that mean and the mean of the world states side by side (D = 2 x
    cond_dim). Why a linear readout: on the learn preset's world 0 (the CAN-bus
    model, 512 decoded training conditions, the last fifth held out) a ridge from this pool predicted the
    0.5 / 1 / 1.5 s waypoints to 0.10 / 0.27 / 0.54 m, where the diffusion planner trained on the same
    conditions planned val to 0.26 / 0.56 / 0.94 m (constant velocity 0.12 / 0.49 / 1.06): the denoiser,
    not its condition, loses the short horizons (README, *Does it learn?*). W is fitted in closed form by
    `fit` (ridge per output, the intercept unpenalised; torch / numpy have no ridge with a validation
    grid and scikit-learn is not a dependency) once, on the training conditions, and frozen: no ego
    status enters, only f_t and the command the planner reads anyway. Zero W (unfitted) plans standing
    still, so the planner denoises the poses themselves until the fit.
    """

    def __init__(self, cond_dim: int, num_commands: int, horizon: int) -> None:
        super().__init__()
        self.num_commands, self.horizon = num_commands, horizon
        self.register_buffer("feature_mean", torch.zeros(cond_dim))
        self.register_buffer("feature_std", torch.ones(cond_dim))
        self.register_buffer("weight", torch.zeros(cond_dim + num_commands + 1, horizon * 3))

    def features(self, pooled: torch.Tensor, command: torch.Tensor | None) -> torch.Tensor:
        """(B, D) pooled f_t [+ (B,) command ids] -> (B, D + C + 1) phi (float32)."""
        x = (pooled.float() - self.feature_mean) / self.feature_std
        parts = [x]
        if self.num_commands:
            if command is None:
                raise ValueError(f"the condition prior reads the command (num_commands={self.num_commands}): pass (B,)")
            parts.append(nn.functional.one_hot(torch.as_tensor(command).long().to(x.device), self.num_commands).float())
        parts.append(x.new_ones(x.shape[0], 1))
        return torch.cat(parts, -1)

    def forward(self, pooled: torch.Tensor, command: torch.Tensor | None) -> torch.Tensor:
        """(B, D), (B,) -> (B, T, 3) prior poses, headings wrapped to [-pi, pi)."""
        out = (self.features(pooled, command) @ self.weight).view(-1, self.horizon, 3)
        return torch.cat([out[..., :2], _wrap(out[..., 2:])], -1)

    @torch.no_grad()
    def fit(self, pooled: torch.Tensor, command: torch.Tensor | None, poses: torch.Tensor,
            valid: torch.Tensor | None, lambdas: tuple[float, ...] = RIDGE_LAMBDAS, folds: int = 5) -> dict:
        """Ridge of the (N, T, 3) training poses on phi of the (N, D) pooled conditions: one solve per pose t on
        the rows valid there, lambda shared and chosen by `folds`-fold cross-validation over contiguous blocks of
        the rows (consecutive keyframes of a scene are near-duplicates, so random folds would leak). Sets the
        buffers; returns {"lambda", "cv_l2_m": [T] mean position error of the chosen lambda, "n"}."""
        n = pooled.shape[0]
        if n < 2 * folds:
            raise ValueError(f"the condition prior needs at least {2 * folds} training conditions, got {n}")
        x = pooled.double()
        self.feature_mean.copy_(x.mean(0).float())
        self.feature_std.copy_(x.std(0, unbiased=False).clamp_min(1e-6).float())
        phi = self.features(pooled, command).double().cpu().numpy()  # (N, F)
        y = poses.double().cpu().numpy()  # (N, T, 3)
        ok = np.ones(y.shape[:2], bool) if valid is None else valid.bool().cpu().numpy()
        penalty = np.ones(phi.shape[1])
        penalty[-1] = 0.0  # the intercept
        block = np.arange(n) * folds // n  # (N,) fold of each row, contiguous

        def solve(rows: np.ndarray, lam: float) -> np.ndarray:  # -> (F, T, 3)
            w = np.zeros((phi.shape[1], self.horizon, 3))
            for t in range(self.horizon):
                r = rows & ok[:, t]
                a = phi[r].T @ phi[r] + lam * np.diag(penalty)
                w[:, t] = np.linalg.lstsq(a, phi[r].T @ y[r, t], rcond=None)[0]
            return w

        errs = {}
        for lam in lambdas:
            err, cnt = np.zeros(self.horizon), np.zeros(self.horizon)
            for f in range(folds):
                held = block == f
                pred = np.einsum("nf,ftc->ntc", phi[held], solve(~held, lam))
                d = np.linalg.norm(pred[..., :2] - y[held, :, :2], axis=-1) * ok[held]  # (n_f, T)
                err, cnt = err + d.sum(0), cnt + ok[held].sum(0)
            errs[lam] = err / np.maximum(cnt, 1)
        best = min(lambdas, key=lambda lam: float(errs[lam].mean()))
        w = solve(np.ones(n, bool), best).reshape(phi.shape[1], -1)
        self.weight.copy_(torch.from_numpy(w).float())
        return {"lambda": best, "cv_l2_m": [round(float(e), 4) for e in errs[best]], "n": n}
