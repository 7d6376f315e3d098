"""TPSDrive inference end to end on the session world with tiny random parts: plan, determinism, batching,
the `tpsdrive plan` picture and the one-row evaluation.

Tiny random parts (no training, tests/tiny_tpsdrive.py), saved in the layout `tpsdrive train sft`
writes (`<out>/model` + `<out>/run_config.json`), the detector beside it.
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from tiny_tpsdrive import TINY, build_tiny_run
from tpsdrive.config import load_config

SPLIT = "synthetic_val"


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, TINY)


@pytest.fixture(scope="module")
def run_dir(cfg, tmp_path_factory) -> Path:
    """<root>/stage0/detector, <root>/stage1/tokenizer, <root>/stage2/{model, run_config.json}: random init."""
    return build_tiny_run(cfg, tmp_path_factory.mktemp("tpsdrive_run"))


@pytest.fixture(scope="module")
def planner(run_dir):
    from tpsdrive.vlm.inference import TPSDrive

    return TPSDrive.from_pretrained(run_dir / "stage2")  # tokenizer from run_config, detector from ../stage0


@pytest.fixture(scope="module")
def reader(planner, world):
    return planner.make_reader(world.dataroot, SPLIT)


@pytest.fixture(scope="module")
def items(reader):
    return [reader[i] for i in (0, 5, 11)]


def test_plan_outputs_parse_and_have_the_right_shapes(planner, items):
    from tpsdrive.data.scene.template import SceneStruct
    from tpsdrive.vlm.inference import HEAD_FROZEN

    samples = [s for s, _ in items]
    outs = planner.plan(samples, future_poses=[t.future_ego_pose for _, t in items])
    assert len(outs) == 3
    for o, (s, t) in zip(outs, items):
        assert o.token == s.token and isinstance(o.scene, SceneStruct)
        assert planner.builder.template.parse(o.scene_text) == o.scene
        assert o.world_codes.shape == (3, 4, 4) and o.current_codes.shape == (3, 4, 4)
        assert o.world_codes.dtype == np.int64 and 0 <= o.world_codes.min() and o.world_codes.max() < 16
        assert o.trajectory.shape == (8, 3) and np.isfinite(o.trajectory).all()
        assert np.isfinite(o.future_boxes.center).all() and np.isfinite(o.future_scores).all()
        assert o.head == HEAD_FROZEN
        g = o.future_boxes_global
        assert g is not None and len(g) == len(o.future_boxes)
        if len(g):
            np.testing.assert_allclose(g.center, t.future_ego_pose.apply(o.future_boxes.center), atol=1e-9)
    # current codes are the tokenizer's encoding of the BEV
    np.testing.assert_array_equal(outs[1].current_codes, planner.encode([samples[1].bev])[0].numpy())
    assert outs[0].timings["total"] > 0


def test_greedy_is_deterministic_and_batching_does_not_change_plans(planner, items):
    samples = [s for s, _ in items]
    a = planner.plan(samples)
    b = planner.plan(samples)
    singles = [planner.plan([s])[0] for s in samples]
    for x, y, z in zip(a, b, singles):
        assert x.scene_text == y.scene_text == z.scene_text
        np.testing.assert_array_equal(x.world_codes, y.world_codes)
        np.testing.assert_array_equal(x.world_codes, z.world_codes)
        np.testing.assert_array_equal(x.trajectory, y.trajectory)
        np.testing.assert_allclose(x.trajectory, z.trajectory, atol=1e-4)


def test_policy_noise_zeros_starts_every_plan_from_the_same_noise(planner, items, monkeypatch):
    """The deterministic policy's initial noise: zeros for every sample (default), or one draw per sample token."""
    import dataclasses

    tokens = [s.token for s, _ in items]
    assert planner.model.planner.config.policy_noise == "zeros"
    assert not planner._noise(tokens, None).any()
    cfg = dataclasses.replace(planner.model.planner.config, policy_noise="per_sample")
    monkeypatch.setattr(planner.model.planner, "config", cfg)
    per_sample = planner._noise(tokens, None)
    assert torch.equal(per_sample, planner._noise(tokens, None))  # seeded by the token: reproducible
    assert not torch.equal(per_sample[0], per_sample[1])  # and a different draw for another keyframe
    with pytest.raises(ValueError, match="policy_noise='gauss'"):
        dataclasses.replace(cfg, policy_noise="gauss")


