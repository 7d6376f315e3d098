"""Conditional diffusion planner (paper Sec. 3.3, "Action Generation"): f_t -> trajectory (B, 8, 3)."""

from .configuration import BETA_SCHEDULES, PREDICTION_TYPES, PRIORS, TIMESTEP_SPACINGS, PlannerConfig
from .diffusion import (
    FEATURE_DIM,
    NUM_SEGMENTS,
    POSE_DIM,
    SCHEDULERS,
    SEGMENT_ACTION,
    SEGMENT_EGO,
    SEGMENT_SCENE,
    SEGMENT_WORLD,
    DenoisingTransformer,
    DiffusionPlanner,
    features_to_poses,
    poses_to_features,
)
from .normalizer import TrajectoryNormalizer
from .smoothing import POLICY_SMOOTHINGS, polynomial_projection

__all__ = [
    "BETA_SCHEDULES", "FEATURE_DIM", "POSE_DIM", "PREDICTION_TYPES", "PRIORS",
    "NUM_SEGMENTS", "SCHEDULERS", "SEGMENT_ACTION", "SEGMENT_EGO", "SEGMENT_SCENE", "SEGMENT_WORLD", "TIMESTEP_SPACINGS", "DenoisingTransformer", "DiffusionPlanner", "PlannerConfig",
    "POLICY_SMOOTHINGS", "TrajectoryNormalizer", "features_to_poses", "polynomial_projection", "poses_to_features",
]
