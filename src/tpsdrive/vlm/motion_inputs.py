"""B_t's ego-motion planes in the VLM's input, unquantised: a continuous offset on the current map's cells.

The temporal BEV carries the ego's own motion as constant planes (`BEVHistoryConfig.ego_motion`:
per history offset h the mean vx, vy and yaw rate over [t - h, t], from the poses): the analog of
the CAN-bus signal BEVFormer adds to every BEV query, which is how the paper's model without ego
status still sees its speed. The per-cell VQ quantises each cell's whole feature vector, map
content and planes together, so a map-wide scalar survives only coarsely: a kernel ridge probe of
the learn preset's primary codes recovers the ego speed to 1.12 m/s RMSE (README, *Does it
learn?*), and the planner of the variant without ego status is left guessing its speed. Here the
planes' values m (B, n_motion) reach the VLM without quantisation, as BEVFormer's CAN-bus
features reach its BEV encoder unquantised:

    x_n = E_tok[<bev_{z(1)_n}>] + W m + b        (n = 1..N, every cell of the prompt's current map)

with W, b zero-initialised (the model starts as the one without it; the gradient of a zero map
is not zero, so it trains from step 1). Only the CURRENT map gets the offset; every other
position's is 0. `WorldModelConfig.motion_inputs` turns it on (off: the paper's token-only
prompt, a documented departure when on); it enters every pass over a prompt through
`TPSDriveModel.input_offsets`, as the residual inputs do (residual_inputs.py).
"""

from __future__ import annotations

import torch
from torch import nn

from .persistence_prior import current_map_positions
from .vocab import SpatialVocab

__all__ = ["MotionInputEmbedding"]


class MotionInputEmbedding(nn.Module):
    """W (n_motion -> D) and b, zero-initialised (module docstring)."""

    def __init__(self, num_motion: int, hidden_size: int) -> None:
        super().__init__()
        if num_motion < 1:
            raise ValueError(f"MotionInputEmbedding: num_motion={num_motion} must be >= 1 (the BEV's ego-motion planes)")
        self.num_motion = int(num_motion)
        self.proj = nn.Linear(self.num_motion, hidden_size)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, input_ids: torch.Tensor, motion: torch.Tensor, vocab: SpatialVocab,
                num_cells: int) -> torch.Tensor:
        """(B, T) prompt ids holding the current map after `<bev>`, (B, n_motion) the planes' values
        -> (B, T, D) offsets to the input embeddings: W m + b at each of the map's N cells, 0 elsewhere."""
        m = torch.as_tensor(motion).float().to(self.proj.weight.device)
        if m.dim() != 2 or m.shape[1] != self.num_motion or m.shape[0] != input_ids.shape[0]:
            raise ValueError(f"motion inputs must be ({input_ids.shape[0]}, {self.num_motion}) ego-motion values, "
                             f"got {tuple(m.shape)}")
        if not bool(torch.isfinite(m).all()):
            raise ValueError("motion inputs hold non-finite values (NaN / inf): expected the BEV's finite planes")
        emb = self.proj(m)  # (B, D)
        b, d = emb.shape
        at = current_map_positions(input_ids, vocab, num_cells).to(emb.device)  # (B, N)
        out = emb.new_zeros(b, input_ids.shape[1], d)
        return out.scatter(1, at[..., None].expand(-1, -1, d), emb[:, None, :].expand(-1, num_cells, -1))