def plans_before_and_after(planner, items, monkeypatch, **change):
    """(B, 8, 3) plans of `items` with the planner config as it is, then with `change` applied; and that config."""
    import dataclasses

    samples = [s for s, _ in items]
    before = np.stack([o.trajectory for o in planner.plan(samples)])
    cfg = dataclasses.replace(planner.model.planner.config, **change)
    monkeypatch.setattr(planner.model.planner, "config", cfg)
    return before, np.stack([o.trajectory for o in planner.plan(samples)]), cfg


def test_policy_smoothing_projects_the_sampled_plan(planner, items, monkeypatch):
    """policy_smoothing "cubic": the plan is the cubic projection of the plan as sampled ("none")."""
    import dataclasses

    from tpsdrive.planner.smoothing import polynomial_projection

    assert planner.model.planner.config.policy_smoothing == "none"
    raw, smooth, cfg = plans_before_and_after(planner, items, monkeypatch, policy_smoothing="cubic")
    np.testing.assert_allclose(smooth, polynomial_projection(torch.from_numpy(raw), 0.5, 3).numpy(), atol=1e-5)
    assert not np.allclose(smooth, raw, atol=1e-3)  # a random planner's plan is not already cubic
    with pytest.raises(ValueError, match="policy_smoothing='spline'"):
        dataclasses.replace(cfg, policy_smoothing="spline")


def test_policy_heading_waypoints_recomputes_the_headings_from_the_planned_course(planner, items, monkeypatch):
    """policy_heading "waypoints": the same positions, headings from consecutive waypoints (the baselines' rule)."""
    import dataclasses

    from tpsdrive.eval.planning import heading_from_waypoints

    assert planner.model.planner.config.policy_heading == "planned"
    raw, wp, cfg = plans_before_and_after(planner, items, monkeypatch, policy_heading="waypoints")
    np.testing.assert_allclose(wp[..., :2], raw[..., :2], atol=1e-6)
    np.testing.assert_allclose(wp[..., 2], heading_from_waypoints(raw[..., :2]), atol=1e-6)
    assert not np.allclose(wp[..., 2], raw[..., 2], atol=1e-3)  # a random planner's headings are not its course's
    with pytest.raises(ValueError, match="policy_heading='course'"):
        dataclasses.replace(cfg, policy_heading="course")


def test_plan_check_keeps_a_passing_plan_and_moves_a_failing_one(planner, items, monkeypatch):
    """plan_check "bev": a plan that passes the BEV check is returned unchanged, and none fails more checks than
    before; a plan blocked by a static object at its last waypoint is replaced by a turned or slower version of
    itself that misses it (planner/bev_check.py; the 0.1 pace always stops short of it)."""
    import dataclasses

    from tpsdrive.data.bev import CHANNEL_INDEX, xy_to_cell
    from tpsdrive.planner.bev_check import perturbed, plan_violations

    samples = [s for s, _ in items]
    grid = planner._check_grid()
    before = np.stack([o.trajectory for o in planner.plan(samples)])
    blocked, which = [], []
    for k, (s, b) in enumerate(zip(samples, before)):
        bev = s.bev.copy()
        if k % 2 == 0 and np.hypot(*b[-1, :2]) > 5.0:  # one static object cell where the plan ends
            r, c = (int(np.floor(v + 0.5)) for v in xy_to_cell(b[-1, :2], grid))
            bev[CHANNEL_INDEX["occ_barrier"], r, c] = 1
            bev[[CHANNEL_INDEX["vx"], CHANNEL_INDEX["vy"]], r, c] = 0
            which.append(k)
        blocked.append(dataclasses.replace(s, bev=bev))
    assert which, "no plan of the fixture is long enough to block: the test checks nothing"
    yaw_rates, paces = (-0.2, 0.2), (0.1,)
    cfg = dataclasses.replace(planner.model.planner.config, plan_check="bev", check_yaw_rates=yaw_rates,
                              check_paces=paces)
    monkeypatch.setattr(planner.model.planner, "config", cfg)
    after = np.stack([o.trajectory for o in planner.plan(blocked)])
    for k, (s, b, a) in enumerate(zip(blocked, before, after)):
        off_b, col_b = (v[0] for v in plan_violations(b[None], s.bev, grid))
        off_a, col_a = (v[0] for v in plan_violations(a[None], s.bev, grid))
        assert off_a + col_a <= off_b + col_b
        if not (off_b or col_b):
            np.testing.assert_allclose(a, b, atol=1e-5)  # passes: unchanged
        if k in which:
            assert col_b and not col_a and off_a <= off_b
            assert np.abs(perturbed(b, yaw_rates, paces) - a).max(axis=(1, 2)).min() < 1e-5  # turned or slowed
    with pytest.raises(ValueError, match="check_paces=\\(1.5,\\)"):
        dataclasses.replace(cfg, check_paces=(1.5,))
    with pytest.raises(ValueError, match="check_collision_horizon_s=0"):
        dataclasses.replace(cfg, check_collision_horizon_s=0)
    with pytest.raises(ValueError, match="plan_check='map'"):
        dataclasses.replace(cfg, plan_check="map")


