"""Frames (one module owns the maths) and the typed config's errors."""

import numpy as np
import pytest
from pyquaternion import Quaternion

from tpsdrive.config import ConfigError, TPSDriveConfig, load_config, to_dict
from tpsdrive.constants import EGO_LENGTH_M, EGO_ORIGIN_TO_BOX_CENTRE_M, EGO_WIDTH_M
from tpsdrive.frames import Pose, ego_footprint, quaternion_yaw, yaw_to_quaternion


@pytest.mark.parametrize("yaw", [0.0, 0.3, -2.0, 3.1])
def test_quaternion_round_trip_is_wxyz(yaw):
    q = yaw_to_quaternion(yaw)
    assert q[1] == q[2] == 0.0  # (w, x, y, z): rotation about z only
    assert quaternion_yaw(q) == pytest.approx(yaw, abs=1e-12)
    # pyquaternion takes (w, x, y, z): its rotation of +x must point along yaw
    v = Quaternion(*q).rotate([1.0, 0.0, 0.0])
    assert np.allclose(v, [np.cos(yaw), np.sin(yaw), 0.0])


def test_pose_inverse_compose_and_record():
    a = Pose.from_xy_yaw(10.0, -3.0, 0.7, z=1.0)
    b = Pose.from_xy_yaw(-2.0, 5.0, -1.2)
    p = np.array([[1.0, 2.0, 3.0], [-4.0, 0.5, 0.0]])
    assert np.allclose(a.inverse().apply(a.apply(p)), p)
    assert np.allclose(a.compose(b).apply(p), a.apply(b.apply(p)))
    back = Pose.from_record(a.to_record())
    assert np.allclose(back.rotation, a.rotation) and np.allclose(back.translation, a.translation)
    assert a.apply_yaw(0.5) == pytest.approx(1.2)


def test_ego_footprint_centre_is_ahead_of_origin():
    c = ego_footprint(0.0, 0.0, 0.0)
    assert c[:, 0].max() == pytest.approx(EGO_ORIGIN_TO_BOX_CENTRE_M + EGO_LENGTH_M / 2)
    assert c[:, 0].min() == pytest.approx(EGO_ORIGIN_TO_BOX_CENTRE_M - EGO_LENGTH_M / 2)
    assert c[:, 1].max() == pytest.approx(EGO_WIDTH_M / 2)
    c90 = ego_footprint(1.0, 2.0, np.pi / 2)  # heading +y: the box centre is 0.5 m along +y
    assert c90.mean(axis=0) == pytest.approx([1.0, 2.5])


def test_demo_config_loads_and_round_trips(tmp_path):
    cfg = load_config("configs/demo.yaml", ["data.n_scenes=3", "world.scenario.duration_s=8"])
    assert cfg.data.n_scenes == 3 and cfg.world.scenario.duration_s == 8.0
    assert isinstance(cfg.world.layout.kind_probs, tuple)
    import yaml

    path = tmp_path / "resolved.yaml"
    path.write_text(yaml.safe_dump(to_dict(cfg)))
    assert load_config(path) == cfg
    assert load_config() == TPSDriveConfig()


@pytest.mark.parametrize(
    "override, fragment",
    [
        (["data.nscenes=3"], "unknown config key data.nscenes; expected one of"),
        (["world.capture.cameras.image_width=wide"], "world.capture.cameras.image_width: expected an integer, got 'wide'"),
        (["data.n_scenes=0"], "self.n_scenes=0"),
        (["world.layout.kind_probs=[0.5, 0.5]"], "kind_probs"),
        (["bev.grid.resolution_m=0.5"], "not an integer"),
        (["data"], "expected key.sub=value"),
        (["bev.noise.position_std_m=.nan"], "bev.noise.position_std_m: expected a finite number, got nan"),
        (["world.layout.lane_width_m=.inf"], "expected a finite number"),
        (["world.scenario.night_prob=1.5"], "night_prob=1.5 is not a probability"),
    ],
)
def test_bad_config_gives_one_line_naming_the_value(override, fragment):
    with pytest.raises(ConfigError) as e:
        load_config("configs/demo.yaml", override)
    msg = str(e.value)
    assert fragment in msg and "\n" not in msg


