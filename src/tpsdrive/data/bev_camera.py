"""The camera BEV source: a learned six-camera -> BEV encoder (lift-splat-shoot with BEVFormer-style temporal fusion).

    encoder = CameraBEVEncoder(CameraBEVConfig(grid=...))          # trained by `tpsdrive train bev`
    feats = encoder.features(current, previous, past_to_current)     # (B, C, H, W) learned BEV features
    source = CameraBEVSource(encoder)                                # bev.source: camera (the reader calls it)

Why here (the data layer): the encoder is what PRODUCES B_t, the input every stage reads, exactly as the
raster source does; Stage 0-3 consume its (C, H, W) features unchanged. It is written in plain PyTorch
because no library in the project's stack ships a camera -> BEV encoder (mmdet3d's BEVFormer / LSS need
mmcv's CUDA ops); the formulas are those of Lift-Splat-Shoot (Philion & Fidler, ECCV 2020) and the temporal
alignment that of BEVFormer (Li et al., ECCV 2022).

Frames and shapes (B samples, N cameras, D depth bins, (h, w) the image feature map = image / ``stride``):

1. **Lift.** A small CNN maps each image (3, H_img, W_img) to per-pixel depth logits (D) and context
   features (C_img) on the (h, w) map. Feature pixel (i, j) is the image point u = stride j, v = stride i
   (the centre of its receptive field, a test); at depth d (the camera's z, bin centres ``depth_bins``) it is the camera
   point d K^-1 (u, v, 1), taken into the ego frame at t by the camera's ``sensor_to_ego``.
2. **Splat.** Each of the N D h w points carries softmax(depth)_d x context (C_img) and is summed into the
   BEV cell that holds its (x, y) (data/bev.py's grid convention: row 0 the front edge, col 0 the left
   edge; points outside the grid are dropped). A conv trunk turns the (C_img, H, W) sum into C features.
3. **Temporal fusion** (``temporal``). The previous keyframe's single-frame features (its own cameras, in
   its own ego frame) are warped into the current ego frame with the ego poses (bilinear ``grid_sample``;
   cells that come from outside the old grid read 0), concatenated with the current ones and fused by a
   conv; with no previous keyframe (a scene start) the current features stand in (BEVFormer's choice).
   In training the previous frame's features take no gradient (BEVFormer's history BEV is computed under
   no_grad too).
   The ego motion over [t - 0.5 s, t] (vx, vy in m/s / 10, yaw rate in rad/s) enters every cell through
   a linear layer, as BEVFormer adds the CAN bus to every BEV query. Only data up to t is read.
4. **Training targets** (`training/stage_bev.py`): the clean raster's map and occupancy layers of the
   keyframe (``targets``), predicted from the features by a 1 x 1 conv head, balanced BCE. The head is
   for training only; the source returns the C learned features ``cam00 .. cam{C-1}``.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..constants import CAMERA_CHANNELS, KEYFRAME_DT_S
from ..frames import Pose
from ..fileio import FileFormatError, read_json
from ..pretrained import CONFIG_NAME, PreTrained, state_sha256
from ..types import CameraImage
from .bev import MAP_CHANNELS, OCCUPANCY_CHANNELS, BEVGridConfig, SensorBEVSource, ego_motion

@dataclass(frozen=True)
class CameraBEVConfig:
    """Configuration of `CameraBEVEncoder` (module docstring).

    grid: the output BEV grid (must equal bev.grid). cameras: the channels read, in order.
    image_size: (H_img, W_img) the encoder reads; an image of another size (real nuScenes' 1600 x 900) is
        resized to it and its intrinsics scaled to match (`resize_camera`).
    stride: image / feature-map ratio (a power of 2; the CNN halves log2(stride) times).
    depth_min_m / depth_max_m / depth_bins: the D depth-bin centres, evenly spaced.
    image_channels: C_img, the lifted context features. bev_channels: C, the output features.
    hidden_channels: the image CNN's width. temporal: fuse the previous keyframe's features.
    targets: raster channels the training head predicts (map and occupancy layers).
    """

    grid: BEVGridConfig = field(default_factory=BEVGridConfig)
    cameras: tuple[str, ...] = CAMERA_CHANNELS
    image_size: tuple[int, int] = (144, 256)
    stride: int = 8
    depth_min_m: float = 1.0
    depth_max_m: float = 50.0
    depth_bins: int = 48
    image_channels: int = 32
    bev_channels: int = 32
    hidden_channels: int = 48
    temporal: bool = True
    targets: tuple[str, ...] = MAP_CHANNELS + OCCUPANCY_CHANNELS

    def __post_init__(self) -> None:
        if self.stride < 1 or self.stride & (self.stride - 1):
            raise ValueError(f"CameraBEVConfig: {self.stride=} must be a power of 2")
        if any(s % self.stride for s in self.image_size) or min(self.image_size) < self.stride:
            raise ValueError(f"CameraBEVConfig: image_size={self.image_size} must be multiples of stride={self.stride}")
        if not 0 < self.depth_min_m < self.depth_max_m:
            raise ValueError(f"CameraBEVConfig: {self.depth_min_m=} and {self.depth_max_m=} must satisfy 0 < min < max")
        if self.depth_bins < 1:
            raise ValueError(f"CameraBEVConfig: {self.depth_bins=} must be >= 1")
        for name in ("image_channels", "bev_channels", "hidden_channels"):
            if getattr(self, name) < 1:
                raise ValueError(f"CameraBEVConfig: {name}={getattr(self, name)} must be >= 1")
        unknown = [c for c in self.cameras if c not in CAMERA_CHANNELS]
        if unknown or not self.cameras:
            raise ValueError(f"CameraBEVConfig: cameras {list(self.cameras)}, expected a subset of {CAMERA_CHANNELS}")
        bad = [t for t in self.targets if t not in MAP_CHANNELS + OCCUPANCY_CHANNELS]
        if bad or not self.targets:
            raise ValueError(f"CameraBEVConfig: targets {bad or '[]'} must be raster map / occupancy channels")

    @property
    def channel_names(self) -> tuple[str, ...]:
        return tuple(f"cam{i:02d}" for i in range(self.bev_channels))

    @property
    def depth_centres(self) -> np.ndarray:
        return np.linspace(self.depth_min_m, self.depth_max_m, self.depth_bins)


EXPORT_DIR = "camera_bev"  # the `train bev` output's export (training/stage_bev.py writes it)


def encoder_dir(directory: str | Path) -> Path:
    """The encoder export of a `train bev` output directory, or ``directory`` itself when it is one."""
    d = Path(directory)
    return d / EXPORT_DIR if (d / EXPORT_DIR / CONFIG_NAME).is_file() else d


def camera_bev_config(directory: str | Path) -> CameraBEVConfig:
    """The `CameraBEVConfig` a saved encoder was trained with (one-line errors naming the file)."""
    from ..configio import build

    path = encoder_dir(directory) / CONFIG_NAME
    meta = read_json(path, dict)
    if meta.get("class") != CameraBEVEncoder.__name__:
        raise FileFormatError(f"{path}: a {meta.get('class')!r} checkpoint, expected a CameraBEVEncoder "
                              "(`tpsdrive train bev --out DIR` writes DIR/camera_bev)")
    return build(CameraBEVConfig, meta.get("config", {}))


def load_camera_source(directory: str | Path, grid: BEVGridConfig) -> CameraBEVSource:
    """The camera BEV source of a saved encoder; its grid must equal ``grid`` (bev.grid)."""
    encoder = CameraBEVEncoder.from_pretrained(encoder_dir(directory))
    if encoder.config.grid != grid:
        raise ValueError(f"{encoder_dir(directory)}: the encoder's grid {encoder.config.grid} differs from the config's "
                         f"bev.grid {grid}")
    return CameraBEVSource(encoder)


def _block(c_in: int, c_out: int, stride: int = 1) -> nn.Sequential:
    groups = next(g for g in (8, 4, 2, 1) if c_out % g == 0)
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), nn.GroupNorm(groups, c_out), nn.ReLU())


def resize_camera(image: torch.Tensor, intrinsic: torch.Tensor, size: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """An image (3, H, W) resized to ``size`` = (H', W') and its (3, 3) intrinsics K made to match.

    Pixel centres stay aligned (torch's ``align_corners=False``): image point u maps to u' = s (u + 0.5) - 0.5
    with s = W' / W (rows alike with H' / H), so K' = [[s_x, 0, (s_x - 1) / 2], [0, s_y, (s_y - 1) / 2],
    [0, 0, 1]] K. Shrinking averages each output pixel's footprint (``area``: no aliasing, exact for whole
    factors); enlarging is bilinear.
    """
    (h, w), (h2, w2) = image.shape[1:], size
    sy, sx = h2 / h, w2 / w
    if sx <= 1 and sy <= 1:
        out = F.interpolate(image[None], size=(h2, w2), mode="area")[0]
    else:
        out = F.interpolate(image[None], size=(h2, w2), mode="bilinear", align_corners=False)[0]
    scale = torch.tensor([[sx, 0.0, (sx - 1) / 2], [0.0, sy, (sy - 1) / 2], [0.0, 0.0, 1.0]], dtype=intrinsic.dtype)
    return out, scale @ intrinsic


@dataclass
class CameraBatch:
    """One frame of B samples' N cameras as tensors: images (B, N, 3, H_img, W_img) float in [0, 1],
    intrinsics (B, N, 3, 3), sensor_to_ego (B, N, 4, 4) camera -> that frame's ego."""

    images: torch.Tensor
    intrinsics: torch.Tensor
    sensor_to_ego: torch.Tensor

    @classmethod
    def from_cameras(cls, frames: list[dict[str, CameraImage]], config: CameraBEVConfig) -> CameraBatch:
        """Stack B samples' ``{channel: CameraImage}`` (the reader's ``Sample.cameras``) in ``config.cameras`` order."""
        images, intr, ext = [], [], []
        for cams in frames:
            for ch in config.cameras:
                cam = cams[ch]
                image = torch.from_numpy(np.ascontiguousarray(cam.image)).permute(2, 0, 1).float()  # (3, H, W)
                intrinsic = torch.as_tensor(cam.intrinsic, dtype=torch.float32)
                if tuple(image.shape[1:]) != tuple(config.image_size):
                    image, intrinsic = resize_camera(image, intrinsic, config.image_size)
                images.append(image)
                intr.append(intrinsic)
                m = np.eye(4)
                m[:3, :3], m[:3, 3] = cam.sensor_to_ego.rotation, cam.sensor_to_ego.translation
                ext.append(torch.as_tensor(m, dtype=torch.float32))
        b, n = len(frames), len(config.cameras)
        return cls(torch.stack(images).view(b, n, 3, *config.image_size) / 255.0,
                   torch.stack(intr).view(b, n, 3, 3), torch.stack(ext).view(b, n, 4, 4))

    def to(self, device) -> CameraBatch:
        return CameraBatch(self.images.to(device), self.intrinsics.to(device), self.sensor_to_ego.to(device))


