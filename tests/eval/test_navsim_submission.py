"""navsim's submission pickle (eval/navsim_submission.py): navsim's layout, its Trajectory and nuPlan's
TrajectorySampling by module path and name, loadable where those classes exist (stand-ins here)."""

from __future__ import annotations

import pickle
import pickletools

import numpy as np
import pytest

from tpsdrive.cli import main
from tpsdrive.errors import ConfigError
from tpsdrive.eval.navsim_submission import SAMPLING, TRAJECTORY, SubmissionMeta, navsim_classes, write_submission

META = SubmissionMeta("tps", "A. Author, B. Author", "a@b.c", "Lab", "Nowhere")


def _plans():
    t = np.arange(1, 9) * 0.5
    return {"tok1": np.column_stack([5 * t, 0 * t, 0 * t]), "tok2": np.column_stack([3 * t, 0.1 * t, 0.05 * t])}


def _globals(blob: bytes) -> set[str]:
    """The module.name pairs a pickle imports (GLOBAL / STACK_GLOBAL after their two string pushes)."""
    found, strings = set(), []
    for op, arg, _ in pickletools.genops(blob):
        if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
            strings.append(arg)
        elif op.name == "STACK_GLOBAL":
            found.add(f"{strings[-2]}.{strings[-1]}")
        elif op.name == "GLOBAL":
            found.add(arg.replace(" ", "."))
    return found


@pytest.mark.parametrize("version, keys", [("v2", {"first_stage_predictions", "second_stage_predictions"}),
                                           ("v1", {"predictions"})])
def test_the_pickle_has_navsims_layout_and_classes(tmp_path, version, keys):
    path = write_submission(_plans(), tmp_path / "submission.pkl", META, version)
    blob = path.read_bytes()
    assert {".".join(TRAJECTORY), ".".join(SAMPLING)} <= _globals(blob)
    with navsim_classes() as (trajectory, sampling):  # what a navsim install provides under these names
        doc = pickle.loads(blob)
        preds = doc["first_stage_predictions" if version == "v2" else "predictions"][0]
        assert type(preds["tok1"]) is trajectory and type(preds["tok1"].trajectory_sampling) is sampling
    assert set(doc) == {"team_name", "authors", "email", "institution", "country / region"} | keys
    assert doc["country / region"] == "Nowhere" and doc["authors"] == "A. Author, B. Author"
    tr = preds["tok2"]
    assert tr.poses.dtype == np.float32 and tr.poses.shape == (8, 3)
    np.testing.assert_allclose(tr.poses, _plans()["tok2"], rtol=1e-6)
    s = tr.trajectory_sampling
    assert (s.num_poses, s.time_horizon, s.interval_length) == (8, 4.0, 0.5)
    if version == "v2":
        assert doc["second_stage_predictions"] == [{}]
    import sys

    assert TRAJECTORY[0] not in sys.modules and "nuplan" not in sys.modules  # the stand-ins are gone again


def test_bad_plans_are_one_line_and_nothing_is_written(tmp_path):
    bad = dict(_plans(), tok3=np.full((8, 3), np.nan))
    with pytest.raises(ConfigError, match="'tok3' has shape \\(8, 3\\) or non-finite"):
        write_submission(bad, tmp_path / "s.pkl", META)
    assert not (tmp_path / "s.pkl").exists()
    with pytest.raises(ConfigError, match="--email is empty"):
        SubmissionMeta("t", "a", " ", "i", "c")


def test_cli_from_eval_models_plans(tmp_path, capsys):
    plans = tmp_path / "plans.pkl"
    plans.write_bytes(pickle.dumps({k: v.astype(np.float32) for k, v in _plans().items()}))
    out = tmp_path / "submission.pkl"
    args = ["eval", "navsim-submission", "--plans", str(plans), "--out", str(out), "--team-name", "tps", "--authors",
            "A", "--email", "a@b.c", "--institution", "Lab", "--country", "X"]
    assert main(args) == 0 and out.is_file() and "2 plans" in capsys.readouterr().out
    assert main(args[:3] + [str(tmp_path / "missing.pkl")] + args[4:]) == 2
    assert "no such file" in capsys.readouterr().err
