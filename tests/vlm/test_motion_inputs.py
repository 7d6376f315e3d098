"""B_t's ego-motion planes as continuous VLM inputs (vlm/motion_inputs.py, `stage2.model.motion_inputs`): the offsets
sit on the current map's cells only, the SFT samples carry the planes' values, a zero-initialised model plans as the
model without them, and the values reach the plan once the map is not zero."""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import numpy as np
import pytest
import torch
from tiny_tpsdrive import TINY, build_tiny_run

from tpsdrive.config import load_config
from tpsdrive.data.bev import ego_motion_channels, ego_motion_values

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread
SPLIT = "synthetic_val"
MOTION = ["bev.history.enabled=true", "bev.history.ego_motion=true", "stage2.model.motion_inputs=true"]


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, TINY + MOTION)


def test_offsets_sit_on_the_current_maps_cells_only(cfg):
    from tpsdrive.vlm.model import TPSDriveModel

    model = TPSDriveModel(cfg.stage2.model)
    n, k = cfg.stage2.model.num_cells, cfg.stage2.model.num_motion
    assert k == 6  # (vx, vy, yaw rate) per history offset, 2 offsets
    seq = model.builder.build_prefix(None, np.zeros(n, np.int64), 0, None)
    batch = model.builder.collate([seq, seq], padding_side="left")
    ids, motion = batch["input_ids"], torch.randn(2, k)
    assert not model.input_offsets(ids, None, motion).any()  # zero-initialised: the model without them
    with torch.no_grad():
        model.motion_inputs.proj.weight.normal_()
    out = model.input_offsets(ids, None, motion)  # (2, T, D)
    from tpsdrive.vlm.persistence_prior import current_map_positions

    at = current_map_positions(ids, model.backbone.vocab, n)
    want = model.motion_inputs.proj(motion)  # (2, D)
    for b in range(2):
        torch.testing.assert_close(out[b, at[b]], want[b].expand(n, -1))
        others = torch.ones(ids.shape[1], dtype=torch.bool)
        others[at[b]] = False
        assert not out[b, others].any()
    with pytest.raises(KeyError, match="current_motion"):
        model.input_offsets(ids, None, None)
    with pytest.raises(ValueError, match="non-finite"):
        model.input_offsets(ids, None, torch.full((2, k), float("nan")))


def test_sft_samples_carry_the_planes_and_the_map_gets_a_gradient(cfg, world):
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.data.sft_dataset import SFTDataset, encode_split
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.vlm.model import TPSDriveModel

    reader = make_reader(cfg, world.dataroot, SPLIT)
    torch.manual_seed(0)
    tok = AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").eval()
    samples = encode_split(reader, tok, batch_size=8)
    channels = ego_motion_channels(reader.bev_source.channel_names)
    for j in (0, 7):
        i = int(samples.reader_index[j])
        np.testing.assert_array_equal(samples.current_motion[j], ego_motion_values(reader[i][0].bev, channels))
    speed = np.hypot(samples.current_motion[:, 0], samples.current_motion[:, 1]) * 10.0  # m/s over the last 0.5 s
    assert speed.max() > 1.0  # the fixture's ego moves: the values carry something
    model = TPSDriveModel(cfg.stage2.model)
    model.fit_planner_normalizer(torch.from_numpy(samples.trajectory))
    data = SFTDataset(samples, model.builder)
    loss = model(data.collate([data[i] for i in range(2)]))["loss"]
    loss.backward()
    assert model.motion_inputs.proj.weight.grad.abs().sum() > 0