def motion_vector(past_to_current: Pose | None, dt_s: float = KEYFRAME_DT_S) -> np.ndarray:
    """(3,) the encoder's motion input: `bev.ego_motion` over [t - dt, t] (the raster's ego-motion planes' values);
    0 without a past."""
    return np.zeros(3, dtype=np.float32) if past_to_current is None else ego_motion(past_to_current, dt_s)


def warp_theta(past_to_current: torch.Tensor, grid: BEVGridConfig) -> torch.Tensor:
    """(B, 2, 3) ``affine_grid`` matrices that sample a past-frame BEV at the current frame's cells.

    past_to_current: (B, 3) (x, y, yaw) of the past ego frame in the current one. With the grid convention,
    a cell's normalised ``grid_sample`` coordinates are (u, v) = (-y / y_extent, -x / x_extent).
    """
    x0, y0, yaw = past_to_current.unbind(-1)
    c, s = torch.cos(yaw), torch.sin(yaw)
    ex, ey = grid.x_extent_m, grid.y_extent_m
    # current (u, v) -> current (x, y) = (-ex v, -ey u) -> past (x', y') = R^T ((x, y) - t) -> (u', v') = (-y'/ey, -x'/ex)
    #   x' = c (x - x0) + s (y - y0),  y' = -s (x - x0) + c (y - y0)
    #   u' = -y'/ey = (s (x - x0) - c (y - y0)) / ey = (-s ex v + c ey u - s x0 + c y0) / ey
    #   v' = -x'/ex = -(c (x - x0) + s (y - y0)) / ex = (c ex v + s ey u + c x0 + s y0) / ex
    row_u = torch.stack([c, -s * ex / ey, (-s * x0 + c * y0) / ey], dim=-1)
    row_v = torch.stack([s * ey / ex, c, (c * x0 + s * y0) / ex], dim=-1)
    return torch.stack([row_u, row_v], dim=1)


