"""Stage-3 objective: group-relative advantages (GRPO, Shao et al. 2024) and the losses built on them.

Paper §3, Stage 3: rewards are normalised within each group of G rollouts of one sample into
relative advantages (no value network); the world-modelling branch is updated by an
advantage-weighted policy objective (`clipped_ratio_loss`, optionally + beta_kl * `k3_kl`), the
diffusion planner by a reward-weighted denoising loss (its per-rollout weights: `reward_weights`).

    A = group_advantages(rewards)                       # (B, G) -> (B, G)
    w = reward_weights(A, beta)                         # (B, G), mean 1 per group
    loss, stats = clipped_ratio_loss(logp, logp_old, A.flatten(), mask, clip_eps)   # rows r = b * G + g
    loss = loss + beta_kl * k3_kl(logp, logp_ref, mask)

Token losses (R, L) are averaged the GRPO way: mean over each rollout's masked tokens, then mean
over the rollouts that have at least one, so a long rollout weighs as much as a short one.
"""

from __future__ import annotations

import math

import torch

__all__ = ["clipped_ratio_loss", "group_advantages", "k3_kl", "reward_weights", "sequence_mean"]


def _check_groups(x: torch.Tensor, name: str) -> None:
    if x.ndim != 2 or x.shape[1] < 1:
        raise ValueError(f"{name} shape {tuple(x.shape)}: expected (B, G) with G >= 1")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name}: {int((~torch.isfinite(x)).sum())} of {x.numel()} values are not finite")


def _constant_groups(x: torch.Tensor) -> torch.Tensor:
    """(B, G) -> (B, 1) bool, True where every value of the group is equal."""
    return (x.amax(-1, keepdim=True) == x.amin(-1, keepdim=True))


def group_advantages(rewards: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """rewards (B, G) -> A (B, G) = (r - mean_g) / (std_g + eps), std the population std (unbiased=False).

    A group of identical rewards gives exactly 0 (set explicitly: r - mean(r) need not be 0 in floats).
    """
    _check_groups(rewards, "rewards")
    if not eps >= 0:
        raise ValueError(f"eps={eps!r} must be >= 0")
    mean = rewards.mean(-1, keepdim=True)
    std = rewards.std(-1, keepdim=True, unbiased=False)
    adv = (rewards - mean) / (std + eps)
    return torch.where(_constant_groups(rewards), torch.zeros_like(adv), adv)


def reward_weights(advantages: torch.Tensor, beta: float) -> torch.Tensor:
    """(B, G) -> w = G * softmax(A / beta, dim=-1): positive, mean 1 per group.

    Exactly 1 when A is constant within the group. beta (> 0) is the temperature: small beta
    puts the weight on the best rollout, large beta tends to uniform weights.
    """
    if not (math.isfinite(beta) and beta > 0):
        raise ValueError(f"beta={beta!r} must be a finite temperature > 0")
    _check_groups(advantages, "advantages")
    w = advantages.shape[-1] * torch.softmax(advantages / beta, dim=-1)
    return torch.where(_constant_groups(advantages), torch.ones_like(w), w)


def _check_tokens(mask: torch.Tensor, **tensors: torch.Tensor) -> None:
    if mask.dtype != torch.bool or mask.ndim != 2:
        raise ValueError(f"mask {mask.dtype} {tuple(mask.shape)}: expected a bool (R, L) mask")
    for name, t in tensors.items():
        if t.shape != mask.shape:
            raise ValueError(f"{name} shape {tuple(t.shape)}: expected {tuple(mask.shape)} like mask")


def sequence_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(R, L) token values, bool mask (R, L) -> () mean over rollouts of the mean over their masked tokens.

    Rollouts without a masked token are left out of the outer mean; ValueError if none has one.
    Masked-out values must be finite (the callers zero them before any exp).
    """
    n = mask.sum(-1)  # (R,)
    has = n > 0
    if not bool(has.any()):
        raise ValueError(f"mask {tuple(mask.shape)} selects no token in any rollout: nothing to average")
    per_rollout = torch.where(mask, values, torch.zeros_like(values)).sum(-1) / n.clamp(min=1)  # (R,)
    return per_rollout[has].mean()


def clipped_ratio_loss(logp: torch.Tensor, logp_old: torch.Tensor, advantages: torch.Tensor, mask: torch.Tensor,
                       clip_eps: float) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Token-level PPO / GRPO clipped surrogate.

    logp, logp_old, mask: (R, L) log-probs of the rollouts' tokens under the current / rollout-time
    policy, mask True on the tokens that count; advantages (R,), one per rollout, broadcast over
    its tokens. Per token: -min(ratio * A, clamp(ratio, 1 - eps, 1 + eps) * A), ratio = exp(logp - logp_old);
    loss (): `sequence_mean` of that. Gradient flows through logp only (logp_old, advantages detached).

    Stats (detached 0-dim tensors, over the masked tokens):
        clip_fraction  fraction where the clipped term is the active one and differs from the
                       unclipped (A > 0 and ratio > 1 + eps, or A < 0 and ratio < 1 - eps): their gradient is 0
        ratio_mean     mean ratio
    """
    _check_tokens(mask, logp=logp, logp_old=logp_old)
    if advantages.shape != mask.shape[:1]:
        raise ValueError(f"advantages shape {tuple(advantages.shape)}: expected ({mask.shape[0]},), one per rollout")
    if not (math.isfinite(clip_eps) and 0 < clip_eps < 1):
        raise ValueError(f"clip_eps={clip_eps!r} must lie in (0, 1)")
    adv = advantages.detach().to(logp.dtype)[:, None]  # (R, 1)
    # Zero the log-ratio of masked-out tokens BEFORE exp: padding log-probs may be huge, and
    # exp(inf) there would turn the zero gradient of the mask into 0 * inf = NaN.
    log_ratio = torch.where(mask, logp - logp_old.detach(), torch.zeros_like(logp))
    ratio = torch.exp(log_ratio)  # (R, L)
    unclipped = ratio * adv
    clipped = torch.clamp(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv
    loss = sequence_mean(-torch.minimum(unclipped, clipped), mask)
    with torch.no_grad():
        is_clipped = ((adv > 0) & (ratio > 1.0 + clip_eps)) | ((adv < 0) & (ratio < 1.0 - clip_eps))
        n = mask.sum().clamp(min=1)
        stats = {"clip_fraction": (is_clipped & mask).sum() / n,
                 "ratio_mean": torch.where(mask, ratio, torch.zeros_like(ratio)).sum() / n}
    return loss, stats


def k3_kl(logp: torch.Tensor, logp_ref: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Schulman's k3 estimator of KL(pi || pi_ref), averaged like `clipped_ratio_loss` -> ().

    Per token, d = logp_ref - logp: exp(d) - d - 1 (>= 0, 0 iff equal; unbiased for KL when the
    tokens are sampled from pi). logp, logp_ref, mask: (R, L); logp_ref detached.
    """
    _check_tokens(mask, logp=logp, logp_ref=logp_ref)
    d = torch.where(mask, logp_ref.detach() - logp, torch.zeros_like(logp))  # zeroed before exp, as above
    return sequence_mean(torch.exp(d) - d - 1.0, mask)
