"""Training on NAVSIM logs (`data.format: navsim`): the config's reader is a NavsimReader with the split's scene
filter, SFT samples get their future world tokens from frames that are no scene of the reader, and `train all`
runs every stage on the NAVSIM-layout fixture (tests/fixtures/navsim_layout.py, nuplan_map_layout.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from fixtures import navsim_layout
from tiny_tpsdrive import TINY_PRESET, tiny_config

from tpsdrive.cli import main
from tpsdrive.data.datasets import make_reader
from tpsdrive.data.navsim import NavsimReader

SPLIT = "mini"


@pytest.fixture(scope="module")
def navsim_root(tmp_path_factory):
    root = navsim_layout.write_navsim_with_maps(tmp_path_factory.mktemp("navsim_train"), path="lane")
    (root / "sparse.yaml").write_text("frame_interval: 3\n")
    return root


def _overrides(root, train_filter="every.yaml") -> list[str]:
    return ["data.format=navsim", f"data.maps_root={root / 'maps'}", f"data.train_split={SPLIT}",
            f"data.val_split={SPLIT}", f"data.train_scene_filter={root / train_filter}",
            f"data.val_scene_filter={root / 'every.yaml'}"]


def test_the_config_reads_navsim_logs_with_the_splits_filter(navsim_root):
    cfg = tiny_config(_overrides(navsim_root, "sparse.yaml"))
    reader = make_reader(cfg, str(navsim_root / "data"), SPLIT)
    assert isinstance(reader, NavsimReader) and reader.scene_filter.frame_interval == 3
    assert reader._maps is not None and reader.bev_source is not None
    sample, targets = reader[0]
    assert sample.bev.shape[0] == len(cfg.bev.channel_names)
    assert targets.scene_labels["lighting"] == "night"  # the fixture's logs start at 22:00 local time
    assert targets.scene_labels["weather"] == "clear"
    again = make_reader(cfg, str(navsim_root / "data"), SPLIT)
    assert again.fingerprint == reader.fingerprint and reader.dataset_id["keyframes"] == len(reader)
    every = make_reader(tiny_config(_overrides(navsim_root)), str(navsim_root / "data"), SPLIT)
    assert every.fingerprint != reader.fingerprint
    with pytest.raises(ValueError, match="data.format='nuscenez'"):
        tiny_config(["data.format=nuscenez"])


def test_future_world_tokens_of_sparse_scenes_come_from_the_window(navsim_root):
    """With every 3rd frame a scene, the frame 0.5 s later is no scene: its BEV is rendered from the window."""
    from tpsdrive.data.scene.rules import RuleLabeler
    from tpsdrive.data.sft_dataset import encode_split
    from tpsdrive.tokenizer.model import AgentCentricTokenizer

    cfg = tiny_config(_overrides(navsim_root, "sparse.yaml"))
    reader = make_reader(cfg, str(navsim_root / "data"), SPLIT)
    with pytest.raises(KeyError):
        reader.index_of(reader[0][1].future_token)
    torch.manual_seed(0)
    tok = AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").eval()  # TPSDriveConfig sets in_channels
    samples = encode_split(reader, tok, RuleLabeler(), None, batch_size=4, progress=False)
    assert len(samples.tokens) == len(reader)
    with torch.no_grad():
        want = tok.encode(torch.from_numpy(reader.future_bev(1))[None], levels=tok.default_levels)[0].numpy()
        now = tok.encode(torch.from_numpy(reader[1][0].bev)[None], levels=tok.default_levels)[0].numpy()
    np.testing.assert_array_equal(samples.future_codes[1], want)
    np.testing.assert_array_equal(samples.current_codes[1], now[0])


@pytest.mark.slow
def test_train_all_and_eval_model_on_navsim_logs(navsim_root, tmp_path, capsys):
    out = tmp_path / "run"
    sets = [a for kv in _overrides(navsim_root) for a in ("--set", kv)]
    assert main(["train", "all", "--config", str(TINY_PRESET), "--dataroot", str(navsim_root / "data"), "--out",
                 str(out), *sets]) == 0
    run_config = json.loads((out / "stage2" / "run_config.json").read_text())
    assert run_config["data"]["format"] == "navsim"
    row_path = tmp_path / "row.json"
    assert main(["eval", "model", "--checkpoint", str(out / "stage2"), "--navsim-root", str(navsim_root / "data"),
                 "--maps-root", str(navsim_root / "maps"), "--split", SPLIT, "--scene-filter",
                 str(navsim_root / "every.yaml"), "--out", str(row_path), "--rules", "navsim-v2"]) == 0
    row = json.loads(row_path.read_text())
    assert row["n_keyframes"] == 10 and np.isfinite(row["epdms"]) and np.isfinite(row["stp3"]["L2"]["avg"])