def test_set_planner_policy_changes_inference_settings_only(planner, monkeypatch):
    """`eval model --planner KEY=VALUE`: inference-time planner settings are typed and checked; others refused."""
    from tpsdrive.cli import _key_values
    from tpsdrive.errors import ConfigError

    monkeypatch.setattr(planner.model.planner, "config", planner.model.planner.config)  # restored after the test
    planner.set_planner_policy(_key_values(["plan_check=bev", "check_yaw_rates=[-0.1, 0.1]", "residual_scale=0"],
                                           "--planner"))
    cfg = planner.model.planner.config
    assert (cfg.plan_check, cfg.check_yaw_rates, cfg.residual_scale) == ("bev", (-0.1, 0.1), 0.0)
    with pytest.raises(ConfigError, match="'d_model' is not an inference-time setting"):
        planner.set_planner_policy({"d_model": 8})
    with pytest.raises(ConfigError, match="check_paces"):
        planner.set_planner_policy({"check_paces": "fast"})
    with pytest.raises(ConfigError, match="expected KEY=VALUE"):
        _key_values(["plan_check"], "--planner")


def test_a_sample_without_bev_is_refused(planner, items):
    import dataclasses

    s = dataclasses.replace(items[0][0], bev=None)
    with pytest.raises(ValueError, match="no BEV"):
        planner.plan([s])


def test_plan_cli_writes_a_png(run_dir, world, tmp_path):
    from tpsdrive.cli import main

    out = tmp_path / "plan.png"
    assert main(["plan", "--checkpoint", str(run_dir / "stage2"), "--dataroot", world.dataroot, "--split", SPLIT,
                 "--index", "3", "--out", str(out)]) == 0
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_evaluate_returns_one_metrics_row(planner, reader, tmp_path):
    from tpsdrive.eval.forecasting import PersistenceAgent
    from tpsdrive.eval.score import Scorer

    scorer = Scorer(reader, max_samples=4)
    row = scorer.score(planner, tmp_path / "eval")
    for key in ("stp3", "uniad"):
        assert set(row[key]) >= {"L2", "CR"} and math.isfinite(row[key]["L2"]["avg"]) and row[key]["n"] == 4
    for key in ("nds", "map", "pdms", "epdms"):
        assert math.isfinite(row[key]), (key, row[key])
    assert row["head"] == "frozen_stage0" and row["name"] == "TPS-Drive" and row["skipped"] == {}
    p = scorer.score(PersistenceAgent(planner), tmp_path / "persist")
    assert math.isfinite(p["nds"]) and math.isfinite(p["map"])
    # persistence plans no trajectory: its planning metrics are skipped with the reason, never a crash
    assert p["stp3"] is None and p["epdms"] is None and "plans no trajectory" in p["skipped"]["stp3"]


def test_a_finetuned_head_is_used_and_the_frozen_one_reported_beside_it(run_dir, reader, tmp_path):
    from tpsdrive.eval.forecasting import PersistenceAgent
    from tpsdrive.eval.score import score
    from tpsdrive.vlm.inference import HEAD_FINETUNED, TPSDrive

    tuned = TPSDrive.from_pretrained(run_dir / "stage2" / "model", detector_dir=run_dir / "stage0",
                                     head_dir=run_dir / "stage0" / "detector")  # a stand-in "fine-tuned" copy
    assert tuned.head_kind == HEAD_FINETUNED and tuned.head is not tuned.frozen_head
    assert tuned.plan([reader[0][0]])[0].head == HEAD_FINETUNED
    row = score(PersistenceAgent(tuned), reader, tmp_path / "p", max_samples=3)
    assert row["head"] == HEAD_FINETUNED and {"nds", "map", "nds_frozen_head", "map_frozen_head"} <= set(row)
    assert row["nds"] == pytest.approx(row["nds_frozen_head"])  # the same weights score the same


