"""`tpsdrive eval baselines` end to end on the session world (in-process CLI)."""

from __future__ import annotations

import json

from tpsdrive.cli import main
from tpsdrive.eval.baseline_tables import BASELINES


def test_baselines_command_writes_every_metric_and_table(world, tmp_path, capsys):
    out = tmp_path / "baselines"
    # the MLP is fitted on the val split itself here only to keep the test short (the command's default is train)
    assert main(["eval", "baselines", "--dataroot", world.dataroot, "--train-split", "synthetic_val", "--out", str(out),
                 "--workers", "2"]) == 0
    res = json.loads((out / "results.json").read_text())
    rows = {r["name"]: r for r in res["rows"]}
    assert list(rows) == list(BASELINES)
    human, cv = rows["Human (expert)"], rows["Constant velocity"]
    assert human["stp3"]["L2"]["avg"] == 0.0 and human["uniad"]["CR"]["avg"] == 0.0  # the metric's reference point
    assert cv["stp3"]["L2"]["avg"] > 0.1
    assert human["v1"]["pdms"] >= 0.9 and human["v2"]["epdms"] >= 0.9
    for r in rows.values():
        assert r["v1"]["n_scenes"] == res["n_pdm_scenes"] > 0 and 0.0 <= r["v2"]["epdms"] <= 1.0
    text = (out / "tables.md").read_text()
    assert text.count("| Method |") == 3 and "EPDMS" in text and "ST-P3 L2 Avg" in text
    assert r"\begin{tabular}" in (out / "tables.tex").read_text()
    assert "Human (expert)" in capsys.readouterr().out


def test_baselines_split_options_default_to_the_config_splits(monkeypatch, tmp_path, capsys):
    """--split is the scored split, --train-split the MLP's; both default to the config's val / train splits."""
    import tpsdrive.eval.baseline_tables as bt

    calls = []

    def fake_run(make_reader, dataroot, out_dir, train_split, val_split, workers=1):
        calls.append((train_split, val_split))
        return {"runtime_s": {"total": 0.0}}

    monkeypatch.setattr(bt, "run_baselines", fake_run)
    monkeypatch.setattr(bt, "tables", lambda res: "")
    base = ["eval", "baselines", "--dataroot", str(tmp_path), "--out", str(tmp_path / "out")]
    assert main(base) == 0
    assert main([*base, "--split", "synthetic_train", "--train-split", "synthetic_val"]) == 0
    assert calls == [("synthetic_train", "synthetic_val"), ("synthetic_val", "synthetic_train")]
