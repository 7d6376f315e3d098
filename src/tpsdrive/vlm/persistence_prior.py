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

Ego-motion compensation (`ShiftedPersistencePrior`). With `PersistencePrior`, c_n is the code of
the SAME cell at t (as the evaluation's persistence baseline). But the forecast map is in the
ego frame at t + dt, and the ego moves forward about one token (4.1 m on the presets' 25 x 25
grid) per 0.5 s above ~4 m/s: a static point in row r at t is in row r + 1 at t + dt (forward is
up, row 0 the front edge). On the learn world's training keyframes the exact-code persistence
rate is 16.9 % for the same cell and 22.3 % for the cell one row ahead, shifted by the true
motion. The speed is not an input of the no-ego model, so the shift is not computed from it:
the prior offers a copy from each of a few row shifts s (e.g. 0, 1, 2) and the network weighs
them per cell from its own state, which has read the scene (its speed bin included):

    logits_n(k) += max_{s : c_{(r_n - s, col_n)} = k} (beta_s + w_s . h_{p_n - 1})

(nothing where no source holds k; a shift whose source row r_n - s is off the map offers nothing;
sources that agree add their largest weight once). beta_s starts from shift s's
persistence rate as above; the gate w (a linear map of the state, zero-initialised, optional)
makes the weight of each shift depend on the sample. shifts (0,) without the gate is exactly
`PersistencePrior`. Only the primary level is shifted: the residual levels keep the same-cell
prior.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .vocab import BEV_OPEN, SpatialVocab

__all__ = ["PersistencePrior", "ShiftedPersistencePrior", "current_codes", "current_map_positions"]


def current_map_positions(input_ids: torch.Tensor, vocab: SpatialVocab, num_cells: int) -> torch.Tensor:
    """(B, T) token ids holding the prompt's current map -> (B, N) the positions of its N cells, raster order.

    The map is the first `<bev>` of each row followed by N `<bev_k>` ids (prompt.py); padding
    on either side is allowed. A row without it raises.
    """
    opened = input_ids == vocab.marker_id(BEV_OPEN)  # (B, T)
    if not bool(opened.any(1).all()):
        rows = (~opened.any(1)).nonzero().flatten().tolist()
        raise ValueError(f"rows {rows[:8]} hold no current map ({BEV_OPEN} marker missing)")
    start = opened.float().argmax(1) + 1  # (B,) first current cell
    cols = start[:, None] + torch.arange(num_cells, device=input_ids.device)  # (B, N)
    if int(cols.max()) >= input_ids.shape[1]:
        raise ValueError(f"a prompt ends before its {num_cells} current cells")
    if not bool(vocab.is_bev(input_ids.gather(1, cols)).all()):
        raise ValueError(f"the {num_cells} ids after {BEV_OPEN} are not all <bev_k> codes")
    return cols


def current_codes(input_ids: torch.Tensor, vocab: SpatialVocab, num_cells: int) -> torch.Tensor:
    """(B, T) token ids holding the prompt's current map -> (B, N) its codes in [0, K), raster order
    (`current_map_positions`)."""
    return input_ids.gather(1, current_map_positions(input_ids, vocab, num_cells)) - vocab.bev_start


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

    # -- the primary level's interface (shared with ShiftedPersistencePrior) ----------------------
    def sources(self, current: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N) current codes -> ((B, N, S) the code each of the S copies of cell n reads, (B, N, S) bool
        whether that source is on the map); here S = 1, the same cell."""
        return current[..., None], torch.ones_like(current, dtype=torch.bool)[..., None]

    def add(self, logits: torch.Tensor, columns: torch.Tensor, valid: torch.Tensor,
            hidden: torch.Tensor | None = None) -> torch.Tensor:
        """logits (..., V) + the prior: beta at each of `columns` (..., S) (source codes as columns of the last
        dim) where `valid` (..., S); hidden (..., D), the states predicting these logits, is unused here."""
        return self(logits, columns[..., 0], valid[..., 0])


class ShiftedPersistencePrior(nn.Module):
    """Copies of the current code from `shifts` rows ahead, each with beta_s (+ an optional gate on the
    state): the ego-motion-compensated persistence prior of the module docstring.

    grid: (H', W') of the token map (raster order, row 0 the front edge). hidden_size: D of the gate's
    input state, 0 = no gate (fixed beta_s).
    """

    def __init__(self, grid: tuple[int, int], shifts: tuple[int, ...], hidden_size: int = 0) -> None:
        super().__init__()
        self.grid, self.shifts = (int(grid[0]), int(grid[1])), tuple(int(s) for s in shifts)
        if not self.shifts or len(set(self.shifts)) != len(self.shifts) or min(self.shifts) < 0 or (
                max(self.shifts) >= self.grid[0]):
            raise ValueError(f"persistence shifts {shifts} must be distinct rows in [0, {self.grid[0]})")
        self.beta = nn.Parameter(torch.zeros(len(self.shifts)))
        self.gate = None
        if hidden_size:  # zero-initialised without drawing from the global RNG (Linear's own init would)
            self.gate = nn.Linear(int(hidden_size), len(self.shifts), device="meta").to_empty(device="cpu")
            nn.init.zeros_(self.gate.weight)
            nn.init.zeros_(self.gate.bias)

    def sources(self, current: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N) current codes -> ((B, N, S) the code s rows ahead of each cell, (B, N, S) bool on the map)."""
        h, w = self.grid
        if current.shape[-1] != h * w:
            raise ValueError(f"persistence prior: {current.shape[-1]} cells for a {h} x {w} grid")
        rows = torch.arange(h * w, device=current.device) // w  # (N,)
        src, valid = [], []
        for s in self.shifts:
            ok = rows >= s  # (N,) the source row r - s is on the map
            index = torch.arange(h * w, device=current.device) - s * w
            src.append(current.gather(-1, index.clamp(min=0).expand_as(current)))
            valid.append(ok.expand_as(current))
        return torch.stack(src, -1), torch.stack(valid, -1)

    def weights(self, hidden: torch.Tensor | None, shape: torch.Size) -> torch.Tensor:
        """(..., S) weight of each copy: beta_s, + gate(hidden) with a gate (hidden (..., D) then required)."""
        beta = self.beta.expand(shape)
        if self.gate is None:
            return beta
        if hidden is None:
            raise ValueError("persistence prior: the gated prior needs the states that predict the codes")
        return beta + self.gate(hidden.to(self.gate.weight.dtype))

    @torch.no_grad()
    def fit(self, current: torch.Tensor, future: torch.Tensor, num_codes: int) -> torch.Tensor:
        """beta_s = log(p_s / (1 - p_s)) + log(K - 1), p_s the rate at which the code s rows ahead at t is the
        cell's code at t + dt (over the cells whose source is on the map); current, future (M, N)."""
        if current.shape != future.shape or current.dim() != 2 or not current.numel():
            raise ValueError(f"persistence prior: current {tuple(current.shape)} and future {tuple(future.shape)} "
                             f"codes must be the same non-empty (M, N)")
        src, valid = self.sources(current)
        same = (src == future[..., None]) & valid  # (M, N, S)
        p = (same.sum((0, 1)).double() / valid.sum((0, 1)).double()).clamp(1e-3, 1 - 1e-3)
        self.beta.copy_((torch.log(p / (1 - p)) + math.log(max(num_codes - 1, 1))).to(self.beta.dtype))
        return self.beta.detach().clone()

    def add(self, logits: torch.Tensor, columns: torch.Tensor, valid: torch.Tensor,
            hidden: torch.Tensor | None = None) -> torch.Tensor:
        """logits (..., V) + weight_s at columns (..., S) where valid (..., S); differentiable. Sources holding
        the same code (background rows often do) add the largest of their weights once, not their sum: each
        beta_s was fitted alone, so a sum would start the prior far more confident than any measured rate."""
        w = self.weights(hidden, columns.shape).to(logits.dtype).masked_fill(~valid, float("-inf"))
        bias = torch.full_like(logits, float("-inf")).scatter_reduce(-1, columns, w, reduce="amax", include_self=True)
        return logits + bias.masked_fill(bias == float("-inf"), 0.0)
