"""Stage 0: train the CenterPoint head on current-frame BEV; afterwards it is frozen.

    tpsdrive train detector --config configs/demo.yaml --out runs/demo/stage0

setup (data, head) -> train (the shared loop) -> save (`<out>/detector`, save_pretrained).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from ..config import TPSDriveConfig, to_dict
from ..data.datasets import BEVFrames, collate_bev
from ..keys import BEV, BOXES
from ..perception.centerpoint import CenterPointHead
from .loop import dataset_record, train

DETECTOR_DIR = "detector"


class DetectorTraining(nn.Module):
    """Wraps the head: `forward` = CenterPoint losses against the batch's GT boxes."""

    def __init__(self, head: CenterPointHead) -> None:
        super().__init__()
        self.head = head

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        bev = batch[BEV]
        outputs = self.head(bev)
        return self.head.loss(outputs, self.head.build_targets(batch[BOXES], bev.device))


def build_head(cfg: TPSDriveConfig) -> CenterPointHead:
    return CenterPointHead(cfg.detector)


def load_detector(directory: str | Path) -> CenterPointHead:
    return CenterPointHead.from_pretrained(directory)


def train_detector(cfg: TPSDriveConfig, frames: BEVFrames, out: str | Path, head: CenterPointHead | None = None,
                   resume: bool = True, progress: bool = True, stop_at: int | None = None,
                   train_cfg=None) -> CenterPointHead:
    """Train a head on `frames` (a fresh one, or continue `head`, e.g. to fine-tune a copy); save and return it."""
    out = Path(out)
    if head is None:
        torch.manual_seed(train_cfg.seed if train_cfg is not None else cfg.stage0.seed)  # the same init every run
        head = build_head(cfg)
    module = DetectorTraining(head)
    train_cfg = train_cfg or cfg.stage0
    run_config = {"data": to_dict(cfg.data), "bev": to_dict(cfg.bev), "detector": to_dict(head.config),
                  "train": to_dict(train_cfg), **dataset_record(frames)}
    train(module, frames, train_cfg, out, run_config, collate=collate_bev, resume=resume, progress=progress,
          stop_at=stop_at, on_save=lambda ckpt: head.save_pretrained(out / DETECTOR_DIR),
          data_source=getattr(frames, "source", None), export=out / DETECTOR_DIR)
    return head
