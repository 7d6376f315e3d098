"""Stage 3, reward-driven refinement (paper §3): offline rewards and the GRPO-style objective.

`rewards`: the offline reward of planned trajectories (geometric error + motion smoothness).
`objective`: group-relative advantages, reward weights, the clipped-ratio surrogate and the k3 KL.
`reference`: the frozen Stage-2 reference as a snapshot of the policy's trainable backbone tensors.
"""

from .objective import clipped_ratio_loss, group_advantages, k3_kl, reward_weights, sequence_mean
from .reference import SnapshotReference
from .rewards import CURVATURE_MIN_STEP_M, TERMS, RewardConfig, oriented_boxes_overlap, reward, reward_terms

__all__ = [
    "CURVATURE_MIN_STEP_M",
    "TERMS",
    "RewardConfig",
    "SnapshotReference",
    "clipped_ratio_loss",
    "group_advantages",
    "k3_kl",
    "oriented_boxes_overlap",
    "reward",
    "reward_terms",
    "reward_weights",
    "sequence_mean",
]
