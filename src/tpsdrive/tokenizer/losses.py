"""Reconstruction losses of the tokenizer (L_rec of Eq. 2) and a per-cell error helper.

`squared_error_map` gives the per-cell error so callers can report agent cells and background
cells apart (the paper's claim is that the tokenizer spends its capacity on agents).
"""

from __future__ import annotations

import torch

from ..data.bev import CHANNEL_INDEX, OCCUPANCY_CHANNELS


def squared_error_map(reconstruction: torch.Tensor, target: torch.Tensor,
                      channel_weight: torch.Tensor | None = None) -> torch.Tensor:
    """Per-cell squared error, averaged over channels: (B, C, H, W) x 2 -> (B, H, W).

    channel_weight: optional (C,) weights >= 0; the average is then sum_c w_c err_c / sum_c w_c
    (None: the plain mean, the same as all-equal weights).
    """
    if reconstruction.shape != target.shape:
        raise ValueError(f"{reconstruction.shape=} != {target.shape=}")
    sq = (reconstruction - target).pow(2)
    if channel_weight is None:
        return sq.mean(1)
    if channel_weight.shape != (sq.shape[1],):
        raise ValueError(f"channel_weight of shape {tuple(channel_weight.shape)} for {sq.shape[1]} channels")
    w = channel_weight.to(sq.dtype)
    return torch.einsum("bchw,c->bhw", sq, w / w.sum())


def reconstruction_loss(reconstruction: torch.Tensor, target: torch.Tensor,
                        weight: torch.Tensor | None = None,
                        channel_weight: torch.Tensor | None = None) -> torch.Tensor:
    """MSE between (B, C, H, W) maps; scalar.

    weight: optional per-cell weights (B, H, W) (or broadcastable to it, e.g. (B, 1, H, W)
    squeezed); the loss is then sum(w * err) / sum(w) over cells, err from `squared_error_map`.
    channel_weight: optional (C,) per-channel weights of that err (`squared_error_map`).
    Without either this is the plain mean over every element.
    """
    err = squared_error_map(reconstruction, target, channel_weight)  # (B, H, W)
    if weight is None:
        return err.mean()
    if weight.dim() == 4:
        weight = weight.squeeze(1)
    weight = weight.to(err.dtype).expand_as(err)
    return (weight * err).sum() / weight.sum().clamp_min(torch.finfo(err.dtype).tiny)


def agent_cell_mask(bev: torch.Tensor, threshold: float = 0.5) -> torch.Tensor:
    """(B, H, W) bool: cells where any occupancy channel of a `RasterBEVSource` map is > threshold.

    Only for the raster channel layout (`tpsdrive.data.bev.CHANNELS`, C = 22, optionally followed by history
    channels): it reads the current frame's occupancy only.
    """
    idx = [CHANNEL_INDEX[name] for name in OCCUPANCY_CHANNELS]
    return (bev[:, idx] > threshold).any(1)


def split_error(error_map: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(mean error on mask cells, mean error on the other cells) of a (B, H, W) error map.

    A side with no cells gives NaN, so an empty split is never mistaken for a perfect one.
    """
    mask = mask.to(torch.bool)
    return error_map[mask].mean(), error_map[~mask].mean()
