"""The Table-4 ablation (tpsdrive.experiments.method_ablation): seeding, the summary, and a slow end-to-end run."""

from __future__ import annotations

import dataclasses
import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import json

import pytest
import torch

from tpsdrive.config import load_config
from tpsdrive.config import ConfigError
from tpsdrive.experiments.method_ablation import (METRICS, ROWS, SCENE_ROW, CallClock, add_runtime, collect_ablation,
                                                  markdown_table, parse_scene_terms, seeded, summarise)


def test_seeded_sets_every_training_seed_and_nothing_else():
    cfg = load_config("configs/demo.yaml")
    s = seeded(cfg, 7)
    seeds = [s.stage0.seed, s.stage1_primary.seed, s.stage1_residual.seed, s.head_finetune.seed, s.stage2.seed,
             s.stage2.model.seed, s.stage2.model.vlm.seed, s.stage3.seed]
    assert seeds == [7] * len(seeds)
    assert s.stage2.planner_fit.seed == cfg.stage2.planner_fit.seed  # the planner fit keeps its own (as before)
    assert s.data == cfg.data and s.stage2.steps == cfg.stage2.steps and s.tokenizer == cfg.tokenizer
    # the run seed from --set is the same; it is applied once, so a later replace of one section's seed is kept
    assert load_config("configs/demo.yaml", ["seed=7"]) == s and s.seed is None
    later = dataclasses.replace(s, stage3=dataclasses.replace(s.stage3, seed=9))
    assert later.stage3.seed == 9 and later.stage0.seed == 7
    assert load_config("configs/paper.yaml", ["seed=3"]).stage2.model.vlm.seed == 3  # no planner fit there
    with pytest.raises(ConfigError, match="seed=5 and stage0.seed=3"):
        load_config("configs/demo.yaml", ["seed=5", "stage0.seed=3"])


def test_summary_is_mean_population_std_and_every_seed():
    got = summarise([1.0, 2.0, 4.0])
    assert got["per_seed"] == [1.0, 2.0, 4.0]
    assert got["mean"] == pytest.approx(7 / 3) and got["std"] == pytest.approx(((16 + 1 + 25) / 9 / 3) ** 0.5)
    rows = [{"name": n, "seeds": [0, 1], **{m: summarise([0.5, 1.5]) for m in METRICS}} for n in ROWS]
    table = markdown_table(rows)
    assert table.count("\n| ") == len(ROWS) and "1.000 ± 0.500" in table and "+ reward-driven refinement" in table


def test_a_seeds_runtime_adds_up_over_its_calls(tmp_path):
    assert add_runtime(tmp_path / "seed0", 100.0) == 100.0
    assert add_runtime(tmp_path / "seed0", 20.5) == 120.5  # a resumed call adds its own time
    assert json.loads((tmp_path / "seed0" / "runtime.json").read_text()) == {"calls_s": [100.0, 20.5], "total_s": 120.5}


def test_a_killed_call_keeps_its_time_up_to_its_last_tick(tmp_path):
    add_runtime(tmp_path / "seed0", 100.0)
    clock = CallClock(tmp_path / "seed0")
    assert clock.tick(30.0) == 130.0  # after its first stage
    assert clock.tick(50.0) == 150.0  # the same call's entry is rewritten, not appended
    # the call is killed here: the next call finds both entries and appends its own
    assert json.loads((tmp_path / "seed0" / "runtime.json").read_text())["calls_s"] == [100.0, 50.0]
    assert CallClock(tmp_path / "seed0").tick(5.0) == 155.0