class CameraBEVEncoder(PreTrained, nn.Module):
    """Six cameras (and the previous keyframe's) -> (B, C, H, W) BEV features (module docstring)."""

    config_class = CameraBEVConfig

    def __init__(self, config: CameraBEVConfig) -> None:
        super().__init__()
        self.config = config
        hid = config.hidden_channels
        layers, c = [], 3
        for _ in range(int(np.log2(config.stride))):
            layers.append(_block(c, hid, stride=2))
            c = hid
        layers.append(_block(c, hid))
        self.image_net = nn.Sequential(*layers)
        self.lift = nn.Conv2d(hid, config.depth_bins + config.image_channels, 1)
        self.bev_net = nn.Sequential(_block(config.image_channels, config.bev_channels),
                                     _block(config.bev_channels, config.bev_channels))
        self.motion = nn.Linear(3, config.bev_channels)
        fuse_in = 2 * config.bev_channels if config.temporal else config.bev_channels
        self.fuse = nn.Sequential(_block(fuse_in, config.bev_channels), nn.Conv2d(config.bev_channels, config.bev_channels, 3, 1, 1))
        self.head = nn.Conv2d(config.bev_channels, len(config.targets), 1)  # training only
        self.register_buffer("depths", torch.as_tensor(config.depth_centres, dtype=torch.float32), persistent=False)

    # -- the single-frame path ------------------------------------------------------------------------
    def lifted_points(self, frame: CameraBatch, h: int, w: int) -> torch.Tensor:
        """(B, N, D, h, w, 3) ego-frame points of feature pixel (i, j) at each depth-bin centre (module docstring)."""
        dev = frame.images.device
        s = self.config.stride
        v, u = torch.meshgrid(torch.arange(h, device=dev) * float(s), torch.arange(w, device=dev) * float(s), indexing="ij")
        pix = torch.stack([u, v, torch.ones_like(u)], dim=-1)  # (h, w, 3)
        rays = torch.einsum("bnij,hwj->bnhwi", torch.linalg.inv(frame.intrinsics), pix)  # z = 1
        pts = rays[:, :, None] * self.depths[None, None, :, None, None, None]  # (B, N, D, h, w, 3) camera frame
        rot, trans = frame.sensor_to_ego[..., :3, :3], frame.sensor_to_ego[..., :3, 3]
        return torch.einsum("bnij,bndhwj->bndhwi", rot, pts) + trans[:, :, None, None, None]

    def _cells(self, frame: CameraBatch, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, D, h, w) flat BEV cell index of every lifted point, and whether it lies inside the grid."""
        grid = self.config.grid
        ego = self.lifted_points(frame, h, w)
        row = torch.floor((grid.x_extent_m - ego[..., 0]) / grid.resolution_m).long()
        col = torch.floor((grid.y_extent_m - ego[..., 1]) / grid.resolution_m).long()
        inside = (row >= 0) & (row < grid.height) & (col >= 0) & (col < grid.width)
        return row * grid.width + col, inside

    def single(self, frame: CameraBatch) -> torch.Tensor:
        """(B, C, H, W) features of one frame's cameras, in that frame's ego frame (lift, splat, BEV trunk)."""
        cfg, grid = self.config, self.config.grid
        b, n = frame.images.shape[:2]
        x = self.lift(self.image_net(frame.images.flatten(0, 1) - 0.5))  # (B N, D + C_img, h, w)
        h, w = x.shape[-2:]
        depth = x[:, :cfg.depth_bins].softmax(1).view(b, n, cfg.depth_bins, h, w)
        context = x[:, cfg.depth_bins:].view(b, n, cfg.image_channels, h, w)
        cell, inside = self._cells(frame, h, w)
        # (B, N, D, h, w, C_img) in point order, summed into (B H W + 1) rows: points outside the grid go to the last
        # row, which is dropped (cheaper than gathering the inside points)
        values = depth[..., None] * context.permute(0, 1, 3, 4, 2)[:, :, None]
        cells = b * grid.height * grid.width
        flat = torch.arange(b, device=x.device).view(b, 1, 1, 1, 1) * (grid.height * grid.width) + cell
        flat = torch.where(inside, flat, torch.full_like(flat, cells))
        bev = torch.zeros(cells + 1, cfg.image_channels, dtype=values.dtype, device=x.device)
        bev.index_add_(0, flat.reshape(-1), values.reshape(-1, cfg.image_channels))
        bev = bev[:cells].view(b, grid.height, grid.width, cfg.image_channels).permute(0, 3, 1, 2)
        return self.bev_net(bev)

    # -- temporal fusion and the output ---------------------------------------------------------------
    def fuse_frames(self, current: torch.Tensor, previous: torch.Tensor | None, past_to_current: torch.Tensor,
                    motion: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) features at t from the single-frame features at t and at t - 1 (None: the current stands
        in). past_to_current (B, 3) x, y, yaw; motion (B, 3) `motion_vector`s."""
        if self.config.temporal:
            if previous is None:
                previous = current
            else:
                grid = F.affine_grid(warp_theta(past_to_current, self.config.grid), list(previous.shape), align_corners=False)
                previous = F.grid_sample(previous, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
            current = torch.cat([current, previous], dim=1)
        return self.fuse(current) + self.motion(motion)[:, :, None, None]

    def features(self, current: CameraBatch, previous: CameraBatch | None, past_to_current: torch.Tensor,
                 motion: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W): the source's output (no previous frame: pass None for the whole batch). The previous frame's
        features take no gradient, as BEVFormer obtains its history BEV under no_grad: half the training cost."""
        prev = None
        if previous is not None and self.config.temporal:
            with torch.no_grad():
                prev = self.single(previous)
        return self.fuse_frames(self.single(current), prev, past_to_current, motion)


class CameraBEVSource(SensorBEVSource):
    """``bev.source: camera``: the reader hands it each keyframe's cameras (and the previous keyframe's, by a
    callback, only when it is not cached) and gets the encoder's (C, H, W) features. The single-frame features
    of the last keyframes are kept, so reading a scene in order runs the image path once per keyframe."""

    def __init__(self, encoder: CameraBEVEncoder, cache_size: int = 4) -> None:
        self.encoder = encoder.eval()
        self.config = encoder.config
        self.grid = encoder.config.grid
        self._cache: dict[str, torch.Tensor] = {}
        self._cache_size = cache_size

    @property
    def channel_names(self) -> tuple[str, ...]:
        return self.config.channel_names

    @functools.cached_property
    def identity(self) -> str:
        """What the maps are: the encoder's weights hash (the reader's dataset_id records it)."""
        return f"camera encoder {state_sha256(self.encoder.state_dict())}"

    @torch.no_grad()
    def _single(self, token: str, cameras) -> torch.Tensor:
        if token not in self._cache:
            dev = next(self.encoder.parameters()).device
            self._cache[token] = self.encoder.single(CameraBatch.from_cameras([cameras()], self.config).to(dev))
            while len(self._cache) > self._cache_size:
                self._cache.pop(next(iter(self._cache)))
        return self._cache[token]

    @torch.no_grad()
    def from_cameras(self, token: str, cameras: dict[str, CameraImage], previous_token: str | None = None,
                     previous_cameras=None, past_to_current: Pose | None = None) -> np.ndarray:
        """(C, H, W) float32 B_t. previous_cameras: a callable giving the previous keyframe's cameras (in its ego
        frame), called only on a cache miss; past_to_current: that frame in the current one."""
        cur = self._single(token, lambda: cameras)
        prev = None
        if previous_token is not None and self.config.temporal:
            prev = self._single(previous_token, previous_cameras)
        p = past_to_current
        rel = torch.tensor([[p.translation[0], p.translation[1], p.yaw]] if p is not None else [[0.0, 0.0, 0.0]],
                           dtype=torch.float32, device=cur.device)
        motion = torch.from_numpy(motion_vector(p))[None].to(cur.device)
        return self.encoder.fuse_frames(cur, prev, rel, motion)[0].cpu().numpy().astype(np.float32)
