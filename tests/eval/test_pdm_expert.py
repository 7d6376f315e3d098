"""The human (expert) trajectories of the synthetic world score high PDMS / EPDMS, end to end.

Exporter -> scene JSON -> `tpsdrive eval pdm` (in-process) on synthetic_val of the session world.
NAVSIM's human agent scores PDMS 0.948; the issue's bar for our expert is a mean >= 0.90.
"""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from tpsdrive.cli import main
from tpsdrive.eval.pdm.evaluate import references, score_scenes
from tpsdrive.eval.pdm.export import export_scenes
from tpsdrive.eval.pdm.scene import load_scenes, save_scenes, save_trajectories


@pytest.fixture(scope="module")
def val_scenes(world):
    return export_scenes(world.dataroot, "synthetic_val")


def test_expert_scores_high_pdms_and_epdms(val_scenes):
    plans = {s.token: s.human for s in val_scenes}
    refs = references(val_scenes, workers=2)
    v1 = score_scenes(val_scenes, plans, "v1", workers=2, refs=refs)
    v2 = score_scenes(val_scenes, plans, "v2", workers=2, refs=refs)
    print("expert v1", round(v1["pdms"], 4), v1["subscores"])
    print("expert v2", round(v2["epdms"], 4), v2["subscores"])
    assert v1["pdms"] >= 0.90
    assert v2["epdms"] >= 0.90
    # the few misses are the LQR tracker's lag in tight turns (up to ~1.5 m at 4 m/s), not the log
    assert v1["subscores"]["nc"] >= 0.95 and v1["subscores"]["dac"] >= 0.95


def test_a_worse_plan_scores_lower(val_scenes):
    """Standing still everywhere: no progress where the reference moves, so EP and PDMS drop."""
    stand = {s.token: np.zeros((8, 3)) for s in val_scenes}
    human = {s.token: s.human for s in val_scenes}
    refs = references(val_scenes, workers=2)
    assert score_scenes(val_scenes, stand, "v1", workers=2, refs=refs)["pdms"] < score_scenes(
        val_scenes, human, "v1", workers=2, refs=refs)["pdms"] - 0.2


def test_cli_writes_result_and_reuses_the_cache(val_scenes, tmp_path, capsys):
    scenes = val_scenes[:12]
    save_scenes(scenes, str(tmp_path / "scenes.json"))
    assert [s.token for s in load_scenes(str(tmp_path / "scenes.json"))] == [s.token for s in scenes]
    save_trajectories({s.token: s.human for s in scenes}, str(tmp_path / "traj.json"))
    args = ["eval", "pdm", "--scenes", str(tmp_path / "scenes.json"), "--trajectories", str(tmp_path / "traj.json"),
            "--version", "v2", "--out", str(tmp_path / "r.json")]
    assert main(args) == 0
    first = json.loads((tmp_path / "r.json").read_text())
    assert (tmp_path / "scenes.json.pdm_cache" / "manifest.json").is_file()
    assert main(args) == 0
    second = json.loads((tmp_path / "r.json").read_text())
    assert first["per_scene"] == second["per_scene"] and first["n_scenes"] == 12
    assert "EPDMS" in capsys.readouterr().out


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into read-only directories")
def test_a_read_only_scenes_directory_scores_without_the_cache(val_scenes, tmp_path):
    scenes = val_scenes[:4]
    ro = tmp_path / "ro"
    ro.mkdir()
    save_scenes(scenes, str(ro / "scenes.json"))
    save_trajectories({s.token: s.human for s in scenes}, str(ro / "traj.json"))
    os.chmod(ro, 0o555)
    try:
        with pytest.warns(UserWarning, match="metric cache was not written"):
            assert main(["eval", "pdm", "--scenes", str(ro / "scenes.json"), "--trajectories", str(ro / "traj.json"),
                         "--version", "v1", "--out", str(tmp_path / "r.json")]) == 0
        assert json.loads((tmp_path / "r.json").read_text())["n_scenes"] == 4
    finally:
        os.chmod(ro, 0o755)


def test_a_cache_that_cannot_be_written_is_a_warning(val_scenes, tmp_path):
    """(as root, where a read-only directory is still writable: a file where the cache directory should be)"""
    from tpsdrive.eval.pdm.metric_cache import build_cache

    (tmp_path / "c").write_text("a file, not a directory")
    with pytest.warns(UserWarning, match="metric cache was not written"):
        refs, report = build_cache(val_scenes[:3], tmp_path / "c")
    assert len(refs) == 3 and all(r is not None for r in refs) and report.written == 0


def test_cli_one_line_errors(tmp_path, capsys):
    (tmp_path / "bad.json").write_text('{"format": "something-else"}')
    (tmp_path / "t.json").write_text('{"format": "tpsdrive.pdm_trajectories/1", "trajectories": {}}')
    assert main(["eval", "pdm", "--scenes", str(tmp_path / "bad.json"), "--trajectories", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "something-else" in err and "tpsdrive.pdm_scenes/1" in err