def test_compensated_persistence_moves_the_current_codes_back_by_the_ego_motion(planner, reader):
    """PersistenceAgent(compensate=True): B_t's codes shifted back by round(v_x dt / token size) rows (`shift_rows`)."""
    from tpsdrive.eval.forecasting import PersistenceAgent, shift_rows

    codes = np.arange(2 * 4 * 3).reshape(2, 4, 3)  # (L, H', W')
    moved = shift_rows(codes, 1)
    assert (moved[:, 1:] == codes[:, :3]).all() and (moved[:, 0] == codes[:, 0]).all()
    assert (shift_rows(codes, 0) == codes).all() and (shift_rows(codes, 9) == codes).all()
    with pytest.raises(ValueError, match="rows=-1"):
        shift_rows(codes, -1)
    grid = reader.bev_source.grid
    samples = [reader[i][0] for i in range(4)]
    dk = 16  # the fixture's ego covers < half a token in 0.5 s: stretch dt to 16 keyframes (8 s)
    plain = PersistenceAgent(planner).plan(samples)
    compensated = PersistenceAgent(planner, compensate=True, grid=grid, delta_keyframes=dk).plan(samples)
    shifted = 0
    for sample, same, comp in zip(samples, plain, compensated):
        rows = round(max(float(sample.kinematics.velocity[0]), 0.0) * dk * 0.5
                     / (grid.resolution_m * grid.shape[0] / same.world_codes.shape[-2]))
        assert (comp.world_codes == shift_rows(same.world_codes, rows)).all()
        assert same.trajectory is None and comp.token == sample.token
        shifted += rows > 0
    assert shifted, "no keyframe of the fixture moved a token: the test checks nothing"
    with pytest.raises(ValueError, match="needs the BEV grid and dt"):
        PersistenceAgent(planner, compensate=True, grid=grid)


def test_the_oracle_forecasts_the_codes_of_the_true_future_map(planner, reader):
    """OracleAgent's codes for keyframe t's future are the codes of B_{t+dt} itself: what persistence gives t+dt."""
    from tpsdrive.eval.forecasting import OracleAgent, PersistenceAgent

    items = [reader[i] for i in range(4)]
    oracle = OracleAgent(planner, reader).plan([s for s, _ in items], [t for _, t in items])
    persistence = {o.token: o.world_codes for o in PersistenceAgent(planner).plan([s for s, _ in items])}
    checked = 0
    for (sample, target), out in zip(items, oracle):
        if target.future_token is None:
            assert out.world_codes is None
        elif target.future_token in persistence:
            assert (out.world_codes == persistence[target.future_token]).all()
            checked += 1
    assert checked >= 1
    with pytest.raises(ValueError, match="needs the targets"):
        OracleAgent(planner, reader).plan([items[0][0]])


def test_a_dominant_persistence_prior_forecasts_the_current_codes_at_every_level(run_dir, items, tmp_path):
    """persistence_prior with huge beta / beta_l: the forecast (primary from the decoder, residual levels from
    the heads) is B_t's own encoding at every level -- the prior reaches both decode paths of inference."""
    import shutil

    from tpsdrive.vlm.inference import TPSDrive
    from tpsdrive.vlm.model import TPSDriveModel

    base = TPSDriveModel.from_pretrained(run_dir / "stage2" / "model")
    cfg = dataclasses.replace(base.config, persistence_prior=True)
    model = TPSDriveModel(cfg, backbone=base.backbone, planner=base.planner)
    model.residual_heads.load_state_dict(base.residual_heads.state_dict())
    with torch.no_grad():
        model.persistence.beta.fill_(1e4)
        model.residual_persistence.beta.fill_(1e4)
    run = tmp_path / "stage2"
    shutil.copytree(run_dir / "stage2", run)
    shutil.rmtree(run / "model")
    model.save_pretrained(run / "model")
    planner = TPSDrive.from_pretrained(run, detector_dir=run_dir / "stage0")
    outs = planner.plan([s for s, _ in items], future_poses=[t.future_ego_pose for _, t in items])
    for o in outs:
        np.testing.assert_array_equal(o.world_codes, o.current_codes)


