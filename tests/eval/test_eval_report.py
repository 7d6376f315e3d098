"""Paper-format table renderers: exact Markdown, LaTeX booktabs, values read from the result JSON."""

from __future__ import annotations

import pytest

from tpsdrive.eval.report import detection_table, latex_escape, planning_table


def result(protocol, l2, cr):
    keys = ("1s", "2s", "3s", "avg")
    return {"protocol": protocol, "n": 3, "L2": dict(zip(keys, l2)), "CR": dict(zip(keys, cr))}


# Avg values deliberately NOT the mean of 1s/2s/3s: the table must copy them from the JSON.
STP3 = result("stp3", (0.1234, 0.5, 1.25, 9.0), (0.0, 33.3333, 50.0, 7.5))
UNIAD = result("uniad", (0.2, 0.75, 1.5, 0.8166), (0.0, 0.0, 100.0, 33.33333))
DET = {"nds": 0.5, "map": 0.4123, "trans_err": 0.6, "scale_err": 0.27, "orient_err": 0.5,
       "vel_err": 0.9, "attr_err": 0.2, "class_ap": {"car": 0.7}}


def test_planning_markdown_exact():
    got = planning_table([{"name": "CV", "stp3": STP3, "uniad": UNIAD}, {"name": "MLP", "stp3": STP3, "uniad": None}])
    header = ("| Method | ST-P3 L2 1s | ST-P3 L2 2s | ST-P3 L2 3s | ST-P3 L2 Avg | ST-P3 CR 1s | ST-P3 CR 2s "
              "| ST-P3 CR 3s | ST-P3 CR Avg | UniAD L2 1s | UniAD L2 2s | UniAD L2 3s | UniAD L2 Avg "
              "| UniAD CR 1s | UniAD CR 2s | UniAD CR 3s | UniAD CR Avg |")
    expected = "\n".join([
        header,
        "|:---" + "|---:" * 16 + "|",
        ("| CV | 0.12 | 0.50 | 1.25 | 9.00 | 0.00 | 33.33 | 50.00 | 7.50 "
         "| 0.20 | 0.75 | 1.50 | 0.82 | 0.00 | 0.00 | 100.00 | 33.33 |"),
        "| MLP | 0.12 | 0.50 | 1.25 | 9.00 | 0.00 | 33.33 | 50.00 | 7.50 " + "| - " * 8 + "|",
    ]) + "\n"
    assert got == expected


def test_planning_avg_comes_from_json():
    got = planning_table([{"name": "x", "stp3": STP3, "uniad": UNIAD}])
    row = got.strip().splitlines()[-1].strip("| ").split(" | ")
    assert row[4] == "9.00"  # ST-P3 L2 Avg as in the JSON (the 1s/2s/3s mean would be 0.62)
    assert row[8] == "7.50"
    assert row[12] == "0.82"
    assert row[16] == "33.33"


def test_planning_latex_booktabs_and_escapes():
    got = planning_table([{"name": "cv_yaw_rate", "stp3": STP3, "uniad": UNIAD}], fmt="latex")
    for rule in (r"\toprule", r"\midrule", r"\bottomrule"):
        assert got.count(rule) == 1
    assert got.index(r"\toprule") < got.index(r"\midrule") < got.index(r"\bottomrule")
    assert r"cv\_yaw\_rate & 0.12 & 0.50 & 1.25 & 9.00" in got
    assert "cv_yaw" not in got
    assert r"\multicolumn{8}{c}{ST-P3}" in got and r"\multicolumn{8}{c}{UniAD}" in got
    assert r"CR (\%)" in got
    assert got.startswith(r"\begin{tabular}{l" + "r" * 16 + "}")
    assert got.rstrip().endswith(r"\end{tabular}")


def test_planning_rejects_swapped_protocols_and_bad_fmt():
    with pytest.raises(ValueError):
        planning_table([{"name": "x", "stp3": UNIAD, "uniad": STP3}])
    with pytest.raises(ValueError):
        planning_table([], fmt="html")


def test_detection_markdown_exact():
    got = detection_table([{"name": "CenterPoint", "metrics": DET}, {"name": "none", "metrics": None}])
    assert got == (
        "| Method | NDS | mAP | mATE | mASE | mAOE | mAVE | mAAE |\n"
        "|:---|---:|---:|---:|---:|---:|---:|---:|\n"
        "| CenterPoint | 0.500 | 0.412 | 0.600 | 0.270 | 0.500 | 0.900 | 0.200 |\n"
        "| none | - | - | - | - | - | - | - |\n"
    )


def test_detection_latex_and_paper_keys():
    paper_keys = {"NDS": 0.5, "mAP": 0.4123, "mATE": 0.6, "mASE": 0.27, "mAOE": 0.5, "mAVE": 0.9, "mAAE": 0.2}
    got = detection_table([{"name": "bev_det", "metrics": paper_keys}], fmt="latex")
    expected = (
        "\\begin{tabular}{lrrrrrrr}\n\\toprule\n"
        "Method & NDS & mAP & mATE & mASE & mAOE & mAVE & mAAE \\\\\n\\midrule\n"
        "bev\\_det & 0.500 & 0.412 & 0.600 & 0.270 & 0.500 & 0.900 & 0.200 \\\\\n"
        "\\bottomrule\n\\end{tabular}\n"
    )
    assert got == expected
    with pytest.raises(KeyError):
        detection_table([{"name": "x", "metrics": {"nds": 0.1}}])


def test_latex_escape():
    assert latex_escape("a_b & 50% #1") == r"a\_b \& 50\% \#1"
