"""Perception heads that read BEV features (the frozen detection head of the tokenizer's task guidance)."""

from .centerpoint import REGRESSION_CHANNELS, CenterPointConfig, CenterPointHead, focal_loss, gaussian_radius

__all__ = [
    "CenterPointConfig", "CenterPointHead",
    "REGRESSION_CHANNELS", "focal_loss", "gaussian_radius",
]
