"""The PDM metric cache (eval/pdm/metric_cache.py): entries per scene and rule set, reused, resumable after a
failure or an interruption, the same references in parallel and on a Ray cluster as computed in memory."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pdm_scenes import agent, make_scene, save_scenes_file

from tpsdrive.cli import main
from tpsdrive.eval.pdm import metric_cache
from tpsdrive.eval.pdm.evaluate import PDMEvalConfig, references
from tpsdrive.eval.pdm.metric_cache import build_cache
from tpsdrive.eval.pdm.rules import rules_config


@pytest.fixture(scope="module")
def scenes():
    out = []
    for i in range(6):
        s = make_scene(v0=6.0 + i, agents=[agent(f"lead{i}", 25.0 + 3 * i, 0.0, 5.0)])
        s.token = f"scene{i}"
        out.append(s)
    return out


def test_entries_are_written_once_and_equal_the_in_memory_references(scenes, tmp_path):
    refs, report = build_cache(scenes, tmp_path / "c")
    assert (report.written, report.reused, report.failed) == (6, 0, 0)
    assert refs == references(scenes)
    assert len(list((tmp_path / "c" / "entries").rglob("*.json"))) == 6
    manifest = json.loads((tmp_path / "c" / "manifest.json").read_text())
    assert manifest["format"] == "tpsdrive.pdm_metric_cache/1" and manifest["rules"] == "project"
    again, report = build_cache(scenes, tmp_path / "c")
    assert (report.written, report.reused) == (0, 6) and again == refs


def test_another_rule_set_gets_its_own_entries(scenes, tmp_path):
    build_cache(scenes, tmp_path / "c")
    refs, report = build_cache(scenes, tmp_path / "c", rules_config("navsim-v2"), "navsim-v2")
    assert (report.written, report.reused) == (6, 0)
    assert refs == references(scenes, rules_config("navsim-v2"))
    assert len(list((tmp_path / "c" / "entries").rglob("*.json"))) == 12


def test_a_failing_scene_is_reported_by_reason_and_retried(scenes, tmp_path, monkeypatch):
    real = metric_cache.scene_reference

    def flaky(scene, *a):
        if scene.token == "scene2":
            raise FloatingPointError("the tracker diverged\nsecond line")
        return real(scene, *a)

    monkeypatch.setattr(metric_cache, "scene_reference", flaky)
    refs, report = build_cache(scenes, tmp_path / "c")
    assert report.failures == {"scene2": "FloatingPointError: the tracker diverged"}
    assert report.by_reason() == {"FloatingPointError": 1} and refs[2] is None and report.written == 5
    assert "1 failed (FloatingPointError 1)" in report.summary()
    assert json.loads((tmp_path / "c" / "failures.json").read_text())["failures"] == report.failures
    monkeypatch.setattr(metric_cache, "scene_reference", real)
    refs, report = build_cache(scenes, tmp_path / "c")
    assert (report.written, report.reused, report.failed) == (1, 5, 0)
    assert refs == references(scenes) and not (tmp_path / "c" / "failures.json").exists()


def test_an_interrupted_run_keeps_what_it_finished(scenes, tmp_path, monkeypatch):
    real, calls = metric_cache.scene_reference, []

    def killed_at_the_fourth(scene, *a):
        calls.append(scene.token)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(scene, *a)

    monkeypatch.setattr(metric_cache, "scene_reference", killed_at_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        build_cache(scenes, tmp_path / "c")
    monkeypatch.setattr(metric_cache, "scene_reference", real)
    _, report = build_cache(scenes, tmp_path / "c")
    assert (report.written, report.reused) == (3, 3)


def test_a_broken_or_foreign_entry_is_computed_again(scenes, tmp_path):
    build_cache(scenes, tmp_path / "c")
    entries = sorted((tmp_path / "c" / "entries").rglob("*.json"))
    entries[0].write_text("{not json")
    doc = json.loads(entries[1].read_text())
    doc["key"] = "0" * 64
    entries[1].write_text(json.dumps(doc))
    refs, report = build_cache(scenes, tmp_path / "c")
    assert (report.written, report.reused) == (2, 4) and refs == references(scenes)


def test_processes_give_the_serial_references(scenes, tmp_path):
    refs, report = build_cache(scenes, tmp_path / "c", workers=2)
    assert report.workers == 2 and refs == references(scenes)


def test_a_changed_scene_is_a_new_entry(scenes, tmp_path):
    build_cache(scenes, tmp_path / "c")
    moved = [make_scene(v0=6.0, agents=[agent("lead0", 26.0, 0.0, 5.0)])] + scenes[1:]
    moved[0].token = "scene0"
    _, report = build_cache(moved, tmp_path / "c")
    assert (report.written, report.reused) == (1, 5)


def test_pdm_cache_cli_reports_and_eval_pdm_reuses(scenes, tmp_path, capsys):
    path = save_scenes_file(scenes, tmp_path / "scenes.json")
    assert main(["eval", "pdm-cache", "--scenes", str(path), "--rules", "navsim-v2", "--workers", "2"]) == 0
    assert "6 scenes: 6 written, 0 reused, 0 failed" in capsys.readouterr().out
    traj = tmp_path / "traj.json"
    traj.write_text(json.dumps({"format": "tpsdrive.pdm_trajectories/1",
                                "trajectories": {s.token: np.asarray(s.human).tolist() for s in scenes}}))
    out = tmp_path / "r.json"
    assert main(["eval", "pdm", "--scenes", str(path), "--trajectories", str(traj), "--rules", "navsim-v2",
                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["metric_cache"]["reused"] == 6 and res["metric_cache"]["written"] == 0 and res["rules"] == "navsim-v2"


def test_a_wrong_backend_is_one_line(scenes, tmp_path, capsys):
    path = save_scenes_file(scenes, tmp_path / "scenes.json")
    with pytest.raises(SystemExit) as e:
        main(["eval", "pdm-cache", "--scenes", str(path), "--backend", "dask"])
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and len(err) == 1 and "invalid choice: 'dask'" in err[0]


@pytest.mark.slow
def test_ray_single_node_cluster_gives_the_same_references(scenes, tmp_path):
    pytest.importorskip("ray")
    refs, report = build_cache(scenes, tmp_path / "c", PDMEvalConfig(), workers=2, backend="ray", chunk=2)
    assert report.backend == "ray" and (report.written, report.failed) == (6, 0)
    assert refs == references(scenes)
