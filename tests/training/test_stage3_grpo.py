"""Stage 3 (GRPO refinement) end to end on the session world: what a 2-step run trains and freezes, exact resume.

The Stage-2 model it refines is a 2-step SFT run of test_stage2_sft.py's tiny setup (random
tokenizer, smallest tiny Qwen3.5-VL, no cameras).
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import dataclasses
import json
from pathlib import Path

import pytest
import torch
from tiny_tpsdrive import SFT_SPLIT as SPLIT, SFT_STEPS as STEPS, SFT_TINY as TINY, sets

from tpsdrive.cli import main
from tpsdrive.config import load_config
from tpsdrive.training.checkpoint import load_checkpoint
from tpsdrive.training.loop import LAST
from tpsdrive.vlm.model import TPSDriveModel

GRPO = ["stage3.steps=2", "stage3.batch_size=2", "stage3.group_size=2", "stage3.inner_epochs=2", "stage3.save_every=2",
        "stage3.max_scene_tokens=120", "stage3.lr=0.001"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread


@pytest.fixture(scope="module")
def cfg():
    return load_config(None, TINY + STEPS + GRPO)


@pytest.fixture(scope="module")
def sft_dir(world, cfg, tmp_path_factory) -> Path:
    """A Stage-2 output (model + run_config + SFT cache) of 2 SFT steps on a random tokenizer."""
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.training.stage2_sft import train_sft

    root = tmp_path_factory.mktemp("grpo")
    torch.manual_seed(0)
    AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").save_pretrained(  # a finished Stage 1: all L levels
        str(root / "stage1" / "tokenizer"))
    train_sft(cfg, make_reader(cfg, world.dataroot, SPLIT), root / "stage1", root / "stage2", progress=False)
    return root / "stage2"


def logs(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]


def test_two_step_grpo_run_trains_the_policy_and_freezes_the_rest(world, sft_dir, tmp_path):
    out = tmp_path / "s3"
    assert main(["train", "grpo", "--sft", str(sft_dir), "--out", str(out), "--dataroot", world.dataroot,
                 *sets(TINY + STEPS + GRPO)]) == 0
    before = dict(TPSDriveModel.from_pretrained(sft_dir / "model").named_parameters())
    after = dict(TPSDriveModel.from_pretrained(out / "model").named_parameters())
    assert before.keys() == after.keys()
    changed = sorted(n for n in before if not torch.equal(before[n], after[n]))
    same = sorted(n for n in before if torch.equal(before[n], after[n]))
    # trained: the LM's LoRA, the new token rows (tied embedding / head delta) and the whole planner
    lora = [n for n in before if "lora_" in n and ".visual." not in n]
    rows = [n for n in before if "trainable_tokens_delta" in n]
    planner = [n for n in before if n.startswith("planner.")]
    assert lora and rows and planner
    assert set(changed) == set(lora) | set(rows) | set(planner), sorted(set(changed) ^ (set(lora) | set(rows) | set(planner)))[:6]
    # frozen: the base weights, the vision tower (no cameras: nothing feeds it), the residual heads
    assert any(n.startswith("residual_heads.") for n in same)
    assert any(".visual." in n for n in same)
    assert any("embed_tokens" in n and "delta" not in n for n in same)
    assert not [n for n in same if n in lora or n in rows or n in planner]
    # the logs: rollouts and the objective's diagnostics; the first inner epoch has ratio exactly 1
    first, second = logs(out)
    for k in ("reward_mean", "reward_std", "advantage_abs", "kl", "clip_fraction", "ratio_mean", "l_clip",
              "l_plan_rl", "l_bc", "r_l2", "r_jerk", "r_curvature", "r_yaw_rate", "r_reverse"):
        assert k in first and torch.isfinite(torch.tensor(first[k])), k
    assert first["ratio_mean"] == pytest.approx(1.0, abs=1e-6) and first["clip_fraction"] == 0.0
    assert first["kl"] == pytest.approx(0.0, abs=1e-6)  # the policy starts at the reference
    assert second["reward_mean"] == first["reward_mean"]  # mu = 2: the same rollouts in both steps
    assert second["ratio_mean"] != first["ratio_mean"]  # after one update the ratio moved
    rc, rc2 = (json.loads((d / "run_config.json").read_text()) for d in (out, sft_dir))
    assert rc["tokenizer_dir"] == rc2["tokenizer_dir"]
    assert rc2["dataroot_read"] == str(Path(world.dataroot).resolve())  # what `experiment stage3` falls back on


def test_resume_at_a_round_boundary_reproduces_the_run(world, cfg, sft_dir, tmp_path):
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.training.stage3_grpo import train_grpo

    c = dataclasses.replace(cfg, stage3=dataclasses.replace(cfg.stage3, steps=4, save_every=2))
    reader = make_reader(c, world.dataroot, SPLIT)
    train_grpo(c, reader, sft_dir, tmp_path / "full", progress=False)
    train_grpo(c, reader, sft_dir, tmp_path / "resumed", progress=False, stop_at=2)
    assert load_checkpoint(tmp_path / "resumed" / LAST)[2]["step"] == 2
    train_grpo(c, reader, sft_dir, tmp_path / "resumed", progress=False)
    assert logs(tmp_path / "resumed") == logs(tmp_path / "full")
    first, _, third, _ = logs(tmp_path / "full")
    assert third["reward_mean"] != first["reward_mean"]  # round 2: new rollouts


def test_scene_reward_terms_enter_stage3s_reward(world, cfg, sft_dir, tmp_path):
    """collision / drivable / pdm on: their terms are logged and the rollouts' reward is the weighted sum."""
    from tpsdrive.config import ConfigError
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.training.stage2_sft import sft_samples
    from tpsdrive.training.stage3_grpo import train_grpo

    rw = dataclasses.replace(cfg.stage3.reward, collision=0.5, drivable=2.0, pdm=1.0)
    c = dataclasses.replace(cfg, stage3=dataclasses.replace(cfg.stage3, reward=rw, max_prompts=2))
    reader = make_reader(c, world.dataroot, SPLIT)
    train_grpo(c, reader, sft_dir, tmp_path / "s3", progress=False)
    assert json.loads((tmp_path / "s3" / "run_config.json").read_text())["samples"] == 2  # max_prompts
    first = logs(tmp_path / "s3")[0]
    weights = {**rw.weights(), "drivable": rw.drivable, "pdm": rw.pdm}
    assert first["reward_mean"] == pytest.approx(-sum(w * first[f"r_{k}"] for k, w in weights.items()), rel=1e-5)
    assert first["r_pdm"] > 0.0  # an untrained planner's plans lose PDMS (> 1 if they reverse: v1's EP is unclipped)
    assert 0.0 <= first["r_drivable"] <= 1.0 and 0.0 <= first["r_collision"] <= 1.0
    rc2 = json.loads((sft_dir / "run_config.json").read_text())
    samples, _ = sft_samples(c, reader, rc2["tokenizer_dir"], sft_dir / "sft_cache", False)
    with pytest.raises(ConfigError, match="training reader"):
        train_grpo(c, samples, sft_dir, tmp_path / "no_reader", progress=False)


