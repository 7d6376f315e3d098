"""CenterPoint-style BEV detection head in plain PyTorch (the paper's frozen "CenterPoint3D" head, Sec. 3.2).

The head turns a BEV feature map (B, C, H, W) into per-class centre heatmaps and per-cell box
regressions (Yin et al., CVPR 2021, "Center-based 3D Object Detection and Tracking"; targets and
focal loss follow Zhou et al., 2019, "Objects as Points"). In TPS-Drive it is pretrained on BEV
features, then FROZEN (`CenterPointHead.freeze`) and used as task guidance for the tokenizer:
L_hm and L_box of Eq. (primary_loss) are `CenterPointHead.loss` evaluated on the decoder's output,
so gradients must flow through the frozen head into its INPUT.

Frames and cells
----------------
Boxes are in the ego frame at the BEV's time (x forward, y left, z up; metres, rad, m/s). The head
predicts on an "output grid": the BEV grid coarsened by ``out_stride`` — a `BEVGridConfig` with the
same extents and resolution ``resolution_m * out_stride`` (`CenterPointConfig.output_grid`), so
the one cell <-> xy convention of `tpsdrive.data.bev` (`xy_to_cell` / `cell_to_xy`) applies unchanged:
row 0 at the front edge, col 0 at the left edge, cell (i, j)'s centre at continuous (row, col) = (i, j).

Regression channels (`REGRESSION_CHANNELS`, at the box's centre cell (i, j) of the output grid):

    0 d_row   continuous row - i, output-grid cells, in [-0.5, 0.5)   (the "dx" sub-cell offset)
    1 d_col   continuous col - j, output-grid cells, in [-0.5, 0.5)   (the "dy" sub-cell offset)
    2 z       box centre z, metres (ego frame)
    3 log_l   log(length / 1 m)
    4 log_w   log(width / 1 m)
    5 log_h   log(height / 1 m)
    6 sin_yaw sin(yaw), yaw about +z, 0 along +x (ego frame)
    7 cos_yaw cos(yaw)
    8 vx      m/s, ego frame
    9 vy      m/s, ego frame

Note d_row / d_col are in CELL units along rows / cols (row grows with -x, col with -y); `decode`
maps them back to metres through `cell_to_xy`, never by hand.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..constants import DETECTION_CLASSES
from ..data.bev import CHANNELS, BEVGridConfig, cell_to_xy, xy_to_cell
from ..keys import BOX_MASK, CLASS_INDEX, HEATMAP, INDICES, LOSS_BOX, LOSS_HEATMAP, OUT_LOSS, REGRESSION
from ..pretrained import PreTrained
from ..types import Boxes

REGRESSION_CHANNELS = ("d_row", "d_col", "z", "log_l", "log_w", "log_h", "sin_yaw", "cos_yaw", "vx", "vy")

# (the keys of forward's outputs, build_targets' targets and loss's losses are in tpsdrive.keys)

_MIN_SIZE_M = 1e-3  # sizes are clamped to this before the log (degenerate boxes)
_PROB_EPS = 1e-4  # focal loss clamps sigmoid to [eps, 1 - eps] (CenterPoint practice)
_HEATMAP_BIAS_INIT = -2.19  # = -log((1 - 0.1) / 0.1): initial sigmoid ~0.1 (CenterNet focal-loss practice)


@dataclass(frozen=True)
class CenterPointConfig:
    """Configuration of `CenterPointHead`.

    in_channels: C of the BEV input (22 = len(tpsdrive.data.bev.CHANNELS) for the raster BEV; `TPSDriveConfig`
        sets it from bev.channel_names, history channels included).
    hidden_channels: width of the conv trunk and of both branches.
    num_blocks: depth of the shared trunk, in (3x3 conv + norm + ReLU) blocks; the first one has stride
        ``out_stride``.
    norm: 'batch' (BatchNorm2d, CenterPoint's choice) or 'group' (GroupNorm, batch-size independent).
    group_norm_groups: number of groups when ``norm == 'group'``; must divide hidden_channels.
    grid: the BEV grid of the input (H, W rows / cols; ego frame).
    out_stride: heatmap resolution relative to the BEV: 1 (same grid) or 2 (H/2, W/2).
    classes: detection classes, one heatmap channel each, a subset of DETECTION_CLASSES in any order;
        GT boxes of other classes are ignored.
    gaussian_overlap: min_overlap of the CenterNet Gaussian radius (`gaussian_radius`), in (0, 1).
    min_radius: lower bound of the Gaussian radius, output-grid cells.
    max_objects: target slots per sample; boxes beyond the first max_objects (in input order) are dropped.
    top_k: `decode` keeps at most this many detections per sample (over classes x cells).
    score_threshold: `decode` keeps detections with sigmoid score > this.
    nms_kernel: odd max-pool kernel (cells) for peak picking in `decode`.
    hm_weight: weight of the focal heatmap loss in ``loss``.
    box_weight: weight of the L1 box loss in ``loss``.
    code_weights: per-regression-channel L1 weights, in `REGRESSION_CHANNELS` order (CenterPoint's
        nuScenes default: 1 everywhere, 0.2 for the velocity).
    """

    in_channels: int = len(CHANNELS)
    hidden_channels: int = 64
    num_blocks: int = 3
    norm: str = "batch"
    group_norm_groups: int = 8
    grid: BEVGridConfig = field(default_factory=BEVGridConfig)
    out_stride: int = 1
    classes: tuple[str, ...] = DETECTION_CLASSES
    gaussian_overlap: float = 0.1
    min_radius: int = 2
    max_objects: int = 128
    top_k: int = 100
    score_threshold: float = 0.1
    nms_kernel: int = 3
    hm_weight: float = 1.0
    box_weight: float = 0.25
    code_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.2, 0.2)

    def __post_init__(self) -> None:
        for name in ("in_channels", "hidden_channels", "num_blocks", "max_objects", "top_k"):
            if getattr(self, name) < 1:
                raise ValueError(f"CenterPointConfig: {name}={getattr(self, name)} must be >= 1")
        if self.norm not in ("batch", "group"):
            raise ValueError(f"CenterPointConfig: {self.norm=} must be 'batch' or 'group'")
        if self.norm == "group" and (self.group_norm_groups < 1 or self.hidden_channels % self.group_norm_groups):
            raise ValueError(
                f"CenterPointConfig: {self.group_norm_groups=} must divide {self.hidden_channels=}"
            )
        if self.out_stride not in (1, 2):
            raise ValueError(f"CenterPointConfig: {self.out_stride=} must be 1 or 2")
        if self.grid.height % self.out_stride or self.grid.width % self.out_stride:
            raise ValueError(
                f"CenterPointConfig: grid shape {self.grid.shape} is not divisible by {self.out_stride=}"
            )
        if not self.classes or len(set(self.classes)) != len(self.classes) or any(
            c not in DETECTION_CLASSES for c in self.classes
        ):
            raise ValueError(
                f"CenterPointConfig: {self.classes=} must be distinct names from DETECTION_CLASSES"
            )
        if not 0.0 < self.gaussian_overlap < 1.0:
            raise ValueError(f"CenterPointConfig: {self.gaussian_overlap=} must be in (0, 1)")
        if self.min_radius < 0:
            raise ValueError(f"CenterPointConfig: {self.min_radius=} must be >= 0")
        if not 0.0 <= self.score_threshold < 1.0:
            raise ValueError(f"CenterPointConfig: {self.score_threshold=} must be in [0, 1)")
        if self.nms_kernel < 1 or self.nms_kernel % 2 == 0:
            raise ValueError(f"CenterPointConfig: {self.nms_kernel=} must be an odd integer >= 1")
        if self.hm_weight < 0 or self.box_weight < 0:
            raise ValueError(f"CenterPointConfig: {self.hm_weight=} and {self.box_weight=} must be >= 0")
        if len(self.code_weights) != len(REGRESSION_CHANNELS) or any(w < 0 for w in self.code_weights):
            raise ValueError(
                f"CenterPointConfig: {self.code_weights=} needs {len(REGRESSION_CHANNELS)} values >= 0 "
                f"({REGRESSION_CHANNELS})"
            )

    @property
    def num_classes(self) -> int:
        """K: heatmap channels."""
        return len(self.classes)

    @property
    def output_grid(self) -> BEVGridConfig:
        """The grid of the heatmap / regression maps: same extents, ``out_stride`` times coarser cells."""
        return BEVGridConfig(self.grid.x_extent_m, self.grid.y_extent_m, self.grid.resolution_m * self.out_stride)


def gaussian_radius(length_cells: torch.Tensor, width_cells: torch.Tensor, min_overlap: float) -> torch.Tensor:
    """CenterNet's Gaussian radius (cells, float) of boxes (length_cells, width_cells), each (...,).

    The classic formula (CornerNet / CenterNet / CenterPoint): the smallest of the three roots
    r = (b + sqrt(b^2 - 4ac)) / 2 of the corner-shift cases, with h, w the box's extents in cells and
    o = min_overlap:
        case 1: a = 1,   b = h + w,        c = h w (1 - o) / (1 + o)
        case 2: a = 4,   b = 2 (h + w),    c = (1 - o) h w
        case 3: a = 4 o, b = -2 o (h + w), c = (o - 1) h w
    (the divisor is 2, not 2a, exactly as in the reference formula the pretrained heads used).
    """
    h, w, o = length_cells, width_cells, min_overlap
    b1 = h + w
    c1 = w * h * (1.0 - o) / (1.0 + o)
    r1 = (b1 + torch.sqrt(b1**2 - 4.0 * c1)) / 2.0
    b2 = 2.0 * (h + w)
    c2 = (1.0 - o) * w * h
    r2 = (b2 + torch.sqrt(b2**2 - 16.0 * c2)) / 2.0
    a3 = 4.0 * o
    b3 = -2.0 * o * (h + w)
    c3 = (o - 1.0) * w * h
    r3 = (b3 + torch.sqrt(b3**2 - 4.0 * a3 * c3)) / 2.0
    return torch.minimum(torch.minimum(r1, r2), r3)


def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float = 2.0, beta: float = 4.0) -> torch.Tensor:
    """Penalty-reduced pixel-wise focal loss (CenterNet Eq. 1), normalised by the number of objects.

    logits: (B, K, H, W) heatmap logits; target: (B, K, H, W) Gaussian heatmap in [0, 1], exactly 1
    at object centres. With p = clamp(sigmoid(logits), 1e-4, 1 - 1e-4) and N = #(target == 1):
        L = -1/max(N, 1) * sum[ (1-p)^alpha log p            where target == 1
                              + (1-target)^beta p^alpha log(1-p)  elsewhere ]
    Returns a scalar.
    """
    p = torch.sigmoid(logits).clamp(_PROB_EPS, 1.0 - _PROB_EPS)
    pos = target.eq(1.0)
    pos_term = torch.log(p) * (1.0 - p).pow(alpha)
    neg_term = torch.log(1.0 - p) * p.pow(alpha) * (1.0 - target).pow(beta)
    total = torch.where(pos, pos_term, neg_term).sum()
    num_pos = pos.sum().clamp(min=1)
    return -total / num_pos


def _block(c_in: int, c_out: int, stride: int, config: CenterPointConfig) -> nn.Sequential:
    """3x3 conv (no bias) + norm + ReLU."""
    norm = (
        nn.BatchNorm2d(c_out) if config.norm == "batch" else nn.GroupNorm(config.group_norm_groups, c_out)
    )
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False), norm, nn.ReLU(inplace=True))


class CenterPointHead(PreTrained, nn.Module):
    """BEV (B, C, H, W) -> heatmap logits (B, K, H', W') and box regression (B, 10, H', W').

    Architecture: a shared trunk of ``num_blocks`` (3x3 conv + norm + ReLU) blocks (the first with
    stride ``out_stride``), then two branches, each one such block and a 1x1 conv: the class heatmap
    (bias initialised to -2.19) and the box regression (`REGRESSION_CHANNELS`). (H', W') is
    ``config.output_grid.shape``. Saved with `save_pretrained` / `from_pretrained` (pretrained.py).
    """

    config_class = CenterPointConfig
    legacy_formats = (None,)  # written before the one format: {"class", "config"}

    def __init__(self, config: CenterPointConfig | None = None) -> None:
        super().__init__()
        self.config = config or CenterPointConfig()
        c = self.config
        blocks = [_block(c.in_channels, c.hidden_channels, c.out_stride, c)]
        blocks += [_block(c.hidden_channels, c.hidden_channels, 1, c) for _ in range(c.num_blocks - 1)]
        self.trunk = nn.Sequential(*blocks)
        self.heatmap_head = nn.Sequential(
            _block(c.hidden_channels, c.hidden_channels, 1, c), nn.Conv2d(c.hidden_channels, c.num_classes, 1)
        )
        self.regression_head = nn.Sequential(
            _block(c.hidden_channels, c.hidden_channels, 1, c),
            nn.Conv2d(c.hidden_channels, len(REGRESSION_CHANNELS), 1),
        )
        nn.init.constant_(self.heatmap_head[-1].bias, _HEATMAP_BIAS_INIT)
        self.register_buffer(
            "code_weights", torch.tensor(c.code_weights, dtype=torch.float32), persistent=False
        )  # (R,)
        # index into DETECTION_CLASSES of each head channel, and the inverse map (-1 = not detected)
        self._channel_to_class = np.array([DETECTION_CLASSES.index(n) for n in c.classes], dtype=np.int64)
        self._class_to_channel = np.full(len(DETECTION_CLASSES), -1, dtype=np.int64)
        self._class_to_channel[self._channel_to_class] = np.arange(c.num_classes)
        self._frozen = False

    # ------------------------------------------------------------------ model
    def forward(self, bev: torch.Tensor) -> dict[str, torch.Tensor]:
        """bev: (B, C, H, W) -> {HEATMAP: (B, K, H', W') logits, REGRESSION: (B, 10, H', W')}."""
        c = self.config
        if bev.ndim != 4 or bev.shape[1] != c.in_channels or tuple(bev.shape[2:]) != c.grid.shape:
            raise ValueError(
                f"CenterPointHead: bev has shape {tuple(bev.shape)}, expected (B, {c.in_channels}, *{c.grid.shape})"
            )
        feat = self.trunk(bev)  # (B, hidden, H', W')
        return {HEATMAP: self.heatmap_head(feat), REGRESSION: self.regression_head(feat)}

    def freeze(self) -> "CenterPointHead":
        """Eval mode (fixed norm statistics) and requires_grad False; stays in eval under later ``.train()``.

        The frozen head still passes gradients to its input (the tokenizer trains its decoder through it).
        """
        self._frozen = True
        self.requires_grad_(False)
        return self.eval()

    def unfreeze(self) -> "CenterPointHead":
        """Undo `freeze` (e.g. on a copy to fine-tune): trainable weights, train mode."""
        self._frozen = False
        self.requires_grad_(True)
        return self.train()

    def train(self, mode: bool = True) -> "CenterPointHead":
        """As nn.Module.train, except that a frozen head stays in eval mode (so a parent's ``.train()``
        cannot turn BatchNorm statistics updates back on)."""
        return super().train(mode and not self._frozen)

    # ---------------------------------------------------------------- targets
    def build_targets(self, boxes: list[Boxes], device: torch.device | str | None = None) -> dict[str, torch.Tensor]:
        """Training targets of a batch of GT box sets (each in the ego frame of its BEV).

        Returns (B = len(boxes), K classes, (H', W') = output grid, M = max_objects, R = 10):
            HEATMAP: (B, K, H', W') float32, per-class max of Gaussians exp(-d^2 / (2 sigma^2)) with
                sigma = (2 r + 1) / 6 over the (2r+1)^2 window around each centre cell, exactly 1 there;
                r = max(min_radius, floor(gaussian_radius(length, width in cells, gaussian_overlap))).
            REGRESSION: (B, M, R) float32 regression targets (`REGRESSION_CHANNELS`).
            INDICES: (B, M) int64 flat centre cell row * W' + col (0 in empty slots).
            BOX_MASK: (B, M) bool.
            CLASS_INDEX: (B, M) int64 head channel (0 in empty slots).
        Boxes whose centre cell is outside the grid, or whose class is not in ``config.classes``, are
        skipped; of the rest, the first ``max_objects`` per sample are kept. Two boxes of one class with
        the same centre cell share one heatmap peak, and the regression map can match only one of them.
        """
        c = self.config
        grid = c.output_grid
        h, w = grid.shape
        k, m_max, n_reg = c.num_classes, c.max_objects, len(REGRESSION_CHANNELS)
        bsz = len(boxes)
        device = torch.device(device) if device is not None else self.code_weights.device

        heatmap = torch.zeros(bsz * k * h * w, dtype=torch.float32, device=device)
        regression = torch.zeros(bsz, m_max, n_reg, dtype=torch.float32, device=device)
        indices = torch.zeros(bsz, m_max, dtype=torch.int64, device=device)
        mask = torch.zeros(bsz, m_max, dtype=torch.bool, device=device)
        class_index = torch.zeros(bsz, m_max, dtype=torch.int64, device=device)

        # --- all boxes of the batch at once (numpy, float64; the bev module's cell convention) ---
        if sum(len(b) for b in boxes):
            batch = np.concatenate([np.full(len(b), i, dtype=np.int64) for i, b in enumerate(boxes)])
            center = np.concatenate([b.center for b in boxes])  # (N, 3)
            size = np.maximum(np.concatenate([b.size for b in boxes]), _MIN_SIZE_M)  # (N, 3)
            yaw = np.concatenate([b.yaw for b in boxes])  # (N,)
            velocity = np.concatenate([b.velocity for b in boxes])  # (N, 2)
            channel = self._class_to_channel[np.concatenate([b.class_index for b in boxes]).astype(np.int64)]
            row, col = xy_to_cell(center[:, :2], grid)  # (N,) continuous output-grid cells
            ri, ci = np.floor(row + 0.5).astype(np.int64), np.floor(col + 0.5).astype(np.int64)
            keep = (channel >= 0) & (ri >= 0) & (ri < h) & (ci >= 0) & (ci < w)
            # slot of each kept box within its sample: running count per sample
            slot = np.full(len(batch), m_max, dtype=np.int64)
            for i in range(bsz):
                sel = np.flatnonzero(keep & (batch == i))
                slot[sel] = np.arange(len(sel))
            keep &= slot < m_max
            sel = np.flatnonzero(keep)
        else:
            sel = np.zeros(0, dtype=np.int64)

        if len(sel):
            b_t = torch.as_tensor(batch[sel], device=device)
            s_t = torch.as_tensor(slot[sel], device=device)
            ch_t = torch.as_tensor(channel[sel], device=device)
            ri_t, ci_t = torch.as_tensor(ri[sel], device=device), torch.as_tensor(ci[sel], device=device)
            reg = np.column_stack([
                row[sel] - ri[sel], col[sel] - ci[sel], center[sel, 2], np.log(size[sel]),
                np.sin(yaw[sel]), np.cos(yaw[sel]), velocity[sel],
            ])  # (N', R)
            regression[b_t, s_t] = torch.as_tensor(reg, dtype=torch.float32, device=device)
            indices[b_t, s_t] = ri_t * w + ci_t
            mask[b_t, s_t] = True
            class_index[b_t, s_t] = ch_t

            # --- Gaussians: one (2R+1)^2 window per box, scattered with max into the flat heatmap ---
            cell_m = grid.resolution_m
            radius = gaussian_radius(
                torch.as_tensor(size[sel, 0] / cell_m, device=device),
                torch.as_tensor(size[sel, 1] / cell_m, device=device),
                c.gaussian_overlap,
            )
            radius = torch.floor(radius).to(torch.int64).clamp(min=c.min_radius)  # (N',)
            r_max = int(radius.max())
            off = torch.arange(-r_max, r_max + 1, device=device)
            d_row, d_col = torch.meshgrid(off, off, indexing="ij")
            d_row, d_col = d_row.reshape(1, -1), d_col.reshape(1, -1)  # (1, P)
            sigma = (2.0 * radius.to(torch.float32) + 1.0) / 6.0  # (N',)
            value = torch.exp(-(d_row**2 + d_col**2).to(torch.float32) / (2.0 * sigma[:, None] ** 2))  # (N', P)
            rr, cc = ri_t[:, None] + d_row, ci_t[:, None] + d_col  # (N', P)
            valid = (
                (d_row.abs() <= radius[:, None]) & (d_col.abs() <= radius[:, None])
                & (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
            )
            flat = ((b_t[:, None] * k + ch_t[:, None]) * h + rr) * w + cc  # (N', P)
            heatmap.scatter_reduce_(0, flat[valid], value[valid], reduce="amax", include_self=True)

        return {
            HEATMAP: heatmap.view(bsz, k, h, w), REGRESSION: regression, INDICES: indices, BOX_MASK: mask,
            CLASS_INDEX: class_index,
        }

    # ------------------------------------------------------------------- loss
    def loss(self, outputs: dict[str, torch.Tensor], targets: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Heatmap focal loss + masked, code-weighted L1 box loss; differentiable w.r.t. the outputs
        (hence the input bev, also when the head is frozen).

        outputs: `forward`'s dict; targets: `build_targets`' dict. Returns scalars
            LOSS_HEATMAP = focal_loss(heatmap logits, target heatmap)      (per object)
            LOSS_BOX = sum_{objects, r} code_weights[r] |pred_r - target_r| / max(#objects, 1)
            OUT_LOSS = hm_weight * LOSS_HEATMAP + box_weight * LOSS_BOX
        """
        c = self.config
        loss_hm = focal_loss(outputs[HEATMAP], targets[HEATMAP])
        reg = outputs[REGRESSION]  # (B, R, H', W')
        bsz, n_reg = reg.shape[:2]
        idx = targets[INDICES][:, None, :].expand(bsz, n_reg, -1)  # (B, R, M)
        pred = reg.flatten(2).gather(2, idx).transpose(1, 2)  # (B, M, R)
        mask = targets[BOX_MASK].to(pred.dtype)[..., None]  # (B, M, 1)
        err = (pred - targets[REGRESSION]).abs() * self.code_weights.to(pred.dtype) * mask  # (B, M, R)
        loss_box = err.sum() / mask.sum().clamp(min=1.0)
        return {LOSS_HEATMAP: loss_hm, LOSS_BOX: loss_box, OUT_LOSS: c.hm_weight * loss_hm + c.box_weight * loss_box}

    # ----------------------------------------------------------------- decode
    @torch.no_grad()
    def decode(self, outputs: dict[str, torch.Tensor]) -> list[tuple[Boxes, np.ndarray]]:
        """Detections per sample: a list of B (Boxes in the ego frame, (N,) float64 scores), best first.

        sigmoid -> keep cells equal to their nms_kernel max-pool (peaks) -> top_k over classes x cells
        -> score > score_threshold -> boxes: centre x, y = cell_to_xy(i + d_row, j + d_col) on the output
        grid, z, size = exp(log size), yaw = atan2(sin, cos), velocity. visibility / num_lidar_pts are
        0 and instance tokens / attributes ''.
        """
        c = self.config
        grid = c.output_grid
        heat = torch.sigmoid(outputs[HEATMAP].float())  # (B, K, H', W')
        reg = outputs[REGRESSION].float()  # (B, R, H', W')
        bsz, k, h, w = heat.shape
        pad = c.nms_kernel // 2
        peak = F.max_pool2d(heat, c.nms_kernel, stride=1, padding=pad) == heat
        scores_all = (heat * peak).flatten(1)  # (B, K*H'*W')
        scores, idx = scores_all.topk(min(c.top_k, scores_all.shape[1]), dim=1)  # (B, top_k) each
        channel, cell = idx // (h * w), idx % (h * w)
        reg_at = reg.flatten(2).gather(2, cell[:, None, :].expand(-1, reg.shape[1], -1)).transpose(1, 2)  # (B, k, R)

        results = []
        for b in range(bsz):
            keep = scores[b] > c.score_threshold
            s = scores[b][keep].double().cpu().numpy()
            cl = channel[b][keep].cpu().numpy()
            ce = cell[b][keep].cpu().numpy()
            r = reg_at[b][keep].double().cpu().numpy()  # (N, R)
            row, col = ce // w + r[:, 0], ce % w + r[:, 1]
            xy = cell_to_xy(row, col, grid).reshape(-1, 2)  # (N, 2)
            n = len(s)
            det = Boxes(
                center=np.column_stack([xy, r[:, 2]]),
                size=np.exp(r[:, 3:6]),
                yaw=np.arctan2(r[:, 6], r[:, 7]),
                velocity=r[:, 8:10].copy(),
                class_index=self._channel_to_class[cl],
                visibility=np.zeros(n, dtype=np.int64),
                num_lidar_pts=np.zeros(n, dtype=np.int64),
                instance_tokens=[""] * n,
                attributes=[""] * n,
            )
            results.append((det, s))
        return results

    def predict(self, bev: torch.Tensor) -> list[tuple[Boxes, np.ndarray]]:
        """decode(forward(bev)) without gradients."""
        with torch.no_grad():
            return self.decode(self(bev))


__all__ = ["REGRESSION_CHANNELS", "CenterPointConfig", "CenterPointHead", "focal_loss", "gaussian_radius"]
