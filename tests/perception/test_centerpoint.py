"""CenterPoint head: targets <-> decode round trip, focal loss, Gaussians, training, frozen gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tpsdrive.config import build, to_dict
from tpsdrive.constants import DETECTION_CLASSES
from tpsdrive.data.bev import BEVGridConfig, PerceptionNoiseConfig, RasterBEVSource, xy_to_cell
from tpsdrive.frames import wrap_angle
from tpsdrive.keys import BOX_MASK, CLASS_INDEX, HEATMAP, INDICES, LOSS_BOX, LOSS_HEATMAP, OUT_LOSS, REGRESSION
from tpsdrive.perception import REGRESSION_CHANNELS, CenterPointConfig, CenterPointHead, focal_loss, gaussian_radius
from tpsdrive.types import Boxes, VectorMap

TINY_GRID = BEVGridConfig(x_extent_m=16, y_extent_m=16, resolution_m=1.0)  # 32 x 32 cells


def tiny_config(**kw) -> CenterPointConfig:
    return CenterPointConfig(**{"grid": TINY_GRID, "hidden_channels": 16, "num_blocks": 2, **kw})


def make_boxes(rng: np.random.Generator, centres_xy: np.ndarray, classes: np.ndarray) -> Boxes:
    """Random sizes / yaws / velocities at the given ego-frame centres."""
    m = len(centres_xy)
    size = np.column_stack([rng.uniform(0.5, 12.0, m), rng.uniform(0.5, 3.0, m), rng.uniform(1.0, 4.0, m)])
    return Boxes(
        center=np.column_stack([centres_xy, rng.uniform(-1.0, 2.0, m)]),
        size=size,
        yaw=rng.uniform(-np.pi, np.pi, m),
        velocity=rng.normal(0.0, 5.0, (m, 2)),
        class_index=np.asarray(classes, dtype=np.int64),
        visibility=np.full(m, 4, dtype=np.int64),
        num_lidar_pts=np.full(m, 10, dtype=np.int64),
        instance_tokens=[f"inst{i}" for i in range(m)],
        attributes=[""] * m,
    )


def lattice_boxes(rng: np.random.Generator, extent: float, spacing: float) -> Boxes:
    """Well-separated boxes on a jittered lattice covering the grid, classes cycling over all 10."""
    ticks = np.arange(-extent + spacing / 2, extent - spacing / 4, spacing)
    xy = np.stack(np.meshgrid(ticks, ticks, indexing="ij"), axis=-1).reshape(-1, 2)
    xy = xy + rng.uniform(-spacing / 6, spacing / 6, xy.shape)
    classes = rng.permutation(np.arange(len(xy)) % len(DETECTION_CLASSES))
    return make_boxes(rng, xy, classes)


def take(boxes: Boxes, idx: np.ndarray) -> Boxes:
    """Boxes reordered / indexed by ``idx`` (Boxes.select takes a mask and keeps the order)."""
    return Boxes(boxes.center[idx], boxes.size[idx], boxes.yaw[idx], boxes.velocity[idx], boxes.class_index[idx],
                 boxes.visibility[idx], boxes.num_lidar_pts[idx], [boxes.instance_tokens[i] for i in idx],
                 [boxes.attributes[i] for i in idx])


def targets_as_outputs(targets: dict, config: CenterPointConfig) -> dict:
    """The head outputs that reproduce ``targets``: logit(target heatmap), regression at object cells."""
    hm = targets[HEATMAP]
    b, _, h, w = hm.shape
    dense = torch.zeros(b, len(REGRESSION_CHANNELS), h * w)
    for i in range(b):
        m = targets[BOX_MASK][i]
        dense[i][:, targets[INDICES][i][m]] = targets[REGRESSION][i][m].T
    return {HEATMAP: torch.logit(hm.clamp(1e-6, 1 - 1e-6)), REGRESSION: dense.view(b, -1, h, w)}


@pytest.mark.parametrize("out_stride", [1, 2])
def test_decode_of_own_targets_returns_gt_boxes(out_stride: int) -> None:
    rng = np.random.default_rng(0)
    config = CenterPointConfig(out_stride=out_stride, hidden_channels=8, num_blocks=1)
    head = CenterPointHead(config)
    gts = [lattice_boxes(rng, 51.2, 14.0), lattice_boxes(rng, 51.2, 20.0)]
    targets = head.build_targets(gts)
    assert targets[BOX_MASK].sum(1).tolist() == [len(g) for g in gts]
    decoded = head.decode(targets_as_outputs(targets, config))
    cell_m = config.output_grid.resolution_m
    for gt, (det, scores) in zip(gts, decoded):
        assert len(det) == len(gt) and np.all(scores > 0.99)
        dist = np.linalg.norm(gt.center[:, None, :2] - det.center[None, :, :2], axis=-1)  # (M_gt, M_det)
        match = dist.argmin(1)
        assert len(set(match.tolist())) == len(gt)
        assert np.all(dist[np.arange(len(gt)), match] < min(cell_m, 1e-3))  # the offset makes it exact
        d = take(det, match)  # detections in GT order
        np.testing.assert_array_equal(d.class_index, gt.class_index)
        np.testing.assert_allclose(d.center[:, 2], gt.center[:, 2], atol=1e-5)
        np.testing.assert_allclose(d.size, gt.size, rtol=1e-4)
        assert np.all(np.abs(wrap_angle(d.yaw - gt.yaw)) < 1e-4)
        np.testing.assert_allclose(d.velocity, gt.velocity, atol=1e-4)
        assert np.all(det.visibility == 0) and np.all(det.num_lidar_pts == 0)
        assert det.instance_tokens == [""] * len(det) and det.attributes == [""] * len(det)


def test_focal_loss_perfect_prediction_is_zero_and_shift_costs() -> None:
    rng = np.random.default_rng(1)
    head = CenterPointHead(tiny_config())
    targets = head.build_targets([make_boxes(rng, np.array([[5.3, -4.2], [-6.1, 7.7]]), np.array([0, 5]))])
    hm = targets[HEATMAP]
    peaks = hm.eq(1.0).float()
    assert int(peaks.sum()) == 2
    perfect = (peaks * 2 - 1) * 30.0  # +30 at the centres, -30 elsewhere
    shifted = torch.roll(perfect, shifts=1, dims=-1)
    assert focal_loss(perfect, hm) < 1e-6
    assert focal_loss(shifted, hm) > 1.0
    # the penalty reduction: a peak shifted into its own Gaussian costs less than one shifted far away
    far = torch.roll(perfect, shifts=8, dims=-1)
    assert focal_loss(shifted, hm) < focal_loss(far, hm)
    # hand-computed 2-cell case: a positive (p = 0.7) and a negative at target 0.5 (p = 0.2), N = 1
    logits = torch.logit(torch.tensor([0.7, 0.2])).view(1, 1, 1, 2)
    target = torch.tensor([1.0, 0.5]).view(1, 1, 1, 2)
    expected = -(0.3**2 * np.log(0.7) + 0.5**4 * 0.2**2 * np.log(0.8))
    assert focal_loss(logits, target).item() == pytest.approx(expected, rel=1e-5)


def test_gaussian_peak_at_centre_cell_and_radius_grows_with_size() -> None:
    config = CenterPointConfig(min_radius=0)
    head = CenterPointHead(config)
    z = np.zeros
    ped = Boxes(np.array([[10.3, -3.4, 0.9]]), np.array([[0.7, 0.7, 1.8]]), z(1), z((1, 2)),
                np.array([DETECTION_CLASSES.index("pedestrian")]), z(1, int), z(1, int), [""], [""])
    bus = Boxes(np.array([[10.3, -3.4, 1.7]]), np.array([[11.0, 2.9, 3.5]]), z(1), z((1, 2)),
                np.array([DETECTION_CLASSES.index("bus")]), z(1, int), z(1, int), [""], [""])
    row, col = xy_to_cell(np.array([10.3, -3.4]), config.output_grid)
    centre = (int(np.floor(row + 0.5)), int(np.floor(col + 0.5)))
    supports = []
    for boxes in (ped, bus):
        t = head.build_targets([boxes])
        hm = t[HEATMAP][0, boxes.class_index[0]]
        assert hm.max().item() == 1.0 and int(hm.eq(1.0).sum()) == 1
        assert tuple(np.unravel_index(int(hm.argmax()), hm.shape)) == centre
        assert int(t[INDICES][0, 0]) == centre[0] * hm.shape[1] + centre[1]
        assert t[HEATMAP][0].sum() == hm.sum()  # no other class channel touched
        supports.append(int((hm > 0).sum()))
    assert supports[1] > supports[0]
    r = gaussian_radius(torch.tensor([1.0, 4.0, 9.0, 21.0]), torch.tensor([1.0, 2.0, 4.0, 6.0]), 0.1)
    assert torch.all(r[1:] > r[:-1])
    # min_radius clamps small objects: r = 2 -> a 5 x 5 window with sigma = (2r + 1) / 6
    t2 = CenterPointHead(CenterPointConfig(min_radius=2)).build_targets([ped])
    hm2 = t2[HEATMAP][0, ped.class_index[0]]
    assert int((hm2 > 0).sum()) == 25
    sigma = 5.0 / 6.0
    for dr, dc in ((1, 0), (0, -2), (2, 2)):
        expected = np.exp(-(dr**2 + dc**2) / (2 * sigma**2))
        assert hm2[centre[0] + dr, centre[1] + dc].item() == pytest.approx(expected, rel=1e-5)


def test_out_of_grid_foreign_class_and_overflow_boxes_are_skipped() -> None:
    rng = np.random.default_rng(2)
    head = CenterPointHead(tiny_config(classes=("car", "pedestrian"), max_objects=3))
    xy = np.array([[20.0, 0.0], [0.0, -16.6], [3.0, 3.0], [-5.0, 5.0]])
    boxes = make_boxes(rng, xy, np.array([0, 0, 0, DETECTION_CLASSES.index("pedestrian")]))
    t = head.build_targets([boxes, make_boxes(rng, np.array([[1.0, 1.0]]), np.array([8]))])  # cone: not a class
    assert t[BOX_MASK].sum(1).tolist() == [2, 0]
    assert t[CLASS_INDEX][0, :2].tolist() == [0, 1]
    assert int(t[HEATMAP][0].eq(1.0).sum()) == 2 and t[HEATMAP][1].abs().sum() == 0
    many = make_boxes(rng, np.array([[x, 0.0] for x in (-12.0, -6.0, 0.0, 6.0, 12.0)]), np.zeros(5, int))
    assert head.build_targets([many])[BOX_MASK].sum().item() == 3
    empty = head.build_targets([Boxes.empty()])
    assert empty[BOX_MASK].sum() == 0 and empty[HEATMAP].sum() == 0


def test_decode_respects_score_threshold_and_top_k() -> None:
    config = tiny_config(score_threshold=0.2, top_k=2)
    head = CenterPointHead(config)
    h, w = config.output_grid.shape
    logits = torch.full((1, config.num_classes, h, w), -20.0)
    cells = [(0, 3, 4, 0.9), (1, 20, 20, 0.5), (2, 10, 25, 0.3), (3, 28, 5, 0.05)]
    for ch, r, c, p in cells:
        logits[0, ch, r, c] = float(torch.logit(torch.tensor(p)))
    outputs = {HEATMAP: logits, REGRESSION: torch.zeros(1, len(REGRESSION_CHANNELS), h, w)}
    det, scores = head.decode(outputs)[0]
    np.testing.assert_allclose(scores, [0.9, 0.5], rtol=1e-5)
    assert det.class_index.tolist() == [0, 1]
    det3, scores3 = CenterPointHead(tiny_config(score_threshold=0.2, top_k=10)).decode(outputs)[0]
    np.testing.assert_allclose(scores3, [0.9, 0.5, 0.3], rtol=1e-5)
    # peak picking: a weaker neighbour of a peak is suppressed
    logits[0, 0, 3, 5] = float(torch.logit(torch.tensor(0.8)))
    _, s = CenterPointHead(tiny_config(score_threshold=0.2, top_k=10)).decode(outputs)[0]
    np.testing.assert_allclose(s, [0.9, 0.5, 0.3], rtol=1e-5)


def test_box_loss_is_masked_code_weighted_l1_at_object_cells() -> None:
    rng = np.random.default_rng(4)
    config = tiny_config()
    head = CenterPointHead(config)
    targets = head.build_targets([make_boxes(rng, np.array([[5.3, -4.2], [-6.1, 7.7]]), np.array([0, 5])),
                                  make_boxes(rng, np.array([[0.4, 0.4]]), np.array([2]))])
    outputs = targets_as_outputs(targets, config)
    assert head.loss(outputs, targets)[LOSS_BOX].item() == pytest.approx(0.0, abs=1e-6)
    reg = outputs[REGRESSION]
    obj = int(targets[INDICES][0, 0])
    assert 0 not in targets[INDICES][targets[BOX_MASK]].tolist()  # cell 0 (empty slots' index) holds no object
    reg.view(2, len(REGRESSION_CHANNELS), -1)[:, :, 0] += 5.0  # a cell without an object: no box loss
    assert head.loss(outputs, targets)[LOSS_BOX].item() == pytest.approx(0.0, abs=1e-6)
    reg[0].view(len(REGRESSION_CHANNELS), -1)[REGRESSION_CHANNELS.index("vx"), obj] += 3.0
    reg[0].view(len(REGRESSION_CHANNELS), -1)[REGRESSION_CHANNELS.index("z"), obj] -= 1.0
    out = head.loss(outputs, targets)
    assert out[LOSS_BOX].item() == pytest.approx((0.2 * 3.0 + 1.0 * 1.0) / 3, rel=1e-5)  # 3 objects
    expected = config.hm_weight * out[LOSS_HEATMAP] + config.box_weight * out[LOSS_BOX]
    assert out[OUT_LOSS].item() == pytest.approx(expected.item(), rel=1e-6)


def _fixed_batch(config: CenterPointConfig) -> tuple[torch.Tensor, list[Boxes]]:
    rng = np.random.default_rng(3)
    source = RasterBEVSource(grid=config.grid, noise=PerceptionNoiseConfig(enabled=False))
    boxes = [make_boxes(rng, rng.uniform(-12, 12, (4, 2)), rng.integers(0, 10, 4)) for _ in range(2)]
    for b in boxes:
        b.size[:, 0] = np.clip(b.size[:, 0], 0.5, 5.0)
    bev = np.stack([source.render(VectorMap(), b, rng) for b in boxes])  # (B, 22, 32, 32)
    return torch.from_numpy(bev), boxes


def test_loss_falls_on_fixed_batch() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    head = CenterPointHead(config)
    bev, boxes = _fixed_batch(config)
    targets = head.build_targets(boxes)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    losses = []
    for _ in range(30):
        out = head.loss(head(bev), targets)
        assert set(out) == {LOSS_HEATMAP, LOSS_BOX, OUT_LOSS} and torch.isfinite(out[OUT_LOSS])
        opt.zero_grad()
        out[OUT_LOSS].backward()
        opt.step()
        losses.append(out[OUT_LOSS].item())
    assert losses[-1] < 0.5 * losses[0], losses


def test_frozen_head_passes_gradients_to_input_bev() -> None:
    torch.manual_seed(0)
    config = tiny_config()
    head = CenterPointHead(config)
    bev, boxes = _fixed_batch(config)
    head.freeze()
    parent = torch.nn.Sequential(head)
    parent.train()  # a tokenizer calling .train() must not re-enable BatchNorm statistics updates
    assert not head.training and all(not m.training for m in head.modules())
    stats = head.trunk[0][1].running_mean.clone()
    bev = bev.clone().requires_grad_(True)
    out = head.loss(head(bev), head.build_targets(boxes))
    out[OUT_LOSS].backward()
    assert bev.grad is not None and torch.isfinite(bev.grad).all() and bev.grad.abs().sum() > 0
    assert all(p.grad is None and not p.requires_grad for p in head.parameters())
    assert torch.equal(stats, head.trunk[0][1].running_mean)


def test_forward_shapes_init_and_config_errors() -> None:
    for stride in (1, 2):
        config = tiny_config(out_stride=stride, norm="group", group_norm_groups=4)
        out = CenterPointHead(config)(torch.randn(2, 22, 32, 32))
        assert out[HEATMAP].shape == (2, 10, 32 // stride, 32 // stride)
        assert out[REGRESSION].shape == (2, 10, 32 // stride, 32 // stride)
    head = CenterPointHead(tiny_config())
    assert head.heatmap_head[-1].bias.detach().eq(-2.19).all()
    with pytest.raises(ValueError, match="shape"):
        head(torch.randn(1, 22, 16, 16))
    with pytest.raises(ValueError, match="out_stride=3"):
        tiny_config(out_stride=3)
    with pytest.raises(ValueError, match="nms_kernel=4"):
        tiny_config(nms_kernel=4)
    with pytest.raises(ValueError, match="code_weights"):
        tiny_config(code_weights=(1.0,) * 9)
    with pytest.raises(ValueError, match="'lorry'"):
        tiny_config(classes=("car", "lorry"))
    with pytest.raises(ValueError, match="divisible"):
        CenterPointConfig(grid=BEVGridConfig(x_extent_m=16.5, y_extent_m=16, resolution_m=1.0), out_stride=2)


def test_config_round_trips_through_the_config_system() -> None:
    config = tiny_config(classes=("car", "bus"), out_stride=2, code_weights=(1.0,) * 8 + (0.5, 0.5))
    assert build(CenterPointConfig, to_dict(config)) == config
