"""`tpsdrive demo --quick` end to end (slow: several minutes on 2 cores).

    .venv/bin/python -m pytest -m slow tests/test_demo.py
"""

from __future__ import annotations

import json

import pytest

from tpsdrive.cli import main


@pytest.mark.slow
def test_quick_demo_writes_the_report_and_every_metrics_row(tmp_path):
    out = tmp_path / "demo"
    assert main(["demo", "--config", "configs/demo.yaml", "--out", str(out), "--quick"]) == 0
    report = (out / "report.md").read_text()
    assert "## Stage 0 and Stage 1" in report and "## Stage 2, Stage 3 and the evaluation" in report
    rows = json.loads((out / "metrics.json").read_text())["rows"]
    assert set(rows) == {"tps_drive", "tps_drive_stage3", "tps_drive_ego", "persistence", "oracle_future_codes",
                         "constant_velocity", "constant_velocity_yaw_rate", "ego_status_mlp", "expert"}
    for key in ("tps_drive", "tps_drive_stage3", "tps_drive_ego"):
        assert {"n_keyframes", "stp3", "uniad", "nds", "map", "nds_frozen_head", "map_frozen_head", "pdms", "epdms",
                "skipped"} <= set(rows[key])
        assert rows[key]["skipped"] == {}  # the synthetic world gives every metric
    assert set(rows["persistence"]) == set(rows["oracle_future_codes"]) == {"nds", "map", "nds_frozen_head",
                                                                           "map_frozen_head"}
    # each variant recorded the heads inference reads, and TPS-Drive* reads the ego status
    for d, ego in (("stage2", False), ("stage2_ego", True)):
        rc = json.loads((out / d / "run_config.json").read_text())
        assert rc["head_dir"].endswith("stage1_head") and rc["detector_dir"].endswith("stage0")
        assert rc["stage2"]["model"]["prompt"]["ego_status"] is ego
        assert rc["stage2"]["model"]["planner"]["ego_dim"] == (5 if ego else 0)
    assert "head fine-tuned on decoded features" in report and "TPS-Drive*" in report
    assert "Stage 2 vs Stage 3" in report and (out / "stage3" / "model").is_dir()
    assert set(json.loads((out / "metrics.json").read_text())["runtime_s"]) >= {
        "stage2_sft_tps_drive", "stage3_grpo_tps_drive", "evaluation_tps_drive_stage3"}
    assert rows["expert"]["stp3"]["L2"]["avg"] == 0.0


def test_report_cells_show_a_dash_for_a_metric_the_run_could_not_give():
    from tpsdrive.demo import _num

    assert _num(None) == "—" and _num(0.123456) == "0.1235" and _num(2.0, "{:.2f}") == "2.00"
