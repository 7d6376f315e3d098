"""One checkpoint format (pretrained.py `PreTrained`): every module round-trips, older formats load, others are refused."""

from __future__ import annotations

import json

import pytest
import torch

from tiny_tpsdrive import TINY, build_tiny_run
from tpsdrive.config import load_config
from tpsdrive.perception.centerpoint import CenterPointHead
from tpsdrive.planner import DiffusionPlanner, PlannerConfig
from tpsdrive.pretrained import PRETRAINED_FORMAT
from tpsdrive.tokenizer.model import AgentCentricTokenizer
from tpsdrive.vlm.model import TPSDriveModel

CFG = load_config(None, TINY)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def _rewrite(path, **changes) -> None:
    meta = json.loads(path.read_text())
    for k, v in changes.items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    path.write_text(json.dumps(meta))


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return build_tiny_run(CFG, tmp_path_factory.mktemp("pretrained"))


def test_every_module_writes_the_one_format(run):
    for meta in (run / "stage0" / "detector" / "config.json", run / "stage1" / "tokenizer" / "config.json",
                 run / "stage2" / "model" / "world_model.json", run / "stage2" / "model" / "backbone" / "backbone.json",
                 run / "stage2" / "model" / "planner" / "config.json"):
        m = json.loads(meta.read_text())
        assert m["format"] == PRETRAINED_FORMAT and isinstance(m["config"], dict) and m["class"], meta


def test_round_trips_and_the_older_formats_still_load(run, tmp_path):
    import shutil

    head = CenterPointHead.from_pretrained(run / "stage0" / "detector")
    tok = AgentCentricTokenizer.from_pretrained(run / "stage1" / "tokenizer")
    model = TPSDriveModel.from_pretrained(run / "stage2" / "model")
    old = tmp_path / "old"
    shutil.copytree(run, old)
    _rewrite(old / "stage0" / "detector" / "config.json", format=None)  # {"class", "config"}: the old head / planner
    _rewrite(old / "stage1" / "tokenizer" / "config.json", format="tpsdrive.tokenizer/1", **{"class": None})
    _rewrite(old / "stage2" / "model" / "world_model.json", format="tpsdrive.world_model/1", **{"class": None})
    _rewrite(old / "stage2" / "model" / "backbone" / "backbone.json", format=1, **{"class": None})
    _rewrite(old / "stage2" / "model" / "planner" / "config.json", format=None)
    assert _same(head, CenterPointHead.from_pretrained(old / "stage0" / "detector"))
    tok_old = AgentCentricTokenizer.from_pretrained(old / "stage1" / "tokenizer")
    assert _same(tok, tok_old) and tok_old.phase == tok.phase == "residual"
    model_old = TPSDriveModel.from_pretrained(old / "stage2" / "model")
    assert model_old.config == model.config and _same(model.planner, model_old.planner)
    assert _same(model.residual_heads, model_old.residual_heads)


def test_another_format_or_class_or_a_missing_file_is_one_line(tmp_path):
    planner = DiffusionPlanner(PlannerConfig(cond_dim=16, d_model=16, n_layers=1, n_heads=2, num_train_timesteps=10,
                                             num_inference_steps=2))
    d = planner.save_pretrained(tmp_path / "planner")
    assert _same(planner, DiffusionPlanner.from_pretrained(d))
    with pytest.raises(ValueError, match="holds a 'DiffusionPlanner', expected a 'CenterPointHead'"):
        CenterPointHead.from_pretrained(d)
    _rewrite(d / "config.json", format="tpsdrive.other/9")
    with pytest.raises(ValueError, match=r"format 'tpsdrive.other/9' is not 'tpsdrive.pretrained/1' or an older"):
        DiffusionPlanner.from_pretrained(d)
    _rewrite(d / "config.json", format=PRETRAINED_FORMAT)
    (d / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="no model.safetensors"):
        DiffusionPlanner.from_pretrained(d)
    with pytest.raises(FileNotFoundError, match="not a saved TPSDriveModel"):
        TPSDriveModel.from_pretrained(tmp_path / "nothing")
