"""The head that scores a tokenizer's forecasts: a copy of the frozen Stage-0 head fine-tuned on decoded BEV.

    tuned = finetune_head(cfg, head, train_frames, out_dir, tokenizer, levels)   # cfg.head_finetune's budget

The paper scores future-frame detection with a head fine-tuned on the tokenizer's decoded features
(the frozen head was trained on raw BEV and reads decoded maps worse); the frozen head stays frozen and
is reported beside it. One definition for the demo, `tpsdrive train head`, and both ablations.
`tokenizer=None` fine-tunes on the raw BEV (the tokenizer ablation's reference gets the same budget).
Frames: B (C, H, W) BEV maps of the ego frame at t (`BEVFrames`), decoded with `levels` levels.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from pathlib import Path

import torch

from ..data.datasets import BEVFrames
from ..keys import BEV
from ..perception.centerpoint import CenterPointHead
from ..tokenizer.model import AgentCentricTokenizer
from .stage0_detector import train_detector

__all__ = ["DecodedFrames", "decode_all", "finetune_head", "stack_bev"]


class DecodedFrames(torch.utils.data.Dataset):
    """The same frames with the BEV replaced by a tokenizer's decode(encode(BEV))."""

    def __init__(self, frames: BEVFrames, decoded: torch.Tensor) -> None:
        self.frames, self.decoded = frames, decoded

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        return {**self.frames[i], BEV: self.decoded[i]}


@torch.no_grad()
def decode_all(tokenizer: AgentCentricTokenizer, bev: torch.Tensor | Sequence[torch.Tensor], levels: int,
               batch: int = 16) -> torch.Tensor:
    """N BEV maps -> (N, C, H, W) decode(encode(BEV)) with the first `levels` levels, in batches of `batch`.

    bev: a stacked (N, C, H, W) tensor, or a sequence of N (C, H, W) maps (stacked one batch at a time, so the
    caller's frames are not copied whole). The output is written into one preallocated tensor: the peak is the
    output and one batch (concatenating the chunks held them twice: on the learn preset, with the stacked copy,
    ~10 GB for 1,248 frames of 50 x 100 x 100).
    """
    n = len(bev)
    if n == 0:
        raise ValueError("decode_all: no BEV maps to decode")
    tokenizer.eval()
    out: torch.Tensor | None = None
    for i in range(0, n, batch):
        x = bev[i:i + batch] if torch.is_tensor(bev) else torch.stack(list(bev[i:i + batch]))
        y = tokenizer.decode(tokenizer.encode(x, levels=levels), levels=levels)
        if out is None:
            out = y.new_empty((n, *y.shape[1:]))
        out[i:i + len(y)] = y
    return out


def stack_bev(frames: BEVFrames) -> torch.Tensor:
    """(N, C, H, W) the frames' BEV maps."""
    return torch.stack([f.bev for f in frames.frames])


def finetune_head(cfg, head: CenterPointHead, frames: BEVFrames, out: str | Path,
                  tokenizer: AgentCentricTokenizer | None = None, levels: int | None = None,
                  bev: torch.Tensor | None = None, progress: bool = True, resume: bool = True) -> CenterPointHead:
    """A copy of `head` trained for `cfg.head_finetune` on `frames` decoded by `tokenizer` (module docstring).

    levels: decode levels (default: the tokenizer's trained ones, `default_levels`). bev: the frames' stacked
    BEV when the caller has it (`stack_bev(frames)`; else the frames' maps are read batch by batch). `head`
    itself is untouched; the copy is saved in `out` (`<out>/detector`, resumed from `<out>`'s checkpoint unless
    `resume=False`).
    """
    data = frames
    if tokenizer is not None:
        levels = tokenizer.default_levels if levels is None else levels
        maps = [f.bev for f in frames.frames] if bev is None else bev
        data = DecodedFrames(frames, decode_all(tokenizer, maps, levels))
    tuned = copy.deepcopy(head).unfreeze()
    train_detector(cfg, data, Path(out), head=tuned, resume=resume, progress=progress, train_cfg=cfg.head_finetune)
    return tuned
