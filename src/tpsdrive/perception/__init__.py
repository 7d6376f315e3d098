"""Perception heads that read BEV features (the frozen detection head of the tokenizer's task guidance)."""

from .centerpoint import (
    CLASS_INDEX,
    HEATMAP,
    INDICES,
    LOSS,
    LOSS_BOX,
    LOSS_HEATMAP,
    MASK,
    REGRESSION,
    REGRESSION_CHANNELS,
    CenterPointConfig,
    CenterPointHead,
    focal_loss,
    gaussian_radius,
)

__all__ = [
    "CLASS_INDEX", "CenterPointConfig", "CenterPointHead", "HEATMAP", "INDICES", "LOSS", "LOSS_BOX",
    "LOSS_HEATMAP", "MASK", "REGRESSION", "REGRESSION_CHANNELS", "focal_loss", "gaussian_radius",
]
