"""Persistence as the world forecast's prior: a learned copy logit for the current code of each cell.

The paper decodes the N primary codes of B_{t+dt} autoregressively in raster order from the
LM head alone. Most cells of a BEV do not change in 0.5 s (static map, parked agents), so
"the future code of cell n is its current code" -- the persistence baseline of the
evaluation -- is a strong forecast that a small model trained for few steps does not learn
to reproduce: its greedy decode collapses onto a few frequent background codes (NDS 0 on
the demo, README). This prior makes copying the easy default and leaves the network to learn
the changes:

    logits_n(k) = h_{p_n - 1} . W_k  +  beta * [k == c_n]          (k in [0, K))

c_n is the code of cell n in the CURRENT map, read from the prompt (the N `<bev_k>` ids after
`<bev>`, raster order, the same grid as the forecast), and beta a learned scalar (one
parameter). `fit` starts beta where the prior alone, against K - 1 equal other logits,
predicts "unchanged" with the training split's persistence rate p:

    beta_0 = log(p / (1 - p)) + log(K - 1)        (p = 0.73, K = 512 on the demo world: 7.2)

so the start depends on the data, not on a hand-set number.

The residual levels get the same prior, one beta_l per level: the parallel head g_l's logits
for cell n get + beta_l at the cell's current level-l code r_{l,n} (the tokenizer's residual
codes of B_t; they are not in the prompt, so the batch carries them as CURRENT_RESIDUAL_CODES
and inference passes its own encoding of B_t), beta_l started from level l's persistence rate.

The bias enters every
place the forecast's distribution is computed -- the training CE, scheduled sampling's
argmax, the constrained decoder (greedy and sampled) and Stage 3's log-probabilities -- so
the policy that is trained is the policy that decodes.

Departure from persistence "with ego-motion compensation": c_n is the code of the SAME cell
at t (the evaluation's persistence baseline uses the same unshifted codes); the ego moves
about 1 cell per 0.5 s at urban speeds on the 25 x 25 token grid of the presets, which the
network's own logits must learn to correct.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .vocab import BEV_OPEN, SpatialVocab

__all__ = ["PersistencePrior", "current_codes"]


def current_codes(input_ids: torch.Tensor, vocab: SpatialVocab, num_cells: int) -> torch.Tensor:
    """(B, T) token ids holding the prompt's current map -> (B, N) its codes in [0, K), raster order.

    The map is the first `<bev>` of each row followed by N `<bev_k>` ids (prompt.py); padding
    on either side is allowed. A row without it raises.
    """
    opened = input_ids == vocab.marker_id(BEV_OPEN)  # (B, T)
    if not bool(opened.any(1).all()):
        rows = (~opened.any(1)).nonzero().flatten().tolist()
        raise ValueError(f"persistence prior: rows {rows[:8]} hold no current map ({BEV_OPEN} marker missing)")
    start = opened.float().argmax(1) + 1  # (B,) first current cell
    cols = start[:, None] + torch.arange(num_cells, device=input_ids.device)  # (B, N)
    if int(cols.max()) >= input_ids.shape[1]:
        raise ValueError(f"persistence prior: a prompt ends before its {num_cells} current cells")
    ids = input_ids.gather(1, cols)
    if not bool(vocab.is_bev(ids).all()):
        raise ValueError(f"persistence prior: the {num_cells} ids after {BEV_OPEN} are not all <bev_k> codes")
    return ids - vocab.bev_start


class PersistencePrior(nn.Module):
    """beta (learned; a scalar, or one per level with `levels`) added to the logit of each cell's
    current code (module docstring)."""

    def __init__(self, init: float = 0.0, levels: int | None = None) -> None:
        super().__init__()
        shape = () if levels is None else (int(levels),)
        self.beta = nn.Parameter(torch.full(shape, float(init)))

    @torch.no_grad()
    def fit(self, current: torch.Tensor, future: torch.Tensor, num_codes: int) -> torch.Tensor:
        """Set beta to beta_0 (module docstring) from current and future codes, (M, N) for a scalar beta or
        (M, levels, N) for one per level; returns it."""
        want = 2 + self.beta.dim()
        if current.shape != future.shape or current.dim() != want or not current.numel() or (
                self.beta.dim() and current.shape[1] != self.beta.shape[0]):
            raise ValueError(f"persistence prior: current {tuple(current.shape)} and future {tuple(future.shape)} codes "
                             f"must be the same non-empty {'(M, N)' if not self.beta.dim() else f'(M, {self.beta.shape[0]}, N)'}")
        same = (current == future).double()
        p = (same.mean() if not self.beta.dim() else same.mean(dim=(0, 2))).clamp(1e-3, 1 - 1e-3)
        self.beta.copy_((torch.log(p / (1 - p)) + math.log(max(num_codes - 1, 1))).to(self.beta.dtype))
        return self.beta.detach().clone()

    def forward(self, logits: torch.Tensor, columns: torch.Tensor, where: torch.Tensor | None = None) -> torch.Tensor:
        """logits (..., V) + beta at column `columns` (...) long of the last dim (the current code's
        column: c_n for logits over the K codes, bev_start + c_n over the whole vocabulary; with
        one beta per level the last dim of `columns` is the level); where (...) bool: add only
        there (None = everywhere). Differentiable in beta."""
        bias = self.beta.to(logits.dtype).expand(columns.shape)
        if where is not None:
            bias = bias * where.to(logits.dtype)
        return logits.scatter_add(-1, columns[..., None], bias[..., None])