def test_missing_and_corrupt_config_files(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("data: [unclosed\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


def test_a_preset_can_start_from_another(tmp_path):
    """`base:` merges the named preset underneath (nested keys kept unless overridden); loops are refused."""
    from tpsdrive.config import ConfigError, load_config

    (tmp_path / "a.yaml").write_text("data:\n  n_scenes: 7\n  seed: 3\nstage2:\n  steps: 11\n")
    (tmp_path / "b.yaml").write_text("base: a.yaml\ndata:\n  n_scenes: 9\n")
    cfg = load_config(tmp_path / "b.yaml", ["stage2.steps=13"])
    assert (cfg.data.n_scenes, cfg.data.seed, cfg.stage2.steps) == (9, 3, 13)
    (tmp_path / "c.yaml").write_text("base: c.yaml\n")
    with pytest.raises(ConfigError, match="loops back"):
        load_config(tmp_path / "c.yaml")
    (tmp_path / "d.yaml").write_text("base: missing.yaml\n")
    with pytest.raises(ConfigError, match="missing.yaml does not exist"):
        load_config(tmp_path / "d.yaml")
    learn, demo = load_config("configs/learn.yaml"), load_config("configs/demo.yaml")
    assert learn.stage2.variants == ("tps_drive", "tps_drive_ego") and demo.stage2.variants == ("tps_drive_ego",)
    assert learn.bev.grid == demo.bev.grid and learn.bev.history.offsets_keyframes == demo.bev.history.offsets_keyframes
    assert learn.bev.history.ego_motion and not demo.bev.history.ego_motion  # learn.yaml's one BEV change
    assert learn.stage2.model.planner.prior == demo.stage2.model.planner.prior  # inherited
    assert learn.stage2.planner_fit.steps == 800 and learn.stage2.planner_fit.condition == demo.stage2.planner_fit.condition
    assert learn.stage2.planner_fit.max_conditions == 512 and demo.stage2.planner_fit.max_conditions == 0
    assert learn.stage3.in_demo is False and demo.stage3.in_demo is True  # the learn preset skips Stage 3


@pytest.mark.parametrize("preset", ["demo", "learn", "ablation", "camera", "camera_prompt"])
def test_every_stage_of_a_cpu_preset_checkpoints_mid_stage(preset):
    """A kill loses at most part of a stage: each training stage of the CPU presets saves before its last step."""
    cfg = load_config(f"configs/{preset}.yaml")
    camera = ("stage_bev",) if cfg.bev.source == "camera" else ()
    for name in (*camera, "stage0", "stage1_primary", "stage1_residual", "head_finetune", "stage2", "planner_fit"):
        stage = cfg.stage2.planner_fit if name == "planner_fit" else getattr(cfg, name)
        assert 0 < stage.save_every < stage.steps, (preset, name, stage.save_every, stage.steps)


def test_variant_model_sets_one_variants_model_keys_and_names_bad_ones():
    """stage2.variant_model: the variant without ego status reads the CAN bus and the condition prior while TPS-Drive*
    keeps the preset's model; the derived sizes follow each variant (5 CAN-bus values; the ego-status planner)."""
    from tpsdrive.training.pipeline import variant_config

    override = "stage2.variant_model={tps_drive: {motion_inputs: true, motion_source: can_bus, planner: {prior: condition}}}"
    cfg = load_config("configs/learn.yaml", [override])
    plain, ego = variant_config(cfg, "tps_drive").stage2.model, variant_config(cfg, "tps_drive_ego").stage2.model
    assert (plain.motion_inputs, plain.motion_source, plain.num_motion, plain.planner.prior) == (True, "can_bus", 5, "condition")
    assert (plain.prompt.ego_status, plain.planner.ego_dim) == (False, 0)
    assert (ego.motion_inputs, ego.num_motion, ego.planner.prior, ego.planner.ego_dim) == (False, 0, "cv_yaw_rate", 5)
    assert ego == variant_config(load_config("configs/learn.yaml"), "tps_drive_ego").stage2.model
    assert to_dict(cfg)["stage2"]["variant_model"]["tps_drive"]["motion_source"] == "can_bus"  # saved with the run
    for bad, fragment in (("{tps_drive: {motion_sorce: can_bus}}", "stage2.variant_model.tps_drive.motion_sorce"),
                          ("{tps_drive_x: {motion_inputs: true}}", "tps_drive_x"),
                          ("{tps_drive: {motion_source: odometry}}", "odometry")):
        with pytest.raises(ConfigError, match=fragment):
            load_config("configs/learn.yaml", [f"stage2.variant_model={bad}"])
    with pytest.raises(ConfigError, match="needs stage2.planner_fit"):
        load_config("configs/learn.yaml", ["stage2.planner_fit=null",
                                           "stage2.variant_model={tps_drive: {planner: {prior: condition}}}"])
