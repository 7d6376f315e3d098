"""Torch datasets over the nuScenes reader, one per training stage, and their collate functions.

`BEVFrames` holds, for every keyframe of a split, the BEV B_t (from the reader's BEV source),
the GT boxes at t in the ego frame, the sample token and the ego pose — what Stage 0 (the
detector) and Stage 1 (the tokenizer) train and evaluate on. It is built once in memory
(a 10-scene demo world at 22 x 100 x 100: ~90 MB float32; C grows with the BEV history).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from ..frames import Pose
from ..keys import BEV, BOXES, INDEX, TOKENS
from ..types import Boxes


@dataclass
class BEVFrame:
    token: str
    bev: torch.Tensor  # (C, H, W) float32
    boxes: Boxes  # GT at t, ego frame at t
    ego_pose: Pose  # ego -> global at t


class BEVFrames(torch.utils.data.Dataset):
    """Keyframes of one split as (BEV, GT boxes). `reader` must have a BEV source attached."""

    def __init__(self, reader, progress: bool = False) -> None:
        # what the frames are and where they were read (training runs record both: `training.loop.train`)
        self.dataset_id: dict | None = getattr(reader, "dataset_id", None)
        self.source: str | None = os.path.realpath(reader.dataroot) if hasattr(reader, "dataroot") else None
        self.frames: list[BEVFrame] = []
        items = range(len(reader))
        if progress:
            from tqdm import tqdm

            items = tqdm(items, desc="BEV frames", leave=False)
        for i in items:
            sample, targets = reader[i]
            if sample.bev is None:
                raise ValueError("BEVFrames needs a reader with a bev_source")
            self.frames.append(BEVFrame(sample.token, torch.from_numpy(np.ascontiguousarray(sample.bev)),
                                        targets.boxes, sample.ego_pose))
        if not self.frames:
            raise ValueError(f"no keyframes in split {getattr(reader, 'split', None)!r}")

    def __len__(self) -> int:
        return len(self.frames)

    def __getitem__(self, i: int) -> dict:
        f = self.frames[i]
        return {BEV: f.bev, BOXES: f.boxes, TOKENS: f.token, INDEX: i}

    @property
    def bev_shape(self) -> tuple[int, int, int]:
        return tuple(self.frames[0].bev.shape)


def make_bev_source(bev_cfg):
    """The BEV source of a `BEVConfig`: the raster source, wrapped in a `TemporalBEVSource` when
    ``bev_cfg.history.enabled``, the precomputed maps of ``bev_cfg.features_dir`` or the camera encoder of
    ``bev_cfg.camera_dir``. Its channel_names equal
    ``bev_cfg.channel_names``."""
    from .bev import RasterBEVSource, TemporalBEVSource

    if bev_cfg.source == "precomputed":
        from .bev_precomputed import PrecomputedBEVSource

        return PrecomputedBEVSource(bev_cfg.features_dir, bev_cfg.grid)
    if bev_cfg.source == "camera":
        from .bev_camera import load_camera_source

        if not bev_cfg.camera_dir:
            raise ValueError("bev.source=camera needs bev.camera_dir: train the encoder first (`tpsdrive train bev "
                             "--out DIR`, or `tpsdrive train all`, which trains it into <out>/bev)")

        return load_camera_source(bev_cfg.camera_dir, bev_cfg.grid)
    source = RasterBEVSource(grid=bev_cfg.grid, noise=bev_cfg.noise)
    return TemporalBEVSource(source, bev_cfg.history) if bev_cfg.history.enabled else source


def make_reader(cfg, dataroot: str, split: str | None, with_bev: bool = True):
    """The reader of a config: its version, Δt, map crop and BEV source (`make_bev_source`; none when not
    ``with_bev``: samples then carry no BEV). ``data.format: navsim`` reads NAVSIM logs (`navsim_reader`)."""
    if cfg.data.format == "navsim":
        return navsim_reader(cfg, dataroot, split, with_bev)
    from .nuscenes import NuScenesReader

    return NuScenesReader(str(dataroot), cfg.data.version, split=split,
                          bev_source=make_bev_source(cfg.bev) if with_bev else None,
                          delta_keyframes=cfg.data.delta_keyframes, map_radius_m=cfg.data.map_radius_m,
                          seed=cfg.data.seed, require_maps=cfg.data.require_maps)


def navsim_reader(cfg, dataroot: str, split: str | None, with_bev: bool = True):
    """A NavsimReader (data/navsim.py) of the config's NAVSIM settings: the split's logs filtered by the scene
    filter named for it (data.train_scene_filter for data.train_split, data.val_scene_filter for data.val_split),
    nuPlan's maps from data.maps_root, the BEV source of the config. No camera images: the camera BEV encoder is
    trained on the nuScenes rig and refused by the reader."""
    from .navsim import NavsimReader
    from .navsim_logs import SceneFilter, load_scene_filter

    if split is None:
        raise ValueError("data.format=navsim needs a split (a navsim_logs/<split> directory), got none")
    d = cfg.data
    path = d.train_scene_filter if split == d.train_split else d.val_scene_filter if split == d.val_split else ""
    scene_filter = load_scene_filter(path) if path else SceneFilter()
    return NavsimReader(str(dataroot), split, scene_filter, images=False, delta_keyframes=d.delta_keyframes,
                        maps_root=d.maps_root or None, map_radius_m=d.map_radius_m,
                        bev_source=make_bev_source(cfg.bev) if with_bev else None, seed=d.seed)


def collate_bev(items: list[dict]) -> dict:
    """bev (B, C, H, W); boxes, tokens, index as lists."""
    return {BEV: torch.stack([it[BEV] for it in items]), BOXES: [it[BOXES] for it in items],
            TOKENS: [it[TOKENS] for it in items], INDEX: [it[INDEX] for it in items]}
