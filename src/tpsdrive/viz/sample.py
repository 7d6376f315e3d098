"""One keyframe on one figure: six cameras with projected GT boxes, and a BEV panel.

Uses matplotlib's object API with the Agg canvas (no pyplot global state, no display needed).
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.patches import Polygon as MplPolygon

from ..constants import DETECTION_CLASSES
from ..data.bev import CHANNELS, BEVGridConfig
from ..fileio import default_modes
from ..frames import box_corners_2d, ego_footprint, ego_to_sensor, project_to_image
from ..types import Boxes, Sample, Targets, VectorMap

# Display order: nuScenes' usual 2x3 layout.
CAMERA_GRID = (
    ("CAM_FRONT_LEFT", "CAM_FRONT", "CAM_FRONT_RIGHT"),
    ("CAM_BACK_LEFT", "CAM_BACK", "CAM_BACK_RIGHT"),
)
NEAR_PLANE_M = 0.1  # camera-frame depth below which edge points are clipped
# (12, 2) corner index pairs of a box whose corners 0-3 are the bottom face (ccw from front-left), 4-7 the top.
BOX_EDGES = np.array([[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]])
# RGB (0..1) of map layers / agents in the BEV composite, painted in this order.
BEV_LAYER_COLOURS = (
    ("drivable_area", (0.40, 0.40, 0.42)),
    ("walkway", (0.55, 0.50, 0.40)),
    ("ped_crossing", (0.75, 0.75, 0.78)),
    ("stop_line", (0.90, 0.20, 0.20)),
    ("lane", (0.30, 0.55, 0.75)),
    ("lane_divider", (0.95, 0.95, 0.95)),
    ("road_divider", (0.95, 0.80, 0.20)),
)
BEV_BACKGROUND = (0.10, 0.10, 0.12)


def class_colour(class_index: int) -> tuple[float, float, float]:
    """A fixed RGB colour per detection class (matplotlib tab10, in DETECTION_CLASSES order)."""
    tab10 = (
        (0.12, 0.47, 0.71), (1.0, 0.50, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.40, 0.74),
        (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.50, 0.50, 0.50), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81),
    )
    return tab10[int(class_index) % len(tab10)]


def _to_plot(xy: np.ndarray) -> np.ndarray:
    """Ego (..., 2) (x forward, y left) -> BEV plot coordinates (..., 2) (u = -y to the right, v = x up)."""
    xy = np.asarray(xy, dtype=np.float64)
    return np.stack([-xy[..., 1], xy[..., 0]], axis=-1)


def box_corners_3d(boxes: Boxes) -> np.ndarray:
    """(M, 8, 3) ego-frame corners: bottom face (ccw from front-left) then top face."""
    foot = box_corners_2d(boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0], boxes.size[:, 1], boxes.yaw)
    z0 = boxes.center[:, 2] - boxes.size[:, 2] / 2.0
    z1 = z0 + boxes.size[:, 2]
    bottom = np.concatenate([foot, np.repeat(z0[:, None, None], 4, axis=1)], axis=-1)
    top = np.concatenate([foot, np.repeat(z1[:, None, None], 4, axis=1)], axis=-1)
    return np.concatenate([bottom, top], axis=1)


def project_box_edges(boxes: Boxes, intrinsic: np.ndarray, sensor_to_ego) -> tuple[np.ndarray, np.ndarray]:
    """Image-plane segments of every box edge in front of the camera.

    Edges crossing the near plane (depth NEAR_PLANE_M) are clipped to it; edges wholly behind are dropped.
    Returns (S, 2, 2) pixel segments (u right, v down) and (S,) int box index of each segment.
    """
    if len(boxes) == 0:
        return np.zeros((0, 2, 2)), np.zeros(0, dtype=np.int64)
    corners = box_corners_3d(boxes)  # (M, 8, 3) ego
    cam = ego_to_sensor(corners.reshape(-1, 3), sensor_to_ego).reshape(-1, 8, 3)  # (M, 8, 3) camera frame
    a = cam[:, BOX_EDGES[:, 0]].reshape(-1, 3)  # (M * 12, 3)
    b = cam[:, BOX_EDGES[:, 1]].reshape(-1, 3)
    owner = np.repeat(np.arange(len(boxes)), len(BOX_EDGES))
    za, zb = a[:, 2], b[:, 2]
    keep = (za >= NEAR_PLANE_M) | (zb >= NEAR_PLANE_M)
    a, b, za, zb, owner = a[keep], b[keep], za[keep], zb[keep], owner[keep]
    dz = zb - za
    t = (NEAR_PLANE_M - za) / np.where(dz == 0.0, 1.0, dz)  # a + t (b - a) lies on the near plane
    clip_pt = a + np.clip(t, 0.0, 1.0)[:, None] * (b - a)  # used only where exactly one end is behind
    a = np.where((za < NEAR_PLANE_M)[:, None], clip_pt, a)
    b = np.where((zb < NEAR_PLANE_M)[:, None], clip_pt, b)
    uva, _ = project_to_image(a, intrinsic)
    uvb, _ = project_to_image(b, intrinsic)
    return np.stack([uva, uvb], axis=1), owner


def bev_composite(bev: np.ndarray, channel_names: tuple[str, ...] | list[str]) -> np.ndarray:
    """(C, H, W) BEV -> (H, W, 3) float RGB in [0, 1]: map layers, then per-class occupancy blended on top.

    Channels are taken as present where > 0.5. Without any known map / occupancy channel (e.g. learned
    features), shows the channel-mean absolute value as a grey image instead.
    """
    names = list(channel_names)
    if len(names) != bev.shape[0]:
        raise ValueError(f"bev has {bev.shape[0]} channels but {len(names)} channel names were given")
    h, w = bev.shape[1:]
    rgb = np.empty((h, w, 3), dtype=np.float64)
    rgb[:] = BEV_BACKGROUND
    known = False
    for name, colour in BEV_LAYER_COLOURS:
        if name in names:
            rgb[bev[names.index(name)] > 0.5] = colour
            known = True
    for k, cls in enumerate(DETECTION_CLASSES):
        if f"occ_{cls}" in names:
            mask = bev[names.index(f"occ_{cls}")] > 0.5  # blended, so full-colour GT outlines stand out
            rgb[mask] = 0.4 * rgb[mask] + 0.6 * np.asarray(class_colour(k))
            known = True
    if not known:
        mag = np.abs(bev).mean(axis=0)
        mag = mag / max(float(mag.max()), 1e-9)
        rgb[:] = mag[..., None]
    return rgb


def _draw_vector_map(ax, vector_map: VectorMap) -> None:
    for name, colour in BEV_LAYER_COLOURS:
        if name in VectorMap.POLYGON_LAYERS:
            for el in getattr(vector_map, name):
                if len(el.points) >= 3:
                    ax.add_patch(MplPolygon(_to_plot(el.points[:, :2]), closed=True, fc=colour, ec="none", zorder=1))
    lines = {"lane": [e.points[:, :2] for e in vector_map.lanes]}
    lines.update({n: [e.points for e in getattr(vector_map, n)] for n in VectorMap.LINE_LAYERS})
    for name, colour in BEV_LAYER_COLOURS:
        if name in lines:
            segs = [_to_plot(p) for p in lines[name] if len(p) >= 2]
            style = "dashed" if name == "lane" else "solid"
            ax.add_collection(LineCollection(segs, colors=[colour], linewidths=0.8, linestyles=style, zorder=2))


def draw_sample(
    sample: Sample,
    targets: Targets,
    out_png: str | Path,
    bev_channel_names: tuple[str, ...] | list[str] | None = None,
    grid: BEVGridConfig | None = None,
    figsize: tuple[float, float] = (16.0, 6.0),
    dpi: int = 100,
) -> Path:
    """Draw one keyframe and write it as a PNG of figsize * dpi pixels (atomically: temp file + rename).

    Left: the six cameras (2x3, FRONT_LEFT FRONT FRONT_RIGHT / BACK_LEFT BACK BACK_RIGHT) with GT boxes
    (targets.boxes, ego frame) projected. Right: the BEV panel, forward up, left to the left: sample.bev as
    an RGB composite (bev_channel_names, default the raster source's CHANNELS; grid, default
    BEVGridConfig()) or, when sample.bev is None, the vector map; GT box outlines by class, the ego
    footprint and the valid future trajectory (targets.trajectory.xy). Returns the written path.
    """
    out_png = Path(out_png)
    grid = grid or BEVGridConfig()
    boxes = targets.boxes
    fig = Figure(figsize=figsize, dpi=dpi)
    FigureCanvasAgg(fig)
    gs = fig.add_gridspec(2, 4, width_ratios=(1, 1, 1, 1.15), left=0.01, right=0.99, bottom=0.03, top=0.88,
                          wspace=0.04, hspace=0.08)

    # --- cameras ---
    for r, row in enumerate(CAMERA_GRID):
        for c, ch in enumerate(row):
            ax = fig.add_subplot(gs[r, c])
            cam = sample.cameras[ch]
            h, w = cam.image.shape[:2]
            ax.imshow(cam.image, extent=(0, w, h, 0), interpolation="nearest")
            segs, owner = project_box_edges(boxes, cam.intrinsic, cam.sensor_to_ego)
            if len(segs):
                colours = [class_colour(boxes.class_index[i]) for i in owner]
                ax.add_collection(LineCollection(segs, colors=colours, linewidths=1.0))
            ax.set_xlim(0, w)
            ax.set_ylim(h, 0)
            ax.set_title(ch, fontsize=8, pad=2)
            ax.set_xticks([])
            ax.set_yticks([])

    # --- BEV ---
    ax = fig.add_subplot(gs[:, 3])
    extent = (-grid.y_extent_m, grid.y_extent_m, -grid.x_extent_m, grid.x_extent_m)  # plot (u = -y, v = x)
    names = tuple(bev_channel_names) if bev_channel_names is not None else CHANNELS
    if sample.bev is not None:
        if tuple(sample.bev.shape[1:]) != grid.shape:
            raise ValueError(f"sample.bev has shape {sample.bev.shape}, grid expects (C, {grid.height}, {grid.width})")
        ax.imshow(bev_composite(sample.bev, names), extent=extent, origin="upper", interpolation="nearest", zorder=0)
        bev_kind = (
            "privileged raster BEV (simulated perception)" if names[: len(CHANNELS)] == CHANNELS
            else f"BEV features ({sample.bev.shape[0]} channels)"
        )
    else:
        ax.set_facecolor(BEV_BACKGROUND)
        _draw_vector_map(ax, targets.vector_map)
        bev_kind = "vector map (no BEV attached)"
    if len(boxes):
        foot = box_corners_2d(boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0], boxes.size[:, 1], boxes.yaw)
        for corners, k in zip(foot, boxes.class_index):
            ax.add_patch(MplPolygon(_to_plot(corners), closed=True, fill=False, ec=class_colour(k), lw=1.2, zorder=4))
    ax.add_patch(MplPolygon(_to_plot(ego_footprint(0.0, 0.0, 0.0)), closed=True, fc="red", ec="white", lw=1.0,
                            zorder=5))
    traj = targets.trajectory.xy[targets.trajectory.valid]
    if len(traj):
        path = _to_plot(np.vstack([[0.0, 0.0], traj]))
        ax.plot(path[:, 0], path[:, 1], "-o", color="lime", ms=2.5, lw=1.5, zorder=6)
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title("BEV (forward up)", fontsize=8, pad=2)

    labels = targets.scene_labels
    fig.suptitle(
        f"{sample.token} | command: {sample.command_name} | speed {sample.kinematics.speed:.1f} m/s | "
        f"lighting: {labels.get('lighting', '?')}, weather: {labels.get('weather', '?')} | {bev_kind}",
        fontsize=10,
    )

    return save_figure(fig, out_png, dpi)


def save_figure(fig, out_png: Path, dpi: int) -> Path:
    """Write a matplotlib figure as PNG atomically (a temp file, then rename)."""
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out_png.name}.", suffix=".png", dir=out_png.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            fig.savefig(f, format="png", dpi=dpi)
        default_modes(tmp)  # mkstemp made it 0600
        os.replace(tmp, out_png)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return out_png