def test_collect_summarises_the_seeds_scored_rows_and_names_a_missing_one(tmp_path):
    cfg = load_config("configs/demo.yaml")
    for seed in (0, 1):
        for i, name in enumerate(ROWS):
            d = tmp_path / f"seed{seed}" / name / "eval"
            d.mkdir(parents=True)
            score = {m: float(10 * seed + i) for m in METRICS}
            (d / "score.json").write_text(json.dumps({**score, "n_keyframes": 1040}))
    add_runtime(tmp_path / "seed1", 300.0)
    res = collect_ablation(cfg, tmp_path, seeds=(0, 1))
    assert [r["name"] for r in res["rows"]] == list(ROWS)
    assert res["rows"][2]["l2"] == {"mean": 7.0, "std": 5.0, "per_seed": [2.0, 12.0]}
    assert res["n_val_keyframes"] == 1040 and res["seed_runtime_s"] == {"1": 300.0}
    assert json.loads((tmp_path / "results.json").read_text())["rows"] == res["rows"]
    # the scene-terms row: collected (and required) only when asked for, labelled with its weights
    with pytest.raises(FileNotFoundError, match=f"seed0/{SCENE_ROW}/eval/score.json"):
        collect_ablation(cfg, tmp_path, seeds=(0, 1), scene_terms={"collision": 5.0})
    for seed in (0, 1):
        d = tmp_path / f"seed{seed}" / SCENE_ROW / "eval"
        d.mkdir(parents=True)
        (d / "score.json").write_text(json.dumps({**{m: float(seed) for m in METRICS}, "n_keyframes": 1040}))
    res = collect_ablation(cfg, tmp_path, seeds=(0, 1), scene_terms={"collision": 5.0, "drivable": 2.5})
    assert [r["name"] for r in res["rows"]] == [*ROWS, SCENE_ROW]
    assert res["rows"][-1]["scene_terms"] == {"collision": 5.0, "drivable": 2.5}
    assert res["rows"][-1]["l2"]["per_seed"] == [0.0, 1.0]
    assert "scene reward terms on (collision 5, drivable 2.5)" in (tmp_path / "table.md").read_text()
    (tmp_path / "seed1" / "reward_refined" / "eval" / "score.json").unlink()
    with pytest.raises(FileNotFoundError, match="seed1/reward_refined/eval/score.json"):
        collect_ablation(cfg, tmp_path, seeds=(0, 1))


def test_scene_terms_parse_and_name_a_bad_item():
    assert parse_scene_terms(["collision=5", "drivable=0.5"]) == {"collision": 5.0, "drivable": 0.5}
    for items, fragment in ((["colision=5"], "'colision=5'.*one of collision, drivable, pdm"),
                            (["collision"], "TERM=WEIGHT"), (["pdm=x"], "weight 'x' is not a number"),
                            (["drivable=-1"], ">= 0"), (["drivable=nan"], ">= 0"),
                            (["collision=0", "pdm=0"], "at least one")):
        with pytest.raises(ConfigError, match=fragment):
            parse_scene_terms(items)


@pytest.mark.slow
def test_ablation_end_to_end_on_a_tiny_setup(tmp_path):
    """Two seeds of the four rows on a 5-scene world with tiny models: results.json has the documented form."""
    from tiny_tpsdrive import SFT_TINY as TINY

    from tpsdrive.cli import main

    torch.set_num_threads(1)
    steps = ["stage0.steps=2", "stage1_primary.steps=2", "stage1_residual.steps=2", "head_finetune.steps=2",
             "stage2.steps=2", "stage2.warmup_steps=0", "stage2.batch_size=2", "stage3.steps=2",
             "stage3.save_every=2", "stage3.batch_size=2",
             "stage3.group_size=2", "stage3.max_scene_tokens=120", "data.n_scenes=5"]
    sets = [a for o in TINY + steps for a in ("--set", o)]
    assert main(["experiment", "ablation", "--config", "configs/demo.yaml", "--out", str(tmp_path),
                 "--seeds", "0", "1", "--scene-terms", "collision=1", "drivable=1", *sets]) == 0
    res = json.loads((tmp_path / "results.json").read_text())
    assert [r["name"] for r in res["rows"]] == [*ROWS, SCENE_ROW]
    for r in res["rows"]:
        assert r["seeds"] == [0, 1]
        for m in METRICS:
            assert len(r[m]["per_seed"]) == 2 and set(r[m]) == {"mean", "std", "per_seed"}
    assert res["cr_step_percent"] == pytest.approx(100.0 / res["n_val_keyframes"])
    assert set(res["seed_runtime_s"]) == {"0", "1"} and sum(res["seed_runtime_s"].values()) <= res["runtime_s"]
    # rows 3 and 4 share the residual tokenizer and its SFT: row 4 starts from row 3's model
    rc = json.loads((tmp_path / "seed0" / "reward_refined" / "run_config.json").read_text())
    assert rc["sft_dir"] == str((tmp_path / "seed0" / "task_guided_residual" / "stage2").resolve())
    # the scene-terms row: the same SFT model, the same Stage 3 but for the reward's scene weights
    rs = json.loads((tmp_path / "seed0" / SCENE_ROW / "run_config.json").read_text())
    assert rs["sft_dir"] == rc["sft_dir"]
    assert (rs["stage3"]["reward"]["collision"], rs["stage3"]["reward"]["drivable"]) == (1.0, 1.0)
    assert {k: v for k, v in rs["stage3"].items() if k != "reward"} == {k: v for k, v in rc["stage3"].items()
                                                                        if k != "reward"}
    # a primary-only tokenizer gives a world model without residual heads
    wm = json.loads((tmp_path / "seed0" / "recon_only" / "stage2" / "model" / "world_model.json").read_text())
    assert wm["config"]["num_residual_levels"] == 0
    assert (tmp_path / "table.md").read_text().startswith("| Method |")
