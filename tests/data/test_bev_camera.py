"""The camera BEV source (data/bev_camera.py): the lift's geometry, the temporal warp, its training, and
``bev.source: camera`` through the whole pipeline, on the session world's rendered cameras."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from tiny_tpsdrive import TINY, sets, tiny_config
from tpsdrive.cli import main
from tpsdrive.data.bev import BEVGridConfig, warp_to_current
from tpsdrive.data.bev_camera import CameraBatch, CameraBEVEncoder, CameraBEVSource, motion_vector, warp_theta
from tpsdrive.data.bev_precomputed import BEVManifest
from tpsdrive.data.datasets import make_reader
from tpsdrive.frames import Pose
from tpsdrive.training.stage_bev import CameraBEVTraining, CameraFrames, balanced_bce, collate_cameras

pytestmark = pytest.mark.usefixtures("one_torch_thread")

SPLIT = "synthetic_val"
CAMERA = ["camera_bev.image_size=[90, 160]", "camera_bev.stride=2"]  # the session world's 160 x 90 images


@pytest.fixture(scope="module")
def cfg():
    return tiny_config(CAMERA + [f"data.train_split={SPLIT}"])


@pytest.fixture(scope="module")
def reader(world, cfg):
    return make_reader(cfg, world.dataroot, SPLIT, with_bev=False)


@pytest.fixture(scope="module")
def frames(reader, cfg):
    return CameraFrames(reader, cfg)


def test_lifted_points_project_back_to_their_pixels(reader, cfg):
    sample, _ = reader[5]
    frame = CameraBatch.from_cameras([sample.cameras], cfg.camera_bev)
    enc = CameraBEVEncoder(cfg.camera_bev)
    h, w = (s // cfg.camera_bev.stride for s in cfg.camera_bev.image_size)
    pts = enc.lifted_points(frame, h, w)[0]  # (N, D, h, w, 3) ego frame
    for n, ch in enumerate(cfg.camera_bev.cameras):
        cam = sample.cameras[ch]
        p = pts[n].reshape(-1, 3).double().numpy()
        in_cam = cam.sensor_to_ego.inverse().apply(p)
        uv = in_cam @ cam.intrinsic.T
        uv = uv[:, :2] / uv[:, 2:]
        i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
        s = cfg.camera_bev.stride
        want = np.stack([j * s, i * s], -1).reshape(1, -1, 2).repeat(len(enc.depths), 0).astype(float)
        assert np.allclose(uv, want.reshape(-1, 2), atol=1e-3), ch
        assert np.allclose(in_cam[:, 2].reshape(len(enc.depths), -1), enc.depths.numpy()[:, None], atol=1e-4)  # depth = z


def test_each_feature_pixel_is_centred_on_the_image_pixel_the_lift_uses(cfg):
    """The lift puts feature pixel (i, j) at image pixel (stride i, stride j): the centre of the image region that
    feeds it (its receptive field, from the gradient), away from the borders."""
    enc = CameraBEVEncoder(cfg.camera_bev)
    for block in enc.image_net:  # the convolutions alone: a ReLU or a norm could zero part of the field
        block[1], block[2] = torch.nn.Identity(), torch.nn.Identity()
    h_img, w_img = cfg.camera_bev.image_size
    images = torch.rand(1, 3, h_img, w_img, requires_grad=True)
    out = enc.lift(enc.image_net(images))
    i, j = out.shape[-2] // 2, out.shape[-1] // 2
    out[0, :, i, j].sum().backward()
    rows, cols = np.nonzero(images.grad[0].abs().sum(0).numpy())
    s = cfg.camera_bev.stride
    assert ((rows.min() + rows.max()) / 2, (cols.min() + cols.max()) / 2) == (s * i, s * j)


@pytest.mark.parametrize("dx, dy, yaw, ey", [(2.0, 0.0, 0.0, 8.0), (0.0, -3.0, 0.0, 8.0), (0.0, 0.0, math.pi / 2, 8.0),
                                           (1.0, 2.0, math.pi, 8.0), (2.0, -1.0, 0.0, 4.0), (0.0, 0.0, math.pi, 4.0)])
def test_the_temporal_warp_matches_the_raster_warp(dx, dy, yaw, ey):
    """Whole-cell shifts and quarter / half turns: bilinear sampling is exact there, so it equals warp_to_current
    (square grids and one twice as long as wide)."""
    grid = BEVGridConfig(resolution_m=1.0, x_extent_m=8.0, y_extent_m=ey)
    past = np.random.default_rng(0).standard_normal((3, 16, int(2 * ey))).astype(np.float32)
    pose = Pose.from_xy_yaw(dx, dy, yaw)  # past ego frame in the current one
    want = warp_to_current(past, pose, grid)
    theta = warp_theta(torch.tensor([[dx, dy, yaw]], dtype=torch.float64), grid).float()
    sampled = torch.nn.functional.grid_sample(torch.from_numpy(past)[None], torch.nn.functional.affine_grid(
        theta, [1, *past.shape], align_corners=False), align_corners=False)[0].numpy()
    assert np.allclose(sampled, want, atol=1e-4)


def test_motion_vector_is_the_ego_s_mean_velocity():
    past_in_current = Pose.from_xy_yaw(-3.0, 0.5, -0.1)  # the ego drove 3 m forward, 0.5 m right, turned 0.1 rad left
    assert motion_vector(past_in_current, 0.5) == pytest.approx([0.6, -0.1, 0.2])
    assert motion_vector(None).tolist() == [0.0, 0.0, 0.0]


def test_frames_pair_each_keyframe_with_its_predecessor(frames, reader):
    starts = [i for i, f in enumerate(frames.frames) if f.previous < 0]
    assert len(starts) == len(reader._scenes) and starts[0] == 0
    f = frames.frames[3]
    assert f.previous == 2 and f.targets.dtype == torch.uint8 and f.targets.shape[0] == 17
    assert np.hypot(*f.past_to_current[:2]) > 0.0 or np.allclose(f.motion, 0.0)  # a still ego has no motion
    assert 0.0 < float(f.targets.float().mean()) < 0.5


def test_training_lowers_the_loss_on_a_fixed_batch(frames, cfg):
    torch.manual_seed(0)
    module = CameraBEVTraining(CameraBEVEncoder(cfg.camera_bev))
    batch = collate_cameras([frames[i] for i in (1, 7, 20, 33)])
    opt = torch.optim.Adam(module.parameters(), lr=3e-3)
    losses = []
    for _ in range(30):
        loss = module(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.8 * losses[0], losses


def test_balanced_bce_weighs_positives_and_negatives_alike():
    logits = torch.zeros(1, 2, 2, 2)
    targets = torch.tensor([[[[1.0, 0.0], [0.0, 0.0]], [[0.0, 0.0], [0.0, 0.0]]]])
    assert float(balanced_bce(logits, targets)) == pytest.approx(math.log(2))
    logits[0, 0, 0, 0] = 10.0  # channel 0: its one positive nearly right, its negatives at log 2; channel 1 has none
    want = 0.5 * (0.5 * (math.log1p(math.exp(-10.0)) + math.log(2)) + math.log(2))
    assert float(balanced_bce(logits, targets)) == pytest.approx(want, rel=1e-5)


def test_the_source_reads_in_any_order_alike_and_exports_bit_identical(world, cfg, tmp_path):
    torch.manual_seed(0)
    enc_dir = tmp_path / "enc"
    CameraBEVEncoder(cfg.camera_bev).save_pretrained(enc_dir / "camera_bev")
    cam = ["bev.source=camera", f"bev.camera_dir={enc_dir}"]
    ccfg = tiny_config(CAMERA + cam)
    assert ccfg.detector.in_channels == ccfg.tokenizer.in_channels == cfg.camera_bev.bev_channels
    forward = make_reader(ccfg, world.dataroot, SPLIT)
    idx = [3, 2, 1, 0, 40, 39]
    backward = make_reader(ccfg, world.dataroot, SPLIT)
    a = {i: forward[i][0].bev for i in sorted(idx)}
    b = {i: backward[i][0].bev for i in idx}
    assert isinstance(forward.bev_source, CameraBEVSource)
    assert all(np.array_equal(a[i], b[i]) for i in idx) and a[0].shape == (8, 32, 32) and a[0].dtype == np.float32
    assert not np.array_equal(a[2], a[3])
    out = tmp_path / "features"
    assert main(["bev", "export", "--source", "camera", "--dataroot", world.dataroot, "--split", SPLIT, "--out", str(out),
                 *sets(TINY + CAMERA + cam)]) == 0
    manifest = BEVManifest.read(out)
    assert manifest.channels == cfg.camera_bev.channel_names and "camera (the learned encoder" in manifest.source
    pre = make_reader(tiny_config(CAMERA + ["bev.source=precomputed", f"bev.features_dir={out}"]), world.dataroot, SPLIT)
    assert all(np.array_equal(pre[i][0].bev, a[i]) for i in (0, 3, 40))


def test_train_all_with_the_camera_source_runs_every_stage(world, tmp_path, capsys):
    budget = ["stage_bev.steps=2", "stage_bev.batch_size=2", "stage0.steps=1", "stage1_primary.steps=1",
              "stage1_residual.steps=1", "head_finetune.steps=1", "stage2.steps=1", "stage2.batch_size=2",
              "stage2.planner_fit.steps=1", "stage2.planner_fit.warmup_steps=0", "stage2.planner_fit.max_conditions=2",
              "stage2.variants=[tps_drive_ego]", "stage3.in_demo=false", f"data.train_split={SPLIT}"]
    out = tmp_path / "run"
    assert main(["train", "all", "--dataroot", world.dataroot, "--out", str(out),
                 *sets(TINY + CAMERA + budget + ["bev.source=camera"])]) == 0
    rc = json.loads((out / "stage2_ego" / "run_config.json").read_text())
    assert rc["bev"]["source"] == "camera" and rc["bev"]["camera_dir"] == str((out / "bev").resolve())
    assert (out / "bev" / "camera_bev" / "model.safetensors").is_file()
    assert main(["eval", "model", "--checkpoint", str(out / "stage2_ego"), "--dataroot", world.dataroot, "--split", SPLIT,
                 "--out", str(tmp_path / "row.json"), "--max-samples", "3"]) == 0
    assert json.loads((tmp_path / "row.json").read_text())["skipped"] == {}


def test_an_image_of_another_size_is_resized_with_its_intrinsics(reader, cfg):
    """Real nuScenes' 1600 x 900 images reach an encoder trained at another size: `resize_camera` keeps pixel
    centres aligned. The session world's cameras blown up 2x (each pixel a 2 x 2 block, K' = S(2) K with the
    centre shift) come back to exactly the original images and intrinsics, and the encoder's features of the
    two batches are equal; a 90 x 160 encoder reads 180 x 320 images without error."""
    import dataclasses

    from tpsdrive.data.bev_camera import resize_camera

    sample, _ = reader[3]
    big = {}
    for ch, cam in sample.cameras.items():
        k = np.array(cam.intrinsic, dtype=np.float64)
        k2 = np.array([[2.0, 0, 0.5], [0, 2.0, 0.5], [0, 0, 1]]) @ k  # u' = 2 (u + 0.5) - 0.5
        big[ch] = dataclasses.replace(cam, image=cam.image.repeat(2, 0).repeat(2, 1), intrinsic=k2)
    small_batch = CameraBatch.from_cameras([sample.cameras], cfg.camera_bev)
    big_batch = CameraBatch.from_cameras([big], cfg.camera_bev)
    assert torch.equal(big_batch.images, small_batch.images)
    torch.testing.assert_close(big_batch.intrinsics, small_batch.intrinsics)
    enc = CameraBEVEncoder(cfg.camera_bev).eval()
    with torch.no_grad():
        torch.testing.assert_close(enc.single(big_batch), enc.single(small_batch))
    # a point's pixel follows the image: project through K and K' of a 1600 x 900 -> 256 x 144 resize
    k = torch.tensor([[1266.4, 0.0, 816.3], [0.0, 1266.4, 491.5], [0.0, 0.0, 1.0]])
    img, k_small = resize_camera(torch.zeros(3, 900, 1600), k, (144, 256))
    assert img.shape == (3, 144, 256)
    p = torch.tensor([1.5, -0.7, 12.0])
    uv, uv_small = (k @ p)[:2] / p[2], (k_small @ p)[:2] / p[2]
    torch.testing.assert_close(uv_small, 0.16 * (uv + 0.5) - 0.5)


def test_bad_camera_inputs_are_one_line(world, cfg, tmp_path, capsys):
    with pytest.raises(ValueError, match="needs bev.camera_dir"):
        make_reader(tiny_config(CAMERA + ["bev.source=camera"]), world.dataroot, SPLIT)
    capsys.readouterr()
    assert main(["train", "detector", "--dataroot", world.dataroot, "--out", str(tmp_path / "o"),
                 *sets(TINY + ["bev.source=camera", f"bev.camera_dir={tmp_path / 'nothing'}", "stage0.steps=1"])]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "config.json" in err[0] and str(tmp_path / "nothing") in err[0], err


def test_a_run_on_a_retrained_encoder_s_features_is_not_resumed(world, cfg, tmp_path, capsys):
    """The reader's dataset_id names the encoder's weights: Stage 0 resumed after `train bev` rewrote the encoder in
    place (other features) is refused in one line, as a resume on other data is."""
    enc_dir = tmp_path / "enc"
    torch.manual_seed(0)
    CameraBEVEncoder(cfg.camera_bev).save_pretrained(enc_dir / "camera_bev")
    args = ["train", "detector", "--dataroot", world.dataroot, "--out", str(tmp_path / "s0"),
            *sets(TINY + CAMERA + ["bev.source=camera", f"bev.camera_dir={enc_dir}", f"data.train_split={SPLIT}",
                                   "stage0.batch_size=2"])]
    assert main([*args, "--set", "stage0.steps=1"]) == 0
    torch.manual_seed(1)
    CameraBEVEncoder(cfg.camera_bev).save_pretrained(enc_dir / "camera_bev")  # retrained in place
    capsys.readouterr()
    assert main([*args, "--set", "stage0.steps=2"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if "tpsdrive: error" in ln]
    assert len(err) == 1 and "camera encoder" in err[0], err
