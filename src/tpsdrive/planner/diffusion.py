"""Conditional diffusion planner (paper Sec. 3.3 "Action Generation", Eq. 5): eps_theta(tau^k, k, f_t).

Trajectory. tau is `horizon` (8) poses (x, y, heading) at 0.5 s steps in the ego frame at
the current keyframe (x forward, y left; metres, radians). Inside the model each pose is the
feature (x, y, cos heading, sin heading) (F = 4): a heading that crosses +-pi (a U-turn, a
sharp turn at the end of the horizon) is continuous there, where the raw angle would jump
by 2 pi between two nearly identical poses. Features are min/max-normalised per (step,
feature) onto [-1, 1] (`TrajectoryNormalizer`); the output is always poses (B, T, 3) with
heading = atan2(sin, cos) in (-pi, pi].

Condition. f_t = [hidden states of the world tokens, of the scene span, of the action
prompt] of the VLM: `cond` (B, S, cond_dim) with `cond_mask` (B, S), True (or 1) where a
position holds a real hidden state and False (0) at padding, as Hugging Face attention masks.
Padded positions are zeroed and excluded from cross-attention, so their content never
reaches the output.

Ego status (`ego_dim` > 0, TPS-Drive*). The kinematics k_t (B, ego_dim) are standardised
with the mean / std fitted by `fit_normalizer` and embedded as one more memory token, so the
planner reads the speed as a number rather than only through the digits of the prompt.

Navigation command (`num_commands` > 0). The command id c (B,) long is embedded by a learned
table as one more memory token (after the ego token), so the planner is told where to go
rather than having to find the command among the prompt's hidden states.

Network (`DenoisingTransformer`).

    tokens = in_proj(tau^k) + pos_emb + time_mlp(sinusoid(k))        (B, T, d_model)
    memory = cond_proj(LayerNorm(f_t))                                (B, S, d_model)
             [, ego_mlp((k_t - mean) / std)]                          (B, S + 1, d_model) with ego_dim
             [, command_emb(c)]                                       (+1 row) with num_commands
    n_layers x [self-attn over pose tokens, cross-attn to memory (padding masked), FFN]  (pre-norm)
    out = out_proj(LayerNorm(tokens))                                 (B, T, F)

Schedules. diffusers' `DDPMScheduler` noises the training targets (`add_noise`) and serves
stochastic ancestral sampling (`sample(..., scheduler="ddpm")`); `DDIMScheduler` serves
few-step inference (eta = 0: deterministic given the initial noise; eta > 0: stochastic, for
Stage 3 rollouts). Both are built from `PlannerConfig.scheduler_kwargs()`, one beta schedule.

Gradients. With `detach_condition` (default) `forward` detaches f_t: L_plan trains the
planner only, as the paper trains it "independently of the backbone".
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.models.embeddings import TimestepEmbedding, Timesteps
from diffusers.utils.torch_utils import randn_tensor
from torch import nn

from ..keys import OUT_LOSS, OUT_PER_SAMPLE_LOSS
from ..pretrained import PreTrained
from .configuration import PlannerConfig
from .normalizer import TrajectoryNormalizer
from .prior import ConditionPrior, EgoPriorMLP, cv_yaw_rate_prior, from_residual, pool_condition, to_residual

POSE_DIM = 3  # (x, y, heading) of the output poses
# Segments of the memory layout (`PlannerConfig.grid`): which part of f_t a row comes from.
SEGMENT_WORLD, SEGMENT_SCENE, SEGMENT_ACTION, SEGMENT_EGO = 0, 1, 2, 3
NUM_SEGMENTS = 4
FEATURE_DIM = 4  # (x, y, cos heading, sin heading) inside the model
SCHEDULERS = ("ddim", "ddpm")

# (`DiffusionPlanner.forward` returns {OUT_LOSS: () mean_i w_i * per_sample_loss_i (w = 1 without weights),
#  OUT_PER_SAMPLE_LOSS: (B,) each sample's unweighted denoising MSE}: tpsdrive.keys)


def poses_to_features(poses: torch.Tensor) -> torch.Tensor:
    """(..., T, 3) (x, y, heading) -> (..., T, 4) (x, y, cos heading, sin heading)."""
    heading = poses[..., 2:3]
    return torch.cat([poses[..., :2], torch.cos(heading), torch.sin(heading)], dim=-1)


def features_to_poses(features: torch.Tensor) -> torch.Tensor:
    """(..., T, 4) -> (..., T, 3); heading = atan2(sin, cos) (the pair need not be unit length)."""
    return torch.cat([features[..., :2], torch.atan2(features[..., 3:4], features[..., 2:3])], dim=-1)


class DenoisingTransformer(nn.Module):
    """eps_theta: normalised noisy features (B, T, F), steps (B,), memory (B, S, d) -> (B, T, F)."""

    def __init__(self, config: PlannerConfig) -> None:
        super().__init__()
        d = config.d_model
        self.in_proj = nn.Linear(FEATURE_DIM, d)
        self.pos_emb = nn.Parameter(torch.randn(config.horizon, d) * 0.02)  # (T, d) learned
        self.time_sinusoid = Timesteps(d, flip_sin_to_cos=True, downscale_freq_shift=0)
        self.time_mlp = TimestepEmbedding(d, config.ffn_mult * d, out_dim=d)
        self.cond_norm = nn.LayerNorm(config.cond_dim)  # VLM hidden states carry large outlier dims
        self.cond_proj = nn.Linear(config.cond_dim, d)
        self.layers = nn.ModuleList(
            nn.TransformerDecoderLayer(d, config.n_heads, dim_feedforward=config.ffn_mult * d,
                                       dropout=config.dropout, activation="gelu", batch_first=True,
                                       norm_first=True)
            for _ in range(config.n_layers))
        self.out_norm = nn.LayerNorm(d)
        self.out_proj = nn.Linear(d, FEATURE_DIM)
        if config.ego_dim:
            self.ego_mlp = nn.Sequential(nn.Linear(config.ego_dim, d), nn.GELU(), nn.Linear(d, d))
        if config.num_commands:
            self.command_emb = nn.Embedding(config.num_commands, d)
        self.grid, self.pool = config.grid, config.world_pool
        if config.grid != (0, 0):  # memory layout: where each memory token comes from
            k = config.world_pool
            self.segment_emb = nn.Embedding(NUM_SEGMENTS, d)
            self.row_emb = nn.Parameter(torch.randn(config.grid[0] // k, d) * 0.02)  # (H'/k, d)
            self.col_emb = nn.Parameter(torch.randn(config.grid[1] // k, d) * 0.02)  # (W'/k, d)
            if k > 1:  # k x k patches of cells -> one token: a linear map of the flattened patch (ViT's
                # patchify; a stride-k convolution computes the same, measured 4x slower fwd + bwd on a CPU)
                self.world_proj = nn.Linear(k * k * config.cond_dim, d)

    @property
    def num_world_cells(self) -> int:
        return self.grid[0] * self.grid[1]

    def encode_condition(self, cond: torch.Tensor, cond_mask: torch.Tensor,
                         segments: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S, cond_dim) hidden states, (B, S) bool mask (True = real) -> ((B, M, d) memory, (B, M) mask).

        Without a grid M = S: every row is projected alike. With grid (H', W') the first
        N = H' W' rows are the world cells (raster order), patchified k x k into (H'/k)(W'/k)
        tokens with row / column embeddings, and every token gets the segment embedding of
        `segments` (B, S); M = N / k^2 + S - N. Padded rows are zeroed BEFORE anything reads
        them, so even NaN padding cannot leak.
        """
        cond = cond.to(self.cond_proj.weight.dtype).masked_fill(~cond_mask[..., None], 0.0)
        if self.grid == (0, 0):
            return self.cond_proj(self.cond_norm(cond)), cond_mask
        n, (h, w), k = self.num_world_cells, self.grid, self.pool
        b = cond.shape[0]
        if segments is None or tuple(segments.shape) != tuple(cond_mask.shape):
            raise ValueError(f"this planner reads the memory layout (grid={self.grid}): pass segments (B, S) = "
                             f"{tuple(cond_mask.shape)}, got {None if segments is None else tuple(segments.shape)}")
        segments = segments.to(cond.device)
        if cond.shape[1] < n or not bool((segments[:, :n] == SEGMENT_WORLD).all() and cond_mask[:, :n].all()):
            raise ValueError(f"segments: the first {n} rows of f_t must be the world cells of grid {self.grid}")
        # LayerNorm is per row: the two parts are normalised apart (slicing one normalised tensor would
        # make its backward fill and copy a (B, S, cond_dim) gradient twice)
        cells = self.cond_norm(cond[:, :n])  # (B, N, cond_dim)
        if k > 1:
            cells = cells.reshape(b, h // k, k, w // k, k, -1)  # (B, H'/k, k, W'/k, k, cond_dim)
            patches = cells.permute(0, 1, 3, 2, 4, 5).reshape(b, n // (k * k), -1)  # (B, P, k k cond_dim), raster
            world = self.world_proj(patches)  # (B, P, d)
        else:
            world = self.cond_proj(cells)  # (B, N, d)
        cell = (self.row_emb[:, None, :] + self.col_emb[None, :, :]).reshape(-1, world.shape[-1])  # (N / k^2, d)
        world = world + cell + self.segment_emb.weight[SEGMENT_WORLD]
        rest = self.cond_proj(self.cond_norm(cond[:, n:])) + self.segment_emb(segments[:, n:].clamp(0, NUM_SEGMENTS - 1))
        mask = torch.cat([cond_mask.new_ones(b, world.shape[1]), cond_mask[:, n:]], 1)
        return torch.cat([world, rest], 1), mask

    def ego_token(self, ego_normalised: torch.Tensor) -> torch.Tensor:
        """(B, ego_dim) standardised kinematics -> (B, d) memory token (with the ego segment embedding)."""
        token = self.ego_mlp(ego_normalised)
        return token + self.segment_emb.weight[SEGMENT_EGO] if self.grid != (0, 0) else token

    def forward(self, x: torch.Tensor, timesteps: torch.Tensor, memory: torch.Tensor,
                memory_padding: torch.Tensor) -> torch.Tensor:
        """x (B, T, F), timesteps (B,) int, memory (B, S, d), memory_padding (B, S) True = pad."""
        t_emb = self.time_mlp(self.time_sinusoid(timesteps).to(memory.dtype))  # (B, d)
        h = self.in_proj(x.to(memory.dtype)) + self.pos_emb + t_emb[:, None, :]  # (B, T, d)
        for layer in self.layers:
            h = layer(h, memory, memory_key_padding_mask=memory_padding)
        return self.out_proj(self.out_norm(h))  # (B, T, F)


class DiffusionPlanner(PreTrained, nn.Module):
    """The planner: denoising loss for training (`forward`), trajectories by sampling (`sample`).

    Fit the normaliser on the training trajectories first (`fit_normalizer`); its statistics
    are buffers of this module and are saved with the weights.
    """

    def __init__(self, config: PlannerConfig | None = None) -> None:
        super().__init__()
        self.config = config or PlannerConfig()
        self.normalizer = TrajectoryNormalizer(self.config.horizon, FEATURE_DIM)
        self.denoiser = DenoisingTransformer(self.config)
        if self.config.ego_dim:  # standardisation of the ego kinematics (fitted with the trajectories)
            self.register_buffer("ego_mean", torch.zeros(self.config.ego_dim))
            self.register_buffer("ego_std", torch.ones(self.config.ego_dim))
            if self.config.prior == "ego_mlp":
                self.prior_mlp = EgoPriorMLP(self.config.ego_dim, self.config.num_commands, self.config.horizon,
                                             self.config.prior_hidden).requires_grad_(False)
        if self.config.prior == "condition":  # fitted on the planner fit's cached conditions (fit_condition_prior)
            pools = 2 if self.config.prior_pool == "scene_action_world" else 1
            self.prior_condition = ConditionPrior(pools * self.config.cond_dim, self.config.num_commands,
                                                  self.config.horizon)
        kwargs = self.config.scheduler_kwargs()
        # add_noise reads only the fixed schedule tables, so `sample(scheduler="ddpm")` may
        # set_timesteps on this same instance.
        self.noise_scheduler = DDPMScheduler(**kwargs, variance_type="fixed_small")
        self.inference_scheduler = DDIMScheduler(**kwargs, set_alpha_to_one=True)

    # --- normalisation -------------------------------------------------------------------------
    def fit_normalizer(self, trajectories: torch.Tensor, ego: torch.Tensor | None = None,
                       command: torch.Tensor | None = None, valid: torch.Tensor | None = None) -> DiffusionPlanner:
        """Fit the normaliser on training trajectories (N, T, 3) ego-frame poses; with ego_dim, first the
        ego standardisation on their kinematics (N, ego_dim) and, with prior "ego_mlp", the learned prior
        on (kinematics, command (N,) with num_commands, the poses valid where `valid` (N, T) is True).
        Returns self."""
        self._check_trajectory(trajectories, "trajectories", batch=None)
        trajectories = trajectories.float()
        if self.config.ego_dim:
            if ego is None:
                raise ValueError(f"fit_normalizer: ego_dim={self.config.ego_dim} needs the training kinematics (N, "
                                 f"{self.config.ego_dim})")
            ego = self._check_ego(ego, trajectories.shape[0])
            self.ego_mean.copy_(ego.mean(0))
            self.ego_std.copy_(ego.std(0, unbiased=False).clamp_min(1e-3))
            if self.config.prior == "ego_mlp":
                command = self._check_command(command, trajectories.shape[0])
                if valid is not None and tuple(valid.shape) != tuple(trajectories.shape[:2]):
                    raise ValueError(f"valid must be {tuple(trajectories.shape[:2])}, got {tuple(valid.shape)}")
                self.prior_mlp.fit((ego - self.ego_mean) / self.ego_std, command, trajectories, valid,
                                   steps=self.config.prior_fit_steps)
        self.normalizer.fit(poses_to_features(self._target_poses(trajectories, ego, command)))
        return self

    # --- the prior ---------------------------------------------------------------------------------
    @torch.no_grad()
    def prior(self, ego: torch.Tensor | None, device: torch.device, command: torch.Tensor | None = None,
              cond: torch.Tensor | None = None, cond_mask: torch.Tensor | None = None,
              segments: torch.Tensor | None = None) -> torch.Tensor | None:
        """(B, T, 3) prior poses of `config.prior` (None for "none", and for the ego-status priors without the ego
        status: ego_dim = 0); "ego_mlp" and "condition" read the command (B,) too, "condition" the condition
        (cond (B, S, D), cond_mask (B, S), segments (B, S) with a grid). Never differentiated: fixed once fitted."""
        if self.config.prior == "condition":
            if cond is None or cond_mask is None:
                raise ValueError("prior='condition' reads the condition: pass cond (B, S, D) and cond_mask (B, S)")
            return self.prior_condition(self.condition_features(cond.to(device), cond_mask, segments), command)
        if self.config.prior == "none" or not self.config.ego_dim:
            return None
        if self.config.prior == "cv_yaw_rate":
            return cv_yaw_rate_prior(ego, self.config.horizon).to(device)
        ego = ego.float().to(device)
        return self.prior_mlp((ego - self.ego_mean) / self.ego_std,
                              None if command is None else torch.as_tensor(command).to(device)).float()

    def condition_features(self, cond: torch.Tensor, cond_mask: torch.Tensor, segments: torch.Tensor | None) -> torch.Tensor:
        """(B, S, D) f_t, (B, S) mask, (B, S) segments or None -> (B, D) or (B, 2D) float32: what the "condition"
        prior reads (`prior_pool`): the mean of the real scene and action states (of every real state when the
        planner has no cell layout, i.e. no segments), [, the mean of the world states]."""
        keep = cond_mask.bool()
        if segments is None:
            if self.config.prior_pool == "scene_action_world":
                raise ValueError("prior_pool='scene_action_world' reads the world states: pass segments (B, S)")
            return pool_condition(cond, keep)
        world = segments.to(keep.device) == SEGMENT_WORLD
        pooled = [pool_condition(cond, keep & ~world)]
        if self.config.prior_pool == "scene_action_world":
            pooled.append(pool_condition(cond, keep & world))
        return torch.cat(pooled, -1)

    @torch.no_grad()
    def fit_condition_prior(self, cond: torch.Tensor, cond_mask: torch.Tensor, segments: torch.Tensor | None,
                            command: torch.Tensor | None, trajectories: torch.Tensor,
                            valid: torch.Tensor | None = None, chunk: int = 256) -> dict:
        """prior="condition": fit the linear prior on (M, S, D) training conditions (their (M, S) masks and segments,
        (M,) commands) and (M, T, 3) poses valid where (M, T) `valid`, then the normaliser on the residuals to it
        (it was fitted on the poses while the prior was 0). Returns `ConditionPrior.fit`'s record."""
        if self.config.prior != "condition":
            raise ValueError(f"fit_condition_prior: this planner's prior is {self.config.prior!r}, not 'condition'")
        self._check_trajectory(trajectories, "trajectories", batch=cond.shape[0])
        command = self._check_command(command, cond.shape[0])
        pooled = torch.cat([self.condition_features(cond[i:i + chunk], cond_mask[i:i + chunk],
                                                    None if segments is None else segments[i:i + chunk])
                            for i in range(0, cond.shape[0], chunk)])  # (M, D) or (M, 2D)
        record = self.prior_condition.fit(pooled, command, trajectories.float(), valid)
        prior = self.prior_condition(pooled, command)
        self.normalizer.fit(poses_to_features(to_residual(trajectories.float(), prior)))
        return record

    def _target_poses(self, poses: torch.Tensor, ego: torch.Tensor | None, command: torch.Tensor | None = None,
                      cond: torch.Tensor | None = None, cond_mask: torch.Tensor | None = None,
                      segments: torch.Tensor | None = None) -> torch.Tensor:
        """What the network denoises: the poses themselves, or their residual to the prior (B, T, 3)."""
        if self.config.prior == "condition" and cond is None:  # fit_normalizer before the prior's fit: the poses
            return poses
        prior = self.prior(ego, poses.device, command, cond, cond_mask, segments)
        return poses if prior is None else to_residual(poses, prior)

    # --- input checks ----------------------------------------------------------------------------
    def _check_trajectory(self, trajectory: torch.Tensor, name: str, batch: int | None) -> None:
        t = self.config.horizon
        if trajectory.dim() != 3 or tuple(trajectory.shape[1:]) != (t, POSE_DIM) or (
                batch is not None and trajectory.shape[0] != batch):
            want = f"({'N' if batch is None else batch}, {t}, {POSE_DIM})"
            raise ValueError(f"{name} must be {want} (x, y, heading) poses, got {tuple(trajectory.shape)}")

    def _check_ego(self, ego: torch.Tensor, batch: int) -> torch.Tensor:
        e = self.config.ego_dim
        if ego.dim() != 2 or tuple(ego.shape) != (batch, e):
            raise ValueError(f"ego must be ({batch}, {e}) kinematics (vx, vy, ax, ay, yaw rate), got {tuple(ego.shape)}")
        ego = ego.float()
        if not bool(torch.isfinite(ego).all()):
            rows = (~torch.isfinite(ego).all(1)).nonzero().flatten().tolist()
            raise ValueError(f"ego kinematics of rows {rows[:8]} are not finite (NaN / inf); expected finite m/s, "
                             f"m/s^2, rad/s")
        return ego

    def _check_command(self, command: torch.Tensor | None, batch: int) -> torch.Tensor | None:
        n = self.config.num_commands
        if not n:
            if command is not None:
                raise ValueError("a navigation command was given to a planner built with num_commands=0")
            return None
        if command is None:
            raise ValueError(f"this planner reads the navigation command (num_commands={n}): pass command ({batch},)")
        command = torch.as_tensor(command)
        if tuple(command.shape) != (batch,) or command.is_floating_point():
            raise ValueError(f"command must be ({batch},) integer command ids, got {tuple(command.shape)} {command.dtype}")
        if len(command) and (int(command.min()) < 0 or int(command.max()) >= n):
            raise ValueError(f"command ids {sorted(set(command.tolist()))} must lie in [0, {n})")
        return command.long()

    def _encode(self, cond: torch.Tensor, cond_mask: torch.Tensor, ego: torch.Tensor | None = None,
                segments: torch.Tensor | None = None,
                command: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Checked condition -> (memory (B, M[+1][+1], d), padding (same, True = pad)); the ego token
        and the command token last (M = S, or fewer with a pooled world grid:
        `DenoisingTransformer.encode_condition`)."""
        if cond.dim() != 3 or cond.shape[-1] != self.config.cond_dim:
            raise ValueError(f"cond must be (B, S, {self.config.cond_dim}), got {tuple(cond.shape)}")
        if tuple(cond_mask.shape) != tuple(cond.shape[:2]):
            raise ValueError(f"cond_mask must be (B, S) = {tuple(cond.shape[:2])}, got {tuple(cond_mask.shape)}")
        mask = cond_mask.to(device=cond.device, dtype=torch.bool)
        if not mask.any(dim=1).all():
            raise ValueError(f"cond_mask: rows {mask.any(dim=1).logical_not().nonzero().flatten().tolist()} hold no real position")
        command = self._check_command(command, cond.shape[0])
        memory, mask = self.denoiser.encode_condition(cond, mask, segments)
        extra = []  # (B, d) tokens after f_t
        if not self.config.ego_dim:
            if ego is not None:
                raise ValueError("ego kinematics were given to a planner built with ego_dim=0")
        else:
            if ego is None:
                raise ValueError(f"this planner reads the ego status (ego_dim={self.config.ego_dim}): pass ego (B, "
                                 f"{self.config.ego_dim})")
            ego = self._check_ego(ego, cond.shape[0]).to(memory.device)
            extra.append(self.denoiser.ego_token(((ego - self.ego_mean) / self.ego_std).to(memory.dtype)))
        if command is not None:
            extra.append(self.denoiser.command_emb(command.to(memory.device)).to(memory.dtype))
        if not extra:
            return memory, ~mask
        memory = torch.cat([memory, torch.stack(extra, 1)], 1)
        return memory, torch.cat([~mask, mask.new_zeros(mask.shape[0], len(extra))], 1)

    def _noise_like(self, shape: tuple[int, ...], noise: torch.Tensor | None, generator: torch.Generator | None,
                    device: torch.device) -> torch.Tensor:
        if noise is None:
            return randn_tensor(shape, generator=generator, device=device, dtype=torch.float32)
        if tuple(noise.shape) != shape:
            raise ValueError(f"noise must be {shape}, got {tuple(noise.shape)}")
        return noise.to(device=device, dtype=torch.float32)

    # --- training --------------------------------------------------------------------------------
    def forward(self, cond: torch.Tensor, cond_mask: torch.Tensor, trajectory: torch.Tensor,
                noise: torch.Tensor | None = None, timesteps: torch.Tensor | None = None,
                generator: torch.Generator | None = None, weights: torch.Tensor | None = None,
                valid: torch.Tensor | None = None, ego: torch.Tensor | None = None,
                segments: torch.Tensor | None = None, noise_samples: int | None = None,
                command: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Denoising loss L_plan (Eq. 5) on a batch.

        cond: (B, S, cond_dim) f_t; cond_mask: (B, S) True = real position.
        trajectory: (B, T, 3) target poses tau^0, ego frame (unnormalised).
        noise: (m B, T, 4) eps in normalised feature space (m = train_noise_samples, noising j of
            sample i at row j B + i); drawn from `generator` if None.
        timesteps: (m B,) int k in [0, K); drawn uniformly from `generator` if None (after noise).
        ego: (B, ego_dim) kinematics, required iff the config has ego_dim > 0.
        segments: (B, S) SEGMENT_* of each row of cond, required iff the config has a grid.
        command: (B,) long navigation command ids, required iff the config has num_commands > 0.
        noise_samples: m for this call (default: config.train_noise_samples).
        weights: (B,) per-sample weights w_i (Stage 3's reward weights); None = all 1.
        valid: (B, T) bool, False where the target pose is padding (scene ended); those poses
            are left out of the loss. None = all valid.
        Returns {OUT_LOSS: () mean_i w_i * l_i, OUT_PER_SAMPLE_LOSS: (B,) l_i}, l_i the MSE of
        sample i over its valid poses and the F features (of eps, or of tau^0 when
        prediction_type == "sample"), averaged over its m noisings.
        """
        cfg = self.config
        if cfg.detach_condition:
            cond = cond.detach()
        memory, padding = self._encode(cond, cond_mask, ego, segments, command)
        b, device = memory.shape[0], memory.device
        self._check_trajectory(trajectory, "trajectory", batch=b)
        m = cfg.train_noise_samples if noise_samples is None else int(noise_samples)
        if m < 1:
            raise ValueError(f"noise_samples={noise_samples} must be >= 1")
        denoised = self._target_poses(trajectory.to(device=device, dtype=torch.float32), ego, command, cond, cond_mask,
                                      segments)  # (B, T, 3)
        x0 = self.normalizer.normalize(poses_to_features(denoised))  # (B, T, F)
        if m > 1:  # row j B + i = noising j of sample i
            memory, padding, x0 = memory.repeat(m, 1, 1), padding.repeat(m, 1), x0.repeat(m, 1, 1)
            valid = None if valid is None else valid.repeat(m, 1)
        b_all = x0.shape[0]
        noise = self._noise_like(tuple(x0.shape), noise, generator, device)
        if timesteps is None:
            timesteps = torch.randint(0, cfg.num_train_timesteps, (b_all,), generator=generator,
                                      device=generator.device if generator is not None else device)
        if tuple(timesteps.shape) != (b_all,) or timesteps.is_floating_point():
            raise ValueError(f"timesteps must be ({b_all},) integers, got {tuple(timesteps.shape)} {timesteps.dtype}")
        timesteps = timesteps.to(device)
        if timesteps.min() < 0 or timesteps.max() >= cfg.num_train_timesteps:
            raise ValueError(f"timesteps must lie in [0, {cfg.num_train_timesteps}), got {timesteps.tolist()}")
        noisy = self.noise_scheduler.add_noise(x0, noise, timesteps)  # (B, T, F)
        prediction = self.denoiser(noisy, timesteps, memory, padding).float()
        target = noise if cfg.prediction_type == "epsilon" else x0
        err = (prediction - target).square()  # (B, T, F)
        if valid is None:
            per_sample = err.mean(dim=(1, 2))  # (m B,)
        else:
            if tuple(valid.shape) != (b_all, cfg.horizon):
                raise ValueError(f"valid must be ({b}, {cfg.horizon}), got {tuple(valid.shape[1:])}")
            v = valid.to(device=device, dtype=err.dtype)[..., None]  # (m B, T, 1)
            per_sample = (err * v).sum(dim=(1, 2)) / (v.sum(dim=(1, 2)) * FEATURE_DIM).clamp_min(1.0)
        per_sample = per_sample.view(m, b).mean(0)  # (B,)
        if weights is None:
            loss = per_sample.mean()
        else:
            if tuple(weights.shape) != (b,):
                raise ValueError(f"weights must be ({b},), got {tuple(weights.shape)}")
            loss = (weights.to(per_sample) * per_sample).mean()
        return {OUT_LOSS: loss, OUT_PER_SAMPLE_LOSS: per_sample}

    # --- inference -------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(self, cond: torch.Tensor, cond_mask: torch.Tensor, num_inference_steps: int | None = None,
               generator: torch.Generator | None = None, noise: torch.Tensor | None = None,
               eta: float | None = None, scheduler: str = "ddim", ego: torch.Tensor | None = None,
               segments: torch.Tensor | None = None, command: torch.Tensor | None = None) -> torch.Tensor:
        """Trajectories (B, T, 3) (x, y, heading), ego frame, denoised from tau^K = noise; with a prior,
        prior + `config.residual_scale` x the denoised residual. Arguments: `sample_scales`."""
        return self.sample_scales((self.config.residual_scale,), cond, cond_mask, num_inference_steps, generator,
                                  noise, eta, scheduler, ego, segments, command)[0]

    @torch.no_grad()
    def sample_scales(self, scales: Sequence[float], cond: torch.Tensor, cond_mask: torch.Tensor,
                      num_inference_steps: int | None = None, generator: torch.Generator | None = None,
                      noise: torch.Tensor | None = None, eta: float | None = None, scheduler: str = "ddim",
                      ego: torch.Tensor | None = None, segments: torch.Tensor | None = None,
                      command: torch.Tensor | None = None) -> torch.Tensor:
        """(K, B, T, 3): the plans prior + s x the denoised residual for each of K residual scales s, from ONE
        denoising run (without a prior every s gives the denoised trajectory itself).

        cond: (B, S, cond_dim); cond_mask: (B, S) True = real position; ego: (B, ego_dim) with ego_dim;
        segments: (B, S) with a grid; command: (B,) with num_commands (see `forward`).
        scheduler: "ddim" (default; `num_inference_steps` defaults to the config's, `eta` to
            `config.eta`) or "ddpm" (ancestral sampling, stochastic; steps default to K;
            `eta` does not apply).
        noise: (B, T, 4) initial normalised features; drawn from `generator` if None. With
            DDIM and eta = 0 the output is a function of the initial noise alone; with eta > 0
            or DDPM every step draws fresh noise from `generator`.
        The network runs in eval mode (no dropout) whatever the module's mode, restored after.
        """
        if scheduler not in SCHEDULERS:
            raise ValueError(f"{scheduler=} must be one of {SCHEDULERS}")
        cfg = self.config
        if scheduler == "ddpm":
            if eta is not None:
                raise ValueError(f"eta={eta} applies to DDIM only; scheduler='ddpm' is always stochastic")
            sched, default_steps, step_kwargs = self.noise_scheduler, cfg.num_train_timesteps, {}
        else:
            eta = cfg.eta if eta is None else float(eta)
            if not 0.0 <= eta <= 1.0:
                raise ValueError(f"{eta=} must be in [0, 1]")
            sched, default_steps, step_kwargs = self.inference_scheduler, cfg.num_inference_steps, {"eta": eta}
        steps = default_steps if num_inference_steps is None else int(num_inference_steps)
        if not 1 <= steps <= cfg.num_train_timesteps:
            raise ValueError(f"num_inference_steps={steps} must be in [1, {cfg.num_train_timesteps}]")
        memory, padding = self._encode(cond, cond_mask, ego, segments, command)
        b, device = memory.shape[0], memory.device
        x = self._noise_like((b, cfg.horizon, FEATURE_DIM), noise, generator, device)  # (B, T, F)
        was_training = self.denoiser.training
        self.denoiser.eval()
        try:
            sched.set_timesteps(steps)  # CPU timesteps; the scheduler's tables stay on the CPU
            for t in sched.timesteps:
                out = self.denoiser(x, t.to(device).expand(b), memory, padding).float()
                x = sched.step(out, t, x, generator=generator, **step_kwargs).prev_sample
        finally:
            self.denoiser.train(was_training)
        poses = features_to_poses(self.normalizer.unnormalize(x))  # (B, T, 3): the trajectory, or its residual
        prior = self.prior(ego, device, command, cond, cond_mask, segments)
        if prior is None:
            return poses.expand(len(scales), *poses.shape)
        return torch.stack([from_residual(float(s) * poses, prior) for s in scales])  # s = 1: the planner as trained

    # --- checkpoints -----------------------------------------------------------------------------
    # (PreTrained: <dir>/model.safetensors holds the weights and the normaliser statistics, <dir>/config.json)
    config_class = PlannerConfig
    legacy_formats = (None,)  # written before the one format: {"class", "config"}

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location: str | torch.device = "cpu") -> DiffusionPlanner:
        """Inverse of `save_pretrained`; the planner comes back in eval mode."""
        return super().from_pretrained(directory).to(map_location).eval()
