"""draw_sample: one PNG per keyframe with cameras + BEV panel, written atomically."""

from __future__ import annotations

import numpy as np
from PIL import Image

from synthetic_sample import camera_pose, make_boxes, make_sample_and_targets
from tpsdrive.data.bev import CHANNELS, RasterBEVSource
from tpsdrive.viz.sample import bev_composite, draw_sample, project_box_edges


def test_draw_sample_with_raster_bev(tmp_path):
    sample, targets = make_sample_and_targets()
    sample.bev = RasterBEVSource().render(targets.vector_map, targets.boxes, np.random.default_rng(0))
    out = draw_sample(sample, targets, tmp_path / "viz" / "frame.png", bev_channel_names=CHANNELS)
    assert out == tmp_path / "viz" / "frame.png"
    assert out.stat().st_size > 10_000
    with Image.open(out) as im:
        assert im.size == (1600, 600)
    assert [p.name for p in out.parent.iterdir()] == ["frame.png"]  # no temp file left behind


def test_draw_sample_without_bev_and_custom_size(tmp_path):
    sample, targets = make_sample_and_targets()
    assert sample.bev is None
    out = draw_sample(sample, targets, str(tmp_path / "frame.png"), figsize=(8.0, 3.0), dpi=80)
    with Image.open(out) as im:
        assert im.size == (640, 240)
        pixels = np.asarray(im.convert("RGB"))
    assert pixels.std() > 10  # something was drawn


def test_draw_sample_learned_features(tmp_path):
    sample, targets = make_sample_and_targets()
    sample.bev = np.random.default_rng(0).normal(size=(16, 200, 200)).astype(np.float32)
    names = [f"feat_{i}" for i in range(16)]
    out = draw_sample(sample, targets, tmp_path / "f.png", bev_channel_names=names)
    assert out.stat().st_size > 0
    rgb = bev_composite(sample.bev, names)
    assert rgb.shape == (200, 200, 3) and 0.0 <= rgb.min() and rgb.max() <= 1.0


def test_projection_front_and_behind():
    k = np.array([[40.0, 0.0, 32.0], [0.0, 40.0, 18.0], [0.0, 0.0, 1.0]])
    front = camera_pose(0.0)
    ahead = make_boxes([("car", 15.0, 0.0, 0.0)])
    segs, owner = project_box_edges(ahead, k, front)
    assert segs.shape == (12, 2, 2) and (owner == 0).all()
    centre = segs.reshape(-1, 2).mean(axis=0)
    assert abs(centre[0] - 32.0) < 2.0  # straight ahead projects to the principal point's column
    behind = make_boxes([("car", -15.0, 0.0, 0.0)])
    assert len(project_box_edges(behind, k, front)[0]) == 0
    straddling = make_boxes([("bus", 1.5, 0.0, 0.0)])  # the camera sits inside the bus
    segs, _ = project_box_edges(straddling, k, front)
    assert 0 < len(segs) <= 12 and np.isfinite(segs).all()
