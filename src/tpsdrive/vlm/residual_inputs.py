"""B_t's residual codes in the VLM's input: the current map's tokens carry all L code levels.

The prompt holds B_t as the N primary codes z(1)_n (prompt.py); the L - 1 residual codes the
tokenizer also gives B_t reach the model only through the residual persistence prior. A
K = 512 primary code keeps a map-wide scalar such as the ego-motion planes (the CAN-bus
stand-in a planner without ego status reads its speed from) only coarsely: a ridge probe of
the learn preset's primary codes recovers the ego speed to 0.88 m/s RMSE (README, "The raster
BEV"), where constant velocity knows it exactly. Residual quantisation exists to keep what the
primary code drops, so here the current cell's input embedding is

    x_n = E_tok[<bev_{z(1)_n}>] + sum_{l=2..L} E_l[z(l)_n]          (n = 1..N, the prompt's map)

with one learned table E_l (K_l x D) per residual level, zero-initialised (the model starts as
the one without them; the gradient of a zero table is not zero, so it trains from step 1). The
sum of the level embeddings is how RVQ token streams enter a transformer elsewhere (one embedding
per codebook, summed per position). Only the CURRENT map gets them: a future cell's residual
codes are the targets of the heads g_l that read the state at that cell's primary token, so
adding them to its input would show the model its own targets. Every other position's offset is
zero (images included, so the processor's image-token placeholders still match).

`WorldModelConfig.residual_inputs` turns it on (off: the paper's prompt). The offsets enter every
pass over a prompt -- the SFT forward, scheduled sampling's argmax, the planner-fit conditions,
the constrained decoder's prefill and Stage 3's log-probabilities -- through
`Backbone.forward(input_offsets=...)`, so the model that is trained is the model that decodes.
"""

from __future__ import annotations

import torch
from torch import nn

from .persistence_prior import current_map_positions
from .vocab import SpatialVocab

__all__ = ["ResidualInputEmbedding"]


class ResidualInputEmbedding(nn.Module):
    """E_2..E_L: (L - 1) tables of K_l x D, zero-initialised (module docstring)."""

    def __init__(self, levels: int, codebook_size: int, hidden_size: int) -> None:
        super().__init__()
        if levels < 1 or codebook_size < 1:
            raise ValueError(f"ResidualInputEmbedding: levels={levels} and codebook_size={codebook_size} must be >= 1")
        self.levels, self.codebook_size = int(levels), int(codebook_size)
        # one table of (L - 1) * K_l rows; level l's codes index rows [l * K_l, (l + 1) * K_l)
        self.table = nn.Embedding(self.levels * self.codebook_size, hidden_size)
        nn.init.zeros_(self.table.weight)

    def cell_embeddings(self, current_residual: torch.Tensor) -> torch.Tensor:
        """(B, L-1, N) long residual codes of B_t -> (B, N, D) sum over levels of E_l[z(l)_n]."""
        res = torch.as_tensor(current_residual).long().to(self.table.weight.device)
        if res.dim() != 3 or res.shape[1] != self.levels:
            raise ValueError(f"current residual codes must be (B, {self.levels}, N), got {tuple(res.shape)}")
        if res.numel() and (int(res.min()) < 0 or int(res.max()) >= self.codebook_size):
            raise ValueError(f"current residual codes span [{int(res.min())}, {int(res.max())}], outside "
                             f"[0, {self.codebook_size})")
        offsets = torch.arange(self.levels, device=res.device)[None, :, None] * self.codebook_size
        return self.table(res + offsets).sum(1)  # (B, N, D)

    def forward(self, input_ids: torch.Tensor, current_residual: torch.Tensor, vocab: SpatialVocab) -> torch.Tensor:
        """(B, T) prompt ids holding the current map after `<bev>`, (B, L-1, N) its residual codes
        -> (B, T, D) offsets to the input embeddings: the cells' level sums at the map, 0 elsewhere."""
        emb = self.cell_embeddings(current_residual)  # (B, N, D)
        b, n, d = emb.shape
        if input_ids.shape[0] != b:
            raise ValueError(f"residual inputs: {input_ids.shape[0]} prompts for {b} rows of residual codes")
        at = current_map_positions(input_ids, vocab, n).to(emb.device)  # (B, N)
        out = emb.new_zeros(b, input_ids.shape[1], d)
        return out.scatter(1, at[..., None].expand(-1, -1, d), emb)
