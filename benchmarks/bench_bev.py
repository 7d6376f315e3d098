"""Raster BEV speed: `RasterBEVSource.render` vs a plain reference rasteriser, in the same run.

    .venv/bin/python benchmarks/bench_bev.py

The reference rasterises every polygon and box by testing every cell centre with shapely
(the obvious implementation); ours draws with PIL on the grid. Prints ms per frame and the
ratio (reference / ours). Target from the design: < 30 ms per frame for ~200 boxes.
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
import shapely

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))

from synthetic_sample import make_vector_map, random_boxes  # noqa: E402

from tpsdrive.data.bev import BEVGridConfig, PerceptionNoiseConfig, RasterBEVSource, cell_to_xy  # noqa: E402
from tpsdrive.frames import box_corners_2d  # noqa: E402


def reference_render(vector_map, boxes, grid: BEVGridConfig) -> np.ndarray:
    """Drivable area + per-class occupancy by point-in-polygon on every cell centre (2 + 10 channels)."""
    rows, cols = np.meshgrid(np.arange(grid.height), np.arange(grid.width), indexing="ij")
    xy = cell_to_xy(rows.astype(float), cols.astype(float), grid).reshape(-1, 2)
    out = np.zeros((11, grid.height * grid.width), np.float32)
    for el in vector_map.drivable_area:
        out[0] = np.maximum(out[0], shapely.contains_xy(shapely.Polygon(el.points), xy[:, 0], xy[:, 1]))
    corners = box_corners_2d(boxes.center[:, 0], boxes.center[:, 1], boxes.size[:, 0], boxes.size[:, 1], boxes.yaw)
    for c, k in zip(corners, boxes.class_index):
        out[1 + k] = np.maximum(out[1 + k], shapely.contains_xy(shapely.Polygon(c), xy[:, 0], xy[:, 1]))
    return out.reshape(11, grid.height, grid.width)


def timed(fn, repeats: int = 5) -> float:
    fn()
    t = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        t.append(time.perf_counter() - t0)
    return float(np.median(t))


def main() -> None:
    grid = BEVGridConfig()
    vm, boxes = make_vector_map(), random_boxes(200, np.random.default_rng(1))
    ours = RasterBEVSource(grid=grid, noise=PerceptionNoiseConfig(enabled=False))
    noisy = RasterBEVSource(grid=grid)
    rng = np.random.default_rng(0)
    t_ref = timed(lambda: reference_render(vm, boxes, grid), repeats=2)
    t_ours = timed(lambda: ours.render(vm, boxes, rng))
    t_noisy = timed(lambda: noisy.render(vm, boxes, rng))
    print(f"reference (shapely per cell, 11 channels): {t_ref * 1e3:8.1f} ms/frame")
    print(f"RasterBEVSource, noise off (22 channels):  {t_ours * 1e3:8.1f} ms/frame   ratio {t_ref / t_ours:6.1f}x")
    print(f"RasterBEVSource, noise on  (22 channels):  {t_noisy * 1e3:8.1f} ms/frame   ratio {t_ref / t_noisy:6.1f}x")


if __name__ == "__main__":
    main()
