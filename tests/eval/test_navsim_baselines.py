"""The baselines on NAVSIM logs (`eval baselines` with `data.format: navsim`): on the fixture's left turn through
the junction (tests/fixtures/navsim_layout.py path="turn", nuplan_map_layout.py), they score in the expected order.

Per scene the ego drives lane 1 at 3.5 m/s and turns left at its end (radius 20 m, on the route, light green):
constant velocity leaves the turn, constant velocity + yaw rate follows it once the turn has begun, the ego-status
MLP (fitted on the same 10 scenes: in-sample, so it nearly reproduces the human) and the human follow it.
"""

from __future__ import annotations

import pytest
from fixtures import navsim_layout
from tiny_tpsdrive import tiny_config

from tpsdrive.data.datasets import make_reader
from tpsdrive.eval.baseline_tables import run_baselines

ORDER = ["Constant velocity", "Constant velocity + yaw rate", "Ego status MLP", "Human (expert)"]


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    root = navsim_layout.write_navsim_with_maps(tmp_path_factory.mktemp("navsim_baselines"), path="turn")
    cfg = tiny_config(["data.format=navsim", f"data.maps_root={root / 'maps'}", "data.train_split=mini",
                       "data.val_split=mini", f"data.train_scene_filter={root / 'every.yaml'}",
                       f"data.val_scene_filter={root / 'every.yaml'}"])
    res = run_baselines(lambda r, split: make_reader(cfg, r, split), str(root / "data"), root / "out", "mini", "mini")
    return {row["name"]: row for row in res["rows"]}, res


def test_every_baseline_is_scored_on_every_scene(results):
    rows, res = results
    assert list(rows) == ORDER and res["n_val_keyframes"] == res["n_pdm_scenes"] == 10 and not res["skipped"]


def test_l2_orders_cv_cv_yaw_mlp_human(results):
    rows, _ = results
    l2 = [rows[n]["stp3"]["L2"]["avg"] for n in ORDER]
    assert l2[0] > 0.3 > l2[1] > 0.02 > l2[2] >= l2[3] == 0.0, l2


@pytest.mark.parametrize("version, score", [("v1", "pdms"), ("v2", "epdms")])
def test_pdm_scores_order_cv_cv_yaw_mlp_human(results, version, score):
    rows, _ = results
    values = [rows[n][version][score] for n in ORDER]
    assert values[0] < values[1] < values[2] <= values[3], values
    human = rows["Human (expert)"][version]["subscores"]
    assert all(human[k] == 1.0 for k in (("nc", "dac") if version == "v1" else ("nc", "dac", "ddc", "tlc")))
