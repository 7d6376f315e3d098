"""Agent cells of a BEV frame: the cells inside a GT box footprint of that frame (noise-free)."""

from __future__ import annotations

import numpy as np
import torch

from ..data.bev import OCCUPANCY_CHANNELS, CHANNEL_INDEX, BEVGridConfig, PerceptionNoiseConfig, RasterBEVSource
from ..types import VectorMap


def agent_masks(frames, grid: BEVGridConfig) -> torch.Tensor:
    """(N, H, W) bool: the GT boxes of each frame rasterised on the grid by the raster BEV's own rule."""
    source = RasterBEVSource(grid=grid, noise=PerceptionNoiseConfig(enabled=False))
    idx = [CHANNEL_INDEX[c] for c in OCCUPANCY_CHANNELS]
    rng = np.random.default_rng(0)  # unused with noise off
    masks = [source.render(VectorMap(), f.boxes, rng)[idx].any(axis=0) for f in frames.frames]
    return torch.from_numpy(np.stack(masks))
