"""The stage sequence, once (training/pipeline.py): its order and layout, and `tpsdrive train all` on a tiny setup."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tiny_tpsdrive import TINY
from tpsdrive.config import load_config
from tpsdrive.training.pipeline import HEAD_DIR, Pipeline

STEPS = ["stage0.steps=2", "stage1_primary.steps=2", "stage1_residual.steps=2", "head_finetune.steps=2",
         "stage2.steps=2", "stage2.warmup_steps=0", "stage2.batch_size=2", "stage2.planner_fit.steps=2",
         "stage2.planner_fit.warmup_steps=0", "stage3.steps=2", "stage3.save_every=2", "stage3.batch_size=2",
         "stage3.group_size=2", "stage3.max_scene_tokens=120"]


def test_the_order_and_the_layout_of_the_stages(tmp_path):
    cfg = load_config("configs/demo.yaml", ["stage3.in_demo=true", "stage2.variants=[tps_drive, tps_drive_ego]"])
    steps = Pipeline(cfg, tmp_path / "data", tmp_path / "run").steps()
    assert [s.key for s in steps] == ["stage0", "stage1_primary", "stage1_residual", "head_finetune",
                                      "stage2_sft_tps_drive", "stage3_grpo_tps_drive", "stage2_sft_tps_drive_ego"]
    assert [s.out.name for s in steps] == ["stage0", "stage1_primary", "stage1_residual", HEAD_DIR, "stage2",
                                           "stage3", "stage2_ego"]
    assert [s.name for s in steps if s.variant] == ["TPS-Drive", "TPS-Drive + Stage 3", "TPS-Drive*"]
    ego_only = load_config("configs/demo.yaml", ["stage3.in_demo=false", "stage2.variants=[tps_drive_ego]"])
    assert [s.key for s in Pipeline(ego_only, tmp_path, tmp_path).steps()][4:] == ["stage2_sft_tps_drive_ego"]


@pytest.mark.slow
def test_train_all_writes_every_stage_and_a_second_call_reuses_them(world, tmp_path, capsys):
    from tpsdrive.cli import main

    out = tmp_path / "run"
    sets = [a for o in TINY + STEPS + ["stage2.variants=[tps_drive_ego]", "stage3.in_demo=true"]
            for a in ("--set", o)]
    argv = ["train", "all", "--config", "configs/demo.yaml", "--dataroot", world.dataroot, "--out", str(out), *sets]
    assert main(argv) == 0
    for d, export in (("stage0", "detector"), ("stage1_primary", "tokenizer"), ("stage1_residual", "tokenizer"),
                      (HEAD_DIR, "detector"), ("stage2_ego", "model"), ("stage3_ego", "model")):
        assert (out / d / export).is_dir(), d
    rc = json.loads((out / "stage2_ego" / "run_config.json").read_text())
    assert Path(rc["head_dir"]).resolve() == (out / HEAD_DIR).resolve()
    stamp = {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")}
    capsys.readouterr()
    assert main(argv) == 0  # every stage finished: nothing is trained again
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*.safetensors")} == stamp
    assert main([*argv, "--restart"]) == 2
    assert "remove a stage's directory" in capsys.readouterr().err