def test_a_moved_run_loads_and_a_replaced_tokenizer_is_refused(run_dir, cfg, tmp_path):
    """run_config.json records the tokenizer's SHA-256 and each upstream dir relative to the run: a run moved together
    with its upstream dirs loads; a tokenizer retrained in place is refused in one line naming both hashes."""
    import json
    import shutil

    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.pretrained import state_sha256
    from tpsdrive.vlm.inference import TPSDrive, relative_dirs

    root = Path(shutil.copytree(run_dir, tmp_path / "run"))
    rc_path = root / "stage2" / "run_config.json"
    rc = json.loads(rc_path.read_text())
    tok_dir = root / "stage1" / "tokenizer"
    rc.update(stage="sft", tokenizer_dir=str(tok_dir.resolve()),
              upstream_sha256=state_sha256(AgentCentricTokenizer.from_pretrained(str(tok_dir)).state_dict()))
    rc.update(relative_dirs(rc, root / "stage2"))
    rc_path.write_text(json.dumps(rc))
    TPSDrive.from_pretrained(root / "stage2")
    moved = Path(shutil.move(str(root), str(tmp_path / "elsewhere")))  # the recorded absolute path is gone
    assert TPSDrive.from_pretrained(moved / "stage2").tokenizer is not None
    torch.manual_seed(123)  # "retrained in place": other weights under the same path
    AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").save_pretrained(str(moved / "stage1" / "tokenizer"))
    with pytest.raises(ValueError, match="is not the one .* was trained with") as e:
        TPSDrive.from_pretrained(moved / "stage2")
    assert "\n" not in str(e.value) and rc["upstream_sha256"][:12] in str(e.value)


def test_residual_inputs_reach_the_plan_and_zero_tables_plan_as_the_plain_model(run_dir, items, tmp_path):
    """TPSDrive.plan hands its own encoding of B_t's residual levels to the decoder: zero tables give the plain
    model's forecast and plan exactly, non-zero ones change the hidden states the planner reads."""
    import shutil

    from tpsdrive.vlm.inference import TPSDrive
    from tpsdrive.vlm.model import TPSDriveModel

    base = TPSDriveModel.from_pretrained(run_dir / "stage2" / "model")
    plans = {}
    for name, scale in (("plain", None), ("zero", 0.0), ("random", 1.0)):
        model = base
        if scale is not None:
            model = TPSDriveModel(dataclasses.replace(base.config, residual_inputs=True), backbone=base.backbone,
                                  planner=base.planner)
            model.residual_heads.load_state_dict(base.residual_heads.state_dict())
            with torch.no_grad():
                model.residual_inputs.table.weight.normal_(0, 1.0, generator=torch.Generator().manual_seed(0)).mul_(scale)
        run = tmp_path / name / "stage2"
        shutil.copytree(run_dir / "stage2", run)
        shutil.rmtree(run / "model")
        model.save_pretrained(run / "model")
        plans[name] = TPSDrive.from_pretrained(run, detector_dir=run_dir / "stage0").plan([s for s, _ in items])
    for p, z in zip(plans["plain"], plans["zero"]):
        np.testing.assert_array_equal(p.world_codes, z.world_codes)
        np.testing.assert_allclose(p.trajectory, z.trajectory, atol=1e-5)
    assert any(not np.allclose(p.trajectory, r.trajectory, atol=1e-4) for p, r in zip(plans["plain"], plans["random"]))


def test_a_primary_only_tokenizer_plans(run_dir, items, tmp_path):
    """Table 4's first rows: a primary-phase tokenizer (one level) and a world model without residual heads, with
    the persistence prior on: B_t has no residual codes, and the plan is made (it used to fail reshaping them)."""
    import json
    import shutil

    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.vlm.inference import TPSDrive
    from tpsdrive.vlm.model import TPSDriveModel

    tok = AgentCentricTokenizer.from_pretrained(run_dir / "stage1" / "tokenizer").set_phase("primary")
    tok.save_pretrained(str(tmp_path / "tokenizer"))
    base = TPSDriveModel.from_pretrained(run_dir / "stage2" / "model")
    model = TPSDriveModel(dataclasses.replace(base.config, num_residual_levels=0, persistence_prior=True),
                          backbone=base.backbone, planner=base.planner)
    run = tmp_path / "stage2"
    shutil.copytree(run_dir / "stage2", run)
    shutil.rmtree(run / "model")
    model.save_pretrained(run / "model")
    rc = json.loads((run / "run_config.json").read_text())
    rc["tokenizer_dir"] = str(tmp_path / "tokenizer")
    (run / "run_config.json").write_text(json.dumps(rc))
    planner = TPSDrive.from_pretrained(run, detector_dir=run_dir / "stage0")
    outs = planner.plan([s for s, _ in items[:2]])
    assert all(o.world_codes.shape[0] == 1 and np.isfinite(o.trajectory).all() for o in outs)