def test_snapshot_reference_scores_the_stage2_policy_and_gives_the_policy_back(sft_dir):
    """pi_ref from the snapshot of the trainable tensors is bit-equal to a full frozen copy of the Stage-2 model."""
    import copy

    from tpsdrive.rl.reference import SnapshotReference
    from tpsdrive.rl.rollouts import world_logprobs
    from tpsdrive.training.stage2_sft import freeze_unfed_parts
    from tpsdrive.training.stage3_grpo import frozen_in_stage3

    policy = TPSDriveModel.from_pretrained(sft_dir / "model", trainable=True)
    freeze_unfed_parts(policy)
    frozen_in_stage3(policy)
    stage2 = copy.deepcopy(policy)
    ref = SnapshotReference(policy)
    # it holds the backbone's trainable tensors (LoRA, token-row deltas), not the planner or a second model
    assert ref.names and all("lora_" in n or "trainable_tokens_delta" in n for n in ref.names)
    assert ref.numel() < sum(p.numel() for p in policy.backbone.parameters()) / 10
    with torch.no_grad():  # "training": every trainable tensor moves
        for p in policy.parameters():
            if p.requires_grad:
                p.add_(0.05 * torch.randn_like(p))
    params = list(policy.parameters())
    trained = [p.detach().clone() for p in params]
    vocab = policy.backbone.vocab
    gen = torch.Generator().manual_seed(0)
    seq = torch.randint(0, vocab.bev_start, (2, 24), generator=gen)
    codes = torch.randint(0, vocab.num_codes, (2, 6), generator=gen)
    world = torch.arange(10, 16).expand(2, -1)
    seq[:, 10:16] = codes + vocab.bev_start
    args = (seq, torch.ones_like(seq), world, codes, 1.0)
    want, _ = world_logprobs(stage2, *args)
    with ref.swapped_in():
        got, _ = world_logprobs(policy, *args)
    assert torch.equal(got, want)
    # afterwards: the same parameter objects, holding the trained values, differentiable again
    assert all(p is q for p, q in zip(policy.parameters(), params))
    assert all(torch.equal(p, t) for p, t in zip(params, trained))
    logp, _ = world_logprobs(policy, *args)
    assert not torch.equal(logp, want)
    logp.sum().backward()
    assert all(p.grad is not None for n, p in policy.backbone.named_parameters() if n in ref.names)
    with pytest.raises(RuntimeError, match="inside"):  # an error inside gives the trained values back too
        with ref.swapped_in():
            raise RuntimeError("inside")
    assert all(torch.equal(p, t) for p, t in zip(params, trained))