def test_zero_motion_inputs_plan_as_the_plain_model_and_the_values_reach_the_plan(cfg, world, tmp_path):
    import shutil

    from tpsdrive.vlm.inference import TPSDrive
    from tpsdrive.vlm.model import TPSDriveModel

    run = build_tiny_run(cfg, tmp_path / "run")
    planner = TPSDrive.from_pretrained(run / "stage2")
    reader = planner.make_reader(world.dataroot, SPLIT)
    samples = [reader[i][0] for i in (3, 20)]
    with_inputs = planner.plan(samples)
    base = planner.model
    plain = TPSDriveModel(dataclasses.replace(base.config, motion_inputs=False, num_motion=0),
                          backbone=base.backbone, planner=base.planner)
    plain.residual_heads.load_state_dict(base.residual_heads.state_dict())
    plain_run = tmp_path / "plain"
    shutil.copytree(run / "stage2", plain_run)
    shutil.rmtree(plain_run / "model")
    plain.save_pretrained(plain_run / "model")
    without = TPSDrive.from_pretrained(plain_run, detector_dir=run / "stage0").plan(samples)
    for a, b in zip(with_inputs, without):
        np.testing.assert_array_equal(a.world_codes, b.world_codes)
        np.testing.assert_allclose(a.trajectory, b.trajectory)
    with torch.no_grad():
        base.motion_inputs.proj.weight.normal_(0.0, 50.0)
    moved = planner.plan(samples)
    assert any(not np.array_equal(a.world_codes, b.world_codes) for a, b in zip(moved, without))


CAN_BUS = ["stage2.model.motion_inputs=true", "stage2.model.motion_source=can_bus"]  # no history planes needed


def test_can_bus_source_is_the_scaled_kinematics_and_needs_no_planes(cfg, world):
    from tpsdrive.config import ConfigError
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.data.sft_dataset import encode_split
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.vlm.motion_inputs import can_bus_values, motion_values, with_motion_source

    can = load_config(None, TINY + CAN_BUS)
    assert can.stage2.model.num_motion == 5 and not ego_motion_channels(can.bev.channel_names)
    # one keyframe by hand: 7 m/s forward, 0.5 m/s left, braking at 1 m/s^2, turning at 0.2 rad/s
    np.testing.assert_allclose(can_bus_values(np.array([[7.0, 0.5, -1.0, 0.0, 0.2]])), [[0.7, 0.05, -0.5, 0.0, 0.2]],
                               rtol=1e-6)
    with pytest.raises(ValueError, match="NaN"):
        can_bus_values(np.array([[np.nan, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="kinematics at t"):
        motion_values("can_bus", np.zeros((1, 0)), None)
    with pytest.raises((ValueError, ConfigError), match="motion_source"):
        load_config(None, TINY + ["stage2.model.motion_source=odometry"])
    # the cache keeps the planes; the model's samples get the kinematics (cfg: the planes' config, same world)
    reader = make_reader(cfg, world.dataroot, SPLIT)
    torch.manual_seed(0)
    samples = encode_split(reader, AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").eval(), batch_size=8)
    assert with_motion_source(samples, "planes") is samples
    moved = with_motion_source(samples, "can_bus")
    np.testing.assert_array_equal(moved.current_motion, can_bus_values(samples.kinematics))
    np.testing.assert_array_equal(moved.kinematics, samples.kinematics)
    assert moved.current_motion.shape == (len(samples), 5) and samples.current_motion.shape[1] == 6


def test_can_bus_inputs_reach_the_plan_through_the_kinematics(world, tmp_path):
    from tpsdrive.vlm.inference import TPSDrive

    can = load_config(None, TINY + CAN_BUS)
    planner = TPSDrive.from_pretrained(build_tiny_run(can, tmp_path / "run") / "stage2")
    reader = planner.make_reader(world.dataroot, SPLIT)
    samples = [reader[i][0] for i in (3, 20)]
    with torch.no_grad():
        planner.model.motion_inputs.proj.weight.normal_(0.0, 50.0)
    base = planner.plan(samples)
    assert [a.world_codes.tolist() for a in base] == [a.world_codes.tolist() for a in planner.plan(samples)]
    faster = [dataclasses.replace(s, kinematics=dataclasses.replace(
        s.kinematics, velocity=np.asarray(s.kinematics.velocity) + [5.0, 0.0])) for s in samples]
    assert any(not np.array_equal(a.world_codes, b.world_codes) for a, b in zip(base, planner.plan(faster)))
    with pytest.raises(ValueError, match="kinematics"):
        planner.plan([dataclasses.replace(samples[0], kinematics=None)])
    # a caller that forgot with_motion_source hands the model the 6 planes' values: named, not a shape error deep down
    with pytest.raises(ValueError, match="with_motion_source"):
        planner.model.input_offsets(torch.zeros(1, 8, dtype=torch.long), None, torch.zeros(1, 6))
