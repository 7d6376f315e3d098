"""`tpsdrive eval model` in-process on the session world with a tiny random TPS-Drive run (tests/tiny_tpsdrive.py):
the row's keys, every metric on the real nuScenes layout (no world-state sidecar), and one-line errors with no
output file."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import json
import math
from pathlib import Path

import pytest

from fixtures import real_layout
from tiny_tpsdrive import TINY, build_tiny_run
from tpsdrive.cli import main
from tpsdrive.config import load_config
from tpsdrive.eval.score import ROW_KEYS

SPLIT = "synthetic_val"
VERSION = "v1.0-synthetic"
# what the row holds beside ROW_KEYS (eval/score.py module docstring) and what the command adds
EXTRA_KEYS = {"name", "head", "n_forecast", "pdm_v1", "pdm_v2", "latency_s_per_sample",
              "runtime_s", "checkpoint", "dataroot", "version", "split"}

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return build_tiny_run(load_config(None, TINY), tmp_path_factory.mktemp("tpsdrive_run"))


def _eval(run_dir: Path, dataroot: str, out: Path, *extra: str) -> int:
    return main(["eval", "model", "--checkpoint", str(run_dir / "stage2"), "--dataroot", dataroot, "--split", SPLIT,
                 "--out", str(out), *extra])


def test_eval_model_writes_the_demo_row(run_dir, world, tmp_path, capsys):
    out = tmp_path / "res" / "row.json"
    assert _eval(run_dir, world.dataroot, out, "--max-samples", "3") == 0
    row = json.loads(out.read_text())
    assert set(ROW_KEYS) <= set(row) and set(row) - set(ROW_KEYS) <= EXTRA_KEYS, sorted(row)
    assert row["n_keyframes"] == 3 and row["split"] == SPLIT and row["version"] == VERSION
    for protocol in ("stp3", "uniad"):
        for metric in ("L2", "CR"):
            assert set(row[protocol][metric]) == {"1s", "2s", "3s", "avg"}
            assert all(math.isfinite(v) for v in row[protocol][metric].values())
    for key in ("nds", "map", "pdms", "epdms"):
        assert math.isfinite(row[key]), (key, row[key])
    assert row["skipped"] == {}
    assert not list(out.parent.glob(".*.tmp")) and "wrote" in capsys.readouterr().out


def test_the_plans_come_out_as_the_scorer_reads_them(run_dir, world, tmp_path):
    """--plans-out .json writes the plans in the format `eval pdm --trajectories` reads (validated on load: one
    8 x 3 plan per scored keyframe); another suffix is refused in one line before the weights load."""
    out, plans = tmp_path / "row.json", tmp_path / "plans.json"
    assert _eval(run_dir, world.dataroot, out, "--max-samples", "3", "--plans-out", str(plans)) == 0
    from tpsdrive.eval.pdm.scene import load_trajectories

    assert len(load_trajectories(str(plans))) == 3
    assert _eval(run_dir, world.dataroot, out, "--plans-out", str(tmp_path / "plans.csv")) == 2


def test_on_real_nuscenes_layout_every_metric_is_given(run_dir, tmp_path, capsys):
    """The real-layout fixture (v1.0-mini tables, no world-state sidecar, no light states): L2 / CR, future NDS / mAP
    and PDMS / EPDMS from the PDM scenes built from its 2 Hz annotations (eval/pdm/export.py)."""
    root = real_layout.build_real_layout(str(tmp_path / "real"))
    out = tmp_path / "row.json"
    assert main(["eval", "model", "--checkpoint", str(run_dir / "stage2"), "--dataroot", root, "--version",
                 real_layout.VERSION, "--split", "mini_train", "--out", str(out)]) == 0
    row = json.loads(out.read_text())
    assert row["skipped"] == {} and row["n_keyframes"] == real_layout.N_KEYFRAMES
    assert row["version"] == real_layout.VERSION and row["pdm_v2"]["n_scenes"] == 4  # keyframes with 8 future poses
    for key in ("nds", "map", "pdms", "epdms"):
        assert math.isfinite(row[key]), (key, row[key])
    assert all(math.isfinite(v) for v in row["stp3"]["L2"].values())
    assert "wrote" in capsys.readouterr().out


def test_on_navsim_logs_planning_and_pdm_are_given_and_detection_is_skipped(run_dir, tmp_path, capsys):
    """`eval model --navsim-root`: the tiny run plans on NAVSIM-layout logs (tests/fixtures/navsim_layout.py) with its
    own BEV rendered from the annotations and the nuPlan map (tests/fixtures/nuplan_map_layout.py): L2 / CR over
    the scenes, PDMS / EPDMS on their PDM scenes with the Pacifica, NDS / mAP skipped with the reason."""
    from fixtures import navsim_layout, nuplan_map_layout

    navsim_layout.write_navsim_root(tmp_path / "openscene", n_logs=1, images=False)
    nuplan_map_layout.write_nuplan_maps(tmp_path / "maps")
    filt = tmp_path / "every.yaml"
    filt.write_text("frame_interval: 1\nmax_scenes: 3\n")
    out = tmp_path / "navsim_row.json"
    assert main(["eval", "model", "--checkpoint", str(run_dir / "stage2"), "--navsim-root", str(tmp_path / "openscene"),
                 "--maps-root", str(tmp_path / "maps"), "--scene-filter", str(filt), "--split", "mini",
                 "--out", str(out), "--plans-out", str(tmp_path / "plans.pkl")]) == 0
    row = json.loads(out.read_text())
    import pickle

    import numpy as np

    plans = pickle.loads((tmp_path / "plans.pkl").read_bytes())  # navsim's per-token poses: token -> (8, 3) float32
    assert len(plans) == 3 and all(p.shape == (8, 3) and p.dtype == np.float32 for p in plans.values())
    assert row["n_keyframes"] == 3 and row["version"] == "navsim" and row["pdm_v2"]["n_scenes"] == 3
    assert all(math.isfinite(v) for v in row["stp3"]["L2"].values())
    assert math.isfinite(row["pdms"]) and math.isfinite(row["epdms"])
    assert set(row["skipped"]) == {"nds", "map"} and "NAVSIM" in row["skipped"]["nds"]
    assert row["pdm_v2"]["rules"] == "project"
    v2 = tmp_path / "navsim_v2_row.json"  # navsim v2.2's rules: EPDMS only
    assert main(["eval", "model", "--checkpoint", str(run_dir / "stage2"), "--navsim-root", str(tmp_path / "openscene"),
                 "--maps-root", str(tmp_path / "maps"), "--scene-filter", str(filt), "--split", "mini",
                 "--out", str(v2), "--rules", "navsim-v2", "--pdm-cache", str(tmp_path / "cache")]) == 0
    row = json.loads(v2.read_text())
    assert math.isfinite(row["epdms"]) and row["pdm_v2"]["rules"] == "navsim-v2" and row["pdms"] is None
    assert "navsim-v2" in row["skipped"]["pdms"]
    assert len(list((tmp_path / "cache" / "entries").rglob("*.json"))) == 3  # the metric cache, one entry a scene
    assert main(["eval", "model", "--checkpoint", str(run_dir / "stage2"), "--split", "mini", "--out",
                 str(tmp_path / "x.json")]) == 2
    assert "--navsim-root" in capsys.readouterr().err


def test_without_maps_a_run_that_read_maps_refuses_in_one_line(run_dir, tmp_path, capsys):
    root = real_layout.build_real_layout(str(tmp_path / "real"))
    os.remove(os.path.join(root, "maps", "expansion", f"{real_layout.LOCATION}.json"))
    out = tmp_path / "row.json"
    rc = main(["eval", "model", "--checkpoint", str(run_dir / "stage2"), "--dataroot", root, "--version",
               real_layout.VERSION, "--split", "mini_train", "--out", str(out), "--max-samples", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "map-expansion file not found" in err and not out.exists()  # the run read maps: required


@pytest.mark.parametrize("what", ["checkpoint", "dataroot", "split"])
def test_a_bad_checkpoint_dataroot_or_split_is_one_line_and_writes_nothing(what, run_dir, world, tmp_path, capsys):
    out = tmp_path / "row.json"
    args = {"checkpoint": str(run_dir / "stage2"), "dataroot": world.dataroot, "split": SPLIT}
    bad = args[what] = "no_such_split" if what == "split" else str(tmp_path / f"no_such_{what}")
    assert main(["eval", "model", *[f"--{k}={v}" for k, v in args.items()], "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tpsdrive: error: ") and "\n" not in err and bad in err, err
    assert "expected" in err or "not found" in err, err
    assert not out.exists() and not list(tmp_path.glob("*.tmp")) and not list(tmp_path.glob(".*.tmp"))
