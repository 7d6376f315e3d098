"""The one scoring path (eval/score.py) and the agent interface (eval/agent.py), on the shared synthetic world."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from tpsdrive.config import load_config
from tpsdrive.data.datasets import make_reader
from tpsdrive.eval.agent import Agent, AgentOutput
from tpsdrive.eval.baseline_tables import baseline_agents, run_baselines
from tpsdrive.eval.baselines import BASELINES, ConstantVelocityAgent, EgoStatusMLPAgent, ExpertAgent
from tpsdrive.eval.score import Scorer, gt_reader, score
from tpsdrive.rl.scene_rewards import reward_metric

SPLIT = "synthetic_val"
N = 6  # keyframes scored


@pytest.fixture(scope="module")
def gt(world):
    """A reader of the shared world without a BEV source (the baselines do not read it)."""
    return gt_reader(make_reader(load_config(None, []), world.dataroot, SPLIT))


class Replay(Agent):
    """A non-privileged agent that replays given plans by token (what a test needs to pin a metric)."""

    name = "replay"

    def __init__(self, plans: dict[str, np.ndarray]) -> None:
        self.plans = plans

    def plan(self, samples, targets=None):
        return [AgentOutput(s.token, self.plans[s.token]) for s in samples]


def _gt_plans(reader, n: int) -> dict[str, np.ndarray]:
    return {reader[i][0].token: np.asarray(reader[i][1].trajectory.poses[:8], np.float64) for i in range(n)}


def test_the_expert_and_its_replay_score_alike_and_perfectly(gt, tmp_path):
    scorer = Scorer(gt, max_samples=N)
    expert = scorer.score(ExpertAgent(), tmp_path / "e")
    replay = scorer.score(Replay(_gt_plans(gt, N)), tmp_path / "r")
    assert expert["stp3"]["L2"]["avg"] == 0.0 and expert["uniad"]["CR"]["avg"] == 0.0
    for key in ("stp3", "uniad", "pdm_v1", "pdm_v2", "pdms", "epdms"):
        assert replay[key] == expert[key], key
    # a baseline forecasts nothing: the detection metrics are skipped with the reason, never a crash
    assert expert["nds"] is None and "forecasts no world codes" in expert["skipped"]["nds"]
    assert set(expert["skipped"]) == {"nds", "map"} and expert["n_keyframes"] == N and expert["name"] == BASELINES[3]


def test_a_one_metre_lateral_offset_is_one_metre_of_l2(gt, tmp_path):
    plans = {k: v + np.array([0.0, 1.0, 0.0]) for k, v in _gt_plans(gt, N).items()}
    row = score(Replay(plans), gt, tmp_path, max_samples=N)
    full = [i for i in range(N) if gt[i][1].trajectory.valid[:6].all()]
    assert full, "the fixture has no keyframe with a full 3 s future"
    for horizon in ("1s", "2s", "3s", "avg"):
        assert row["uniad"]["L2"][horizon] == pytest.approx(1.0)


def test_the_baselines_table_is_the_scorer_s_rows(world, gt, tmp_path):
    """`eval baselines` (run_baselines) gives every baseline the row `score` gives it: one scoring path."""
    cfg = load_config(None, [])
    res = run_baselines(lambda root, split: gt_reader(make_reader(cfg, root, split)), world.dataroot, tmp_path / "b",
                        "synthetic_train", SPLIT)
    scorer = Scorer(gt)
    agents = baseline_agents(gt_reader(make_reader(cfg, world.dataroot, "synthetic_train")))
    assert [a.name for a in agents] == [r["name"] for r in res["rows"]] == list(BASELINES)
    for agent, table_row in zip(agents, res["rows"]):
        row = scorer.score(agent, tmp_path / agent.name.replace(" ", "_"))
        assert row["stp3"] == table_row["stp3"] and row["pdm_v2"] == table_row["v2"], agent.name


def test_the_constant_velocity_agents_follow_the_kinematics(gt):
    samples = [gt[i][0] for i in range(3)]
    cv = ConstantVelocityAgent().plan(samples)
    for s, o in zip(samples, cv):
        assert o.trajectory.shape == (8, 3)
        np.testing.assert_allclose(o.trajectory[3, :2], 2.0 * np.asarray(s.kinematics.velocity))  # t = 4 x 0.5 s
    yaw = ConstantVelocityAgent(yaw_rate=True)
    assert yaw.name == BASELINES[1] and len(yaw.plan(samples)) == 3


def test_an_agent_that_breaks_the_contract_is_refused_in_one_line(gt, tmp_path):
    class Short(Agent):
        name = "short"

        def plan(self, samples, targets=None):
            return [AgentOutput(s.token, np.zeros((8, 3))) for s in samples[:-1]]

    class Half(Agent):
        name = "half"

        def plan(self, samples, targets=None):
            return [AgentOutput(s.token, np.zeros((8, 3)) if i % 2 else None) for i, s in enumerate(samples)]

    with pytest.raises(ValueError, match="returned 3 outputs for 4 samples"):
        score(Short(), gt, tmp_path, max_samples=4)
    with pytest.raises(ValueError, match="planned 2 of 4 keyframes"):
        score(Half(), gt, tmp_path, max_samples=4)
    with pytest.raises(ValueError, match="nothing to evaluate"):
        Scorer(gt, max_samples=0)
    with pytest.raises(ValueError, match="needs the targets"):
        ExpertAgent().plan([gt[0][0]])
    with pytest.raises(ValueError, match="fitted EgoStatusMLP"):
        from tpsdrive.eval.baselines import EgoStatusMLP

        EgoStatusMLPAgent(EgoStatusMLP())


def test_an_extra_metric_reads_the_plans_and_the_gt(gt, tmp_path):
    """Stage 3's reward as an extra column: the expert's L2 term is 0; the column is not in a plain row."""
    seen = {}

    def capture(scored):
        seen["shapes"] = scored.plans.shape, scored.gt.shape, scored.gt_valid.shape, len(scored.tokens)
        return {"probe": 1.0}, {}

    row = score(ExpertAgent(), gt, tmp_path, max_samples=N, extra=[capture, reward_metric()])
    assert seen["shapes"] == ((N, 8, 3), (N, 8, 3), (N, 8), N)
    assert row["probe"] == 1.0 and row["reward_terms"]["l2"] == pytest.approx(0.0, abs=1e-6)
    assert "reward_mean" not in score(ExpertAgent(), gt, tmp_path, max_samples=N)


def test_without_maps_the_pdm_scores_are_skipped_with_the_reason(world, tmp_path):
    """Data without map expansion (data.require_maps=false) has no drivable area or lanes: PDMS / EPDMS are skipped,
    naming the missing file; the open-loop metrics are still given. (Without the world-state sidecar the PDM scenes
    come from the annotations: tests/eval/test_pdm_export.py.)"""
    root = tmp_path / "data"
    shutil.copytree(world.dataroot, root, ignore=shutil.ignore_patterns("world_states", "expansion"))
    cfg = load_config(None, ["data.require_maps=false"])
    with pytest.warns(UserWarning):
        reader = gt_reader(make_reader(cfg, str(root), SPLIT))
        row = score(ConstantVelocityAgent(), reader, tmp_path / "e", max_samples=N)
    assert row["pdms"] is None and row["stp3"] is not None and "no map-expansion file" in row["skipped"]["pdms"]
    assert str(root / "maps" / "expansion") in row["skipped"]["epdms"]
    with pytest.warns(UserWarning):
        res = run_baselines(lambda r, split: gt_reader(make_reader(cfg, r, split)), str(root), tmp_path / "b",
                            "synthetic_train", SPLIT)
    assert "no map-expansion file" in res["skipped"]["epdms"] and res["rows"][0]["v2"] is None
    assert "skipped: no map-expansion file" in (Path(tmp_path / "b") / "tables.md").read_text()
