"""M-RoPE positions of the purified BEV tokens: the current and the forecast map as two frames of a grid.

Qwen-VL models place an image's tokens on a (t, h, w) grid of their multimodal rotary
embedding (M-RoPE) and the frames of a video on the same (h, w) grid at successive t. The
`<bev_*>` tokens are text tokens to the tokenizer, so by default transformers gives them
consecutive text positions: cell (r, c) of the forecast then sits `N + len(s_t) + ...`
positions after the same cell of the current map, an offset that changes with every scene
text. With `bev_positions = "grid"` (PromptConfig) both maps get the video layout instead:

    span                         token n = r * W' + c      M-RoPE position (t, h, w)
    current  <bev> z_1..z_N      cell (r, c) of B_t         (P,     P + r, P + c)
    forecast <world> z_1..z_N    cell (r, c) of B_{t+dt}    (P + 1, P + r, P + c)

with P the text position the first current cell had; every other token keeps the position
transformers gives it (text continues after the current map as before: the grid leaves a gap,
as an image does). A cell of the forecast is then at relative position (1, 0, 0) from the
same cell of the present and (1, dr, dc) from its neighbours, whatever s_t says -- a fixed,
local relation that a rotary attention head can learn, where consecutive text positions ask
for a copy across a scene-dependent distance. The map holds N = H' x W' cells in raster order.

One function serves every pass (training forward, the decoder's prefill, a full forward of a
decoded sequence, Stage 3's log-probabilities): the layout is read off the markers in
input_ids, so it cannot disagree between them. The decoder, which generates the world span,
writes those positions with `world_grid_positions` when a row opens `<world>`.
"""

from __future__ import annotations

import torch

BEV_POSITIONS = ("grid", "text")

__all__ = ["BEV_POSITIONS", "cell_offsets", "grid_position_ids", "world_grid_positions"]


def cell_offsets(grid: tuple[int, int], device=None) -> torch.Tensor:
    """(3, N) offsets (dt = 0, r, c) of the raster cells n = r * W' + c of an (H', W') grid."""
    h, w = grid
    n = torch.arange(h * w, device=device)
    return torch.stack([torch.zeros_like(n), n // w, n % w])


def world_grid_positions(base: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(B,) first-current-cell text positions P -> (3, B, N) positions of the forecast cells (P+1, P+r, P+c)."""
    off = cell_offsets(grid, base.device).to(base.dtype)  # (3, N)
    off[0] += 1
    return base.view(1, -1, 1) + off[:, None, :]


def _span_starts(input_ids: torch.Tensor, marker_id: int, n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(B,) index of the first token after the first `marker_id` of each row, and (B,) whether N tokens follow."""
    hit = input_ids == marker_id
    start = hit.float().argmax(1) + 1
    ok = hit.any(1) & (start + n <= input_ids.shape[1])
    return start, ok


def grid_position_ids(positions: torch.Tensor, input_ids: torch.Tensor, bev_open_id: int, world_open_id: int,
                      grid: tuple[int, int]) -> torch.Tensor:
    """Rewrite the M-RoPE positions (3, B, T) of the N cells after `<bev>` and after `<world>` (module docstring).

    positions: transformers' positions of input_ids (B, T) (`get_rope_index`, padding-aware).
    Rows without a complete current map are left as they are; a world span is rewritten only
    when the row also has its current map (P comes from there). Returns a new tensor.
    """
    h, w = grid
    n = h * w
    out = positions.clone()
    b_idx = torch.arange(input_ids.shape[0], device=input_ids.device)
    cur, has_cur = _span_starts(input_ids, bev_open_id, n)
    if not bool(has_cur.any()):
        return out
    cells = torch.arange(n, device=input_ids.device)
    base = out[0, b_idx, cur.clamp(max=input_ids.shape[1] - 1)]  # (B,) P of every row
    off = cell_offsets(grid, input_ids.device).to(out.dtype)  # (3, N)
    rows = b_idx[has_cur]
    cols = cur[has_cur, None] + cells  # (B', N)
    out[:, rows[:, None], cols] = base[has_cur].view(1, -1, 1) + off[:, None, :]
    fut, has_fut = _span_starts(input_ids, world_open_id, n)
    has_fut = has_fut & has_cur
    if bool(has_fut.any()):
        rows = b_idx[has_fut]
        out[:, rows[:, None], fut[has_fut, None] + cells] = world_grid_positions(base[has_fut], grid)
    return out
