"""The camera BEV encoder's training (before Stage 0 when ``bev.source: camera``).

    tpsdrive train bev --config configs/camera.yaml --dataroot D --out runs/camera/bev

The encoder (`data/bev_camera.py`) reads each training keyframe's six cameras and the previous keyframe's and
predicts the CLEAN raster's map and occupancy layers (``camera_bev.targets``: the raster source with its
perception noise off and no history) through a 1 x 1 head, with a per-channel balanced BCE: positives and
negatives weigh half each (every layer is sparse; occupancy covers ~1 % of cells). The export
``<out>/camera_bev`` is what ``bev.camera_dir`` names; the head is saved with it but only trains.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..config import TPSDriveConfig, to_dict
from ..data.bev import CHANNEL_INDEX, PerceptionNoiseConfig, RasterBEVSource
from ..data.bev_camera import CameraBatch, CameraBEVEncoder, motion_vector
from ..keys import OUT_LOSS
from .loop import dataset_record, train

CAMERA_BEV_DIR = "camera_bev"


@dataclass
class _Keyframe:
    token: str
    images: torch.Tensor  # (N, 3, H_img, W_img) uint8
    intrinsics: torch.Tensor  # (N, 3, 3)
    sensor_to_ego: torch.Tensor  # (N, 4, 4)
    previous: int  # index of the previous keyframe of the scene, -1 at a scene start
    past_to_current: np.ndarray  # (3,) x, y, yaw of the previous ego frame in this one (0 without one)
    motion: np.ndarray  # (3,) `motion_vector`
    targets: torch.Tensor  # (T, H, W) uint8 in {0, 1}


class CameraFrames(torch.utils.data.Dataset):
    """A split's keyframes as (cameras at t, cameras at t - 1, clean raster targets), in memory.

    reader: a `NuScenesReader` of the split (its own BEV source is not read). Images are kept as uint8
    (6 x 144 x 256 x 3 = 0.66 MB a keyframe); the previous keyframe's are looked up, not copied.
    """

    def __init__(self, reader, cfg: TPSDriveConfig, progress: bool = False) -> None:
        cam_cfg = cfg.camera_bev
        self.dataset_id = getattr(reader, "dataset_id", None)
        self.source = getattr(reader, "dataroot", None)
        raster = RasterBEVSource(grid=cfg.bev.grid, noise=PerceptionNoiseConfig(enabled=False))
        self._target_index = [CHANNEL_INDEX[c] for c in cam_cfg.targets]
        self.frames: list[_Keyframe] = []
        items = range(len(reader))
        if progress:
            from tqdm import tqdm

            items = tqdm(items, desc="camera frames", leave=False)
        last_scene, last_pose = None, None
        for i in items:
            sample, targets = reader[i]
            batch = CameraBatch.from_cameras([sample.cameras], cam_cfg)
            rng = np.random.default_rng(0)  # the clean raster draws nothing at random
            clean = raster.render(targets.vector_map, targets.boxes, rng)[self._target_index] > 0.5
            same_scene = sample.scene_token == last_scene
            rel = sample.ego_pose.inverse().compose(last_pose) if same_scene else None
            self.frames.append(_Keyframe(
                sample.token, (batch.images[0] * 255).round().to(torch.uint8), batch.intrinsics[0], batch.sensor_to_ego[0],
                len(self.frames) - 1 if same_scene else -1,
                np.array([rel.translation[0], rel.translation[1], rel.yaw], np.float32) if rel is not None
                else np.zeros(3, np.float32),
                motion_vector(rel), torch.from_numpy(clean.astype(np.uint8))))
            last_scene, last_pose = sample.scene_token, sample.ego_pose
        if not self.frames:
            raise ValueError(f"no keyframes in split {getattr(reader, 'split', None)!r}")

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        f = self.frames[i]
        p = self.frames[f.previous] if f.previous >= 0 else f  # a scene start: the current frame stands in
        return {"current": (f.images, f.intrinsics, f.sensor_to_ego), "previous": (p.images, p.intrinsics, p.sensor_to_ego),
                "past_to_current": torch.from_numpy(f.past_to_current), "motion": torch.from_numpy(f.motion),
                "targets": f.targets}


def _frame(items: list[tuple]) -> CameraBatch:
    images, intr, ext = (torch.stack(x) for x in zip(*items))
    return CameraBatch(images.float() / 255.0, intr, ext)


def collate_cameras(items: list[dict]) -> dict:
    return {"current": _frame([it["current"] for it in items]), "previous": _frame([it["previous"] for it in items]),
            "past_to_current": torch.stack([it["past_to_current"] for it in items]),
            "motion": torch.stack([it["motion"] for it in items]), "targets": torch.stack([it["targets"] for it in items])}


def balanced_bce(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean over channels of (BCE on the positive cells + BCE on the negative cells) / 2; a channel without
    positives in the batch counts its negatives alone. logits, targets (B, T, H, W)."""
    bce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    pos = targets > 0.5
    dims = (0, 2, 3)
    n_pos, n_neg = pos.sum(dims), (~pos).sum(dims)
    l_pos = (bce * pos).sum(dims) / n_pos.clamp_min(1)
    l_neg = (bce * ~pos).sum(dims) / n_neg.clamp_min(1)
    return torch.where(n_pos > 0, 0.5 * (l_pos + l_neg), l_neg).mean()


class CameraBEVTraining(nn.Module):
    def __init__(self, encoder: CameraBEVEncoder) -> None:
        super().__init__()
        self.encoder = encoder

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        dev = next(self.encoder.parameters()).device
        feats = self.encoder.features(batch["current"].to(dev), batch["previous"].to(dev),
                                      batch["past_to_current"].to(dev), batch["motion"].to(dev))
        logits = self.encoder.head(feats)
        targets = batch["targets"].to(dev).float()
        loss = balanced_bce(logits, targets)
        with torch.no_grad():
            hit = ((logits > 0) & (targets > 0.5)).sum((0, 2, 3)).float()
            iou = hit / (((logits > 0) | (targets > 0.5)).sum((0, 2, 3)).float().clamp_min(1))
        return {OUT_LOSS: loss, "iou_mean": iou.mean()}


def train_camera_bev(cfg: TPSDriveConfig, frames: CameraFrames, out: str | Path, resume: bool = True,
                     progress: bool = True, stop_at: int | None = None) -> CameraBEVEncoder:
    """Train the encoder on `frames`; save ``<out>/camera_bev`` and return it."""
    out = Path(out)
    torch.manual_seed(cfg.stage_bev.seed)
    encoder = CameraBEVEncoder(cfg.camera_bev)
    run_config = {"data": to_dict(cfg.data), "bev_grid": to_dict(cfg.bev.grid),
                  "camera_bev": to_dict(cfg.camera_bev), "train": to_dict(cfg.stage_bev), **dataset_record(frames)}
    train(CameraBEVTraining(encoder), frames, cfg.stage_bev, out, run_config, collate=collate_cameras, resume=resume,
          progress=progress, stop_at=stop_at, on_save=lambda ckpt: encoder.save_pretrained(out / CAMERA_BEV_DIR),
          data_source=getattr(frames, "source", None), export=out / CAMERA_BEV_DIR)
    return encoder
