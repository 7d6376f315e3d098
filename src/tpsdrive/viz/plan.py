"""One TPS-Drive plan in the paper's Fig. 3 layout: Observation | Thinking | Planning.

    draw_plan(sample, targets, plan, out_png, decoded_future=bev, grid=grid)

Observation: the six cameras (when the sample has images) and the current BEV B_t.
Thinking: the structured scene s_t (one field per line) and, on the decoded forecast
    B~_{t+dt} (ego frame at t+dt), the predicted future boxes (solid, by class) against the
    GT boxes at t+dt (dashed white).
Planning: the current BEV with the predicted trajectory (cyan) and the GT trajectory (lime),
    ego frame at t, forward up.

Plot coordinates follow viz/sample.py: u = -y (right), v = x (up). matplotlib object API,
Agg canvas; the PNG is written atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as MplPolygon

from ..data.bev import CHANNELS, BEVGridConfig
from ..data.scene.template import FIELD_SEP
from ..frames import box_corners_2d, ego_footprint
from ..types import Boxes, Sample, Targets
from .sample import CAMERA_GRID, _to_plot, bev_composite, class_colour, save_figure

SCORE_MIN = 0.3  # predicted boxes drawn when their score reaches this


def _bev_panel(ax, bev: np.ndarray | None, grid: BEVGridConfig, title: str, names=CHANNELS) -> None:
    extent = (-grid.y_extent_m, grid.y_extent_m, -grid.x_extent_m, grid.x_extent_m)
    if bev is not None:
        ax.imshow(bev_composite(np.asarray(bev), names), extent=extent, origin="upper", interpolation="nearest",
                  zorder=0)
    else:
        ax.set_facecolor((0.1, 0.1, 0.12))
    ax.add_patch(MplPolygon(_to_plot(ego_footprint(0.0, 0.0, 0.0)), closed=True, fc="red", ec="white", lw=1.0,
                            zorder=5))
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=9, pad=2)


def _boxes(ax, boxes: Boxes | None, dashed: bool, scores: np.ndarray | None = None) -> int:
    if boxes is None or len(boxes) == 0:
        return 0
    keep = np.ones(len(boxes), bool) if scores is None else np.asarray(scores) >= SCORE_MIN
    b = boxes.select(keep)
    foot = box_corners_2d(b.center[:, 0], b.center[:, 1], b.size[:, 0], b.size[:, 1], b.yaw)
    for corners, k in zip(foot, b.class_index):
        ax.add_patch(MplPolygon(_to_plot(corners), closed=True, fill=False, lw=1.0 if dashed else 1.4,
                                ec="white" if dashed else class_colour(k), ls="--" if dashed else "-", zorder=4))
    return len(b)


def _path(ax, xy: np.ndarray, colour: str, label: str) -> None:
    p = _to_plot(np.vstack([[0.0, 0.0], np.asarray(xy)[:, :2]]))
    ax.plot(p[:, 0], p[:, 1], "-o", color=colour, ms=2.5, lw=1.6, zorder=6, label=label)


def draw_plan(sample: Sample, targets: Targets, plan, out_png: str | Path, decoded_future: np.ndarray | None = None,
              grid: BEVGridConfig | None = None, figsize: tuple[float, float] = (18.0, 6.5), dpi: int = 100,
              bev_channel_names: tuple[str, ...] = CHANNELS) -> Path:
    """Draw `plan` (a vlm.inference.PlanOutput of `sample`) beside the ground truth; returns the PNG path.

    decoded_future: (C, H, W) decoded forecast B~_{t+dt} (TPSDrive.decode of plan.world_codes), or None.
    grid: the BEV grid (default BEVGridConfig()). bev_channel_names: the C names of sample.bev and of
    decoded_future (the reader's ``bev_source.channel_names``; history channels are not drawn).
    """
    out_png = Path(out_png)
    grid = grid or BEVGridConfig()
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    outer = fig.add_gridspec(1, 3, width_ratios=(1.5, 1.25, 1.0), left=0.01, right=0.99, bottom=0.03, top=0.86,
                             wspace=0.05)
    # -- Observation --
    obs = outer[0].subgridspec(3, 3, height_ratios=(1, 1, 2.2), hspace=0.15, wspace=0.03)
    for r, row in enumerate(CAMERA_GRID):
        for c, ch in enumerate(row):
            ax = fig.add_subplot(obs[r, c])
            cam = sample.cameras.get(ch)
            if cam is not None and cam.image.size:
                ax.imshow(cam.image, interpolation="nearest")
            ax.set_title(ch.removeprefix("CAM_"), fontsize=7, pad=1)
            ax.set_xticks([])
            ax.set_yticks([])
    ax = fig.add_subplot(obs[2, :])
    _bev_panel(ax, sample.bev, grid, "current BEV B_t", bev_channel_names)
    fig.text(0.01 + 0.25, 0.93, "Observation", ha="center", fontsize=13, weight="bold")
    # -- Thinking --
    think = outer[1].subgridspec(2, 1, height_ratios=(1.0, 2.2), hspace=0.08)
    ax = fig.add_subplot(think[0])
    ax.axis("off")
    lines = [part.strip() for part in plan.scene_text.split(FIELD_SEP.strip()) if part.strip()]
    ax.text(0.0, 1.0, "<scene>\n" + "\n".join(lines) + "\n</scene>", va="top", ha="left", fontsize=7.5,
            family="monospace", transform=ax.transAxes)
    ax = fig.add_subplot(think[1])
    _bev_panel(ax, decoded_future, grid, "forecast at t+\u0394t (decoded): predicted (solid) vs GT (dashed) boxes",
               bev_channel_names)
    n_pred = _boxes(ax, plan.future_boxes, dashed=False, scores=plan.future_scores)
    n_gt = _boxes(ax, targets.future_boxes, dashed=True)
    ax.set_xlabel(f"{n_pred} predicted (score >= {SCORE_MIN}), {n_gt} GT; head: {plan.head}", fontsize=7)
    fig.text(0.5, 0.93, "Thinking", ha="center", fontsize=13, weight="bold")
    # -- Planning --
    ax = fig.add_subplot(outer[2])
    _bev_panel(ax, sample.bev, grid, "trajectory, ego frame at t", bev_channel_names)
    _boxes(ax, targets.boxes, dashed=True)
    gt = targets.trajectory.xy[targets.trajectory.valid]
    if len(gt):
        _path(ax, gt, "lime", "GT")
    _path(ax, plan.trajectory, "cyan", "TPS-Drive")
    ax.legend(loc="lower right", fontsize=7)
    fig.text(0.84, 0.93, "Planning", ha="center", fontsize=13, weight="bold")
    fig.suptitle(f"{sample.token} | command: {sample.command_name} | speed {sample.kinematics.speed:.1f} m/s",
                 fontsize=9, y=0.995)

    return save_figure(fig, out_png, dpi)