def test_stage3_config_errors_name_the_value():
    for override, fragment in (("stage3.group_size=1", "group_size=1"), ("stage3.steps=3", "multiples of inner_epochs"),
                               ("stage3.planner_scheduler=euler", "planner_scheduler='euler'"),
                               ("stage3.reward.l2=-1", "l2"), ("stage3.max_prompts=-1", "max_prompts=-1")):
        with pytest.raises(Exception, match=fragment):
            load_config(None, [override])


@pytest.mark.slow  # ~3 min on 2 cores: three scorings of the val split and two Stage-3 runs
def test_stage3_seeds_experiment_scores_stage2_once_and_every_seed(world, sft_dir, tmp_path, monkeypatch):
    """`tpsdrive experiment stage3`: results.json's form, the verdicts follow the numbers, a re-run reads the scores."""
    from tpsdrive.experiments import method_ablation, stage3_seeds
    from tpsdrive.perception.centerpoint import CenterPointHead

    cfg = load_config(None, TINY + STEPS + GRPO)
    stage0 = sft_dir.parent / "stage0" / "detector"  # the detector TPSDrive.from_pretrained looks for
    if not stage0.is_dir():
        torch.manual_seed(0)
        head = CenterPointHead(cfg.detector)
        head.save_pretrained(stage0)
    out = tmp_path / "s3seeds"
    args = ["experiment", "stage3", "--sft", str(sft_dir), "--out", str(out),  # no --dataroot: the SFT run's
            "--seeds", "0", "1", *sets(TINY + STEPS + GRPO)]
    assert main(args) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["seeds"] == [0, 1]
    assert set(res["stage2"]) == set(stage3_seeds.METRICS) == set(res["stage3"]) == set(res["better"])
    for m, s in res["stage3"].items():
        assert len(s["per_seed"]) == 2 and s["mean"] == pytest.approx(sum(s["per_seed"]) / 2)
        new, old = s["mean"], res["stage2"][m]
        want = new >= old if m == "epdms" else (new > old if stage3_seeds.HIGHER_IS_BETTER[m] else new < old)
        assert res["better"][m] == want, m
    # each seed trained its own Stage 3 from the same checkpoint, with its own seed
    for seed in (0, 1):
        rc = json.loads((out / f"seed{seed}" / "run_config.json").read_text())
        assert rc["sft_dir"] == str(sft_dir.resolve()) and rc["stage3"]["seed"] == seed
    assert (out / "table.md").read_text().startswith("| Model |")

    def no_rescoring(*a, **k):
        raise AssertionError("a scored model was scored again")

    monkeypatch.setattr(stage3_seeds, "_score", no_rescoring)
    monkeypatch.setattr(method_ablation, "_score", no_rescoring)
    assert main(args) == 0
    again = json.loads((out / "results.json").read_text())
    assert again["stage2"] == res["stage2"] and again["stage3"] == res["stage3"]


def test_residual_inputs_run_through_sft_and_grpo_and_stay_frozen_in_stage3(world, tmp_path):
    """stage2.model.residual_inputs: SFT trains the tables (they leave zero), Stage 3's rollouts and log-probs
    read B_t's residual codes (the first inner epoch's ratio is exactly 1: the scoring pass saw what the
    decoder saw) and leave the tables frozen, like the other parts pi_ref does not snapshot."""
    from tpsdrive.data.datasets import make_reader
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.training.stage2_sft import train_sft

    over = TINY + STEPS + GRPO + ["stage2.model.residual_inputs=true"]
    cfg = load_config(None, over)
    torch.manual_seed(0)
    AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").save_pretrained(str(tmp_path / "stage1" / "tokenizer"))
    train_sft(cfg, make_reader(cfg, world.dataroot, SPLIT), tmp_path / "stage1", tmp_path / "stage2", progress=False)
    sft = TPSDriveModel.from_pretrained(tmp_path / "stage2" / "model")
    assert sft.residual_inputs is not None and float(sft.residual_inputs.table.weight.abs().max()) > 0
    out = tmp_path / "s3"
    assert main(["train", "grpo", "--sft", str(tmp_path / "stage2"), "--out", str(out), "--dataroot", world.dataroot,
                 *sets(over)]) == 0
    after = TPSDriveModel.from_pretrained(out / "model")
    assert torch.equal(after.residual_inputs.table.weight, sft.residual_inputs.table.weight)
    first = logs(out)[0]
    assert first["ratio_mean"] == pytest.approx(1.0, abs=1e-6) and first["kl"] == pytest.approx(0.0, abs=1e-6)
