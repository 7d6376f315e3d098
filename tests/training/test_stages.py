"""Stage 0 and Stage 1 end to end on a tiny world: 2-step CLI runs, loadable outputs, exact resume."""

import json

import pytest
import torch

from tiny_tpsdrive import TINY as TINY_PRESET, TINY_WORLD, sets

from tpsdrive.cli import main
from tpsdrive.config import load_config

WORLD = sets(TINY_WORLD)
# configs/tiny.yaml (a 32 x 32 BEV, tiny networks) with an 8 x 8 token grid, trained on the whole tiny world.
TINY = sets(TINY_PRESET + ["tokenizer.downsample=4", "data.train_split=synthetic_all"])
STEPS = ["--set", "stage0.steps=2", "--set", "stage1_primary.steps=2", "--set", "stage1_residual.steps=2",
         "--set", "stage0.batch_size=2", "--set", "stage1_primary.batch_size=2", "--set", "stage1_residual.batch_size=2"]


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = str(tmp_path_factory.mktemp("stage_world"))
    assert main(["generate", "--out", r, "--scenes", "1", "--seed", "2", "--workers", "1", *WORLD]) == 0
    return r


@pytest.fixture(scope="module")
def frames(root):
    from tpsdrive.cli import _frames

    cfg = load_config(None, [s for s in TINY if s != "--set"])
    return cfg, _frames(cfg, root, "synthetic_all")


def test_cli_stage0_then_stage1_primary_then_residual(root, tmp_path):
    from tpsdrive.tokenizer.model import AgentCentricTokenizer
    from tpsdrive.training.stage0_detector import load_detector

    s0, s1p, s1r = tmp_path / "s0", tmp_path / "s1p", tmp_path / "s1r"
    common = ["--dataroot", root, *TINY, *STEPS]
    assert main(["train", "detector", "--out", str(s0), *common]) == 0
    head = load_detector(s0 / "detector")
    logs = [json.loads(line) for line in (s0 / "metrics.jsonl").read_text().splitlines()]
    assert len(logs) == 2 and all(torch.isfinite(torch.tensor(r["loss"])) for r in logs)
    assert main(["train", "tokenizer", "--phase", "primary", "--detector", str(s0), "--out", str(s1p), *common]) == 0
    assert main(["train", "tokenizer", "--phase", "residual", "--primary", str(s1p), "--out", str(s1r), *common]) == 0
    primary = AgentCentricTokenizer.from_pretrained(str(s1p / "tokenizer"))
    residual = AgentCentricTokenizer.from_pretrained(str(s1r / "tokenizer"))
    # phase residual trained V2..VL only: the primary codebook and the decoder are those of phase primary
    assert torch.equal(primary.codebooks[0], residual.codebooks[0])
    assert not torch.equal(primary.codebooks[1], residual.codebooks[1])
    p_logs = [json.loads(line) for line in (s1p / "metrics.jsonl").read_text().splitlines()]
    assert "hm" in p_logs[0] and "box" in p_logs[0], "phase primary is task-guided by the frozen head"
    bev = torch.zeros(1, 22, 32, 32)
    assert head.predict(bev)[0][0] is not None
    assert residual.decode(residual.encode(bev)).shape == (1, 22, 32, 32)
    # the head that scores forecasts: a fine-tuned copy; the frozen Stage-0 head on disk is untouched
    frozen_before = {k: v.clone() for k, v in load_detector(s0 / "detector").state_dict().items()}
    assert main(["train", "head", "--detector", str(s0), "--tokenizer", str(s1r), "--out", str(tmp_path / "head"),
                 *common, "--set", "head_finetune.steps=2", "--set", "head_finetune.batch_size=2"]) == 0
    tuned = load_detector(tmp_path / "head" / "detector").state_dict()
    frozen_after = load_detector(s0 / "detector").state_dict()
    assert all(torch.equal(frozen_before[k], frozen_after[k]) for k in frozen_before)
    assert any(not torch.equal(frozen_before[k], tuned[k]) for k in tuned if tuned[k].is_floating_point())
    assert len((tmp_path / "head" / "metrics.jsonl").read_text().splitlines()) == 2


def test_resume_reproduces_the_losses(frames, tmp_path):
    from tpsdrive.config import TPSDriveConfig
    from tpsdrive.training.stage0_detector import train_detector
    from tpsdrive.training.stage1_tokenizer import train_tokenizer
    import dataclasses

    cfg, data = frames
    steps = dataclasses.replace(cfg.stage0, steps=4, batch_size=2)
    cfg = dataclasses.replace(cfg, stage0=steps, stage1_primary=steps)
    assert isinstance(cfg, TPSDriveConfig)

    def run(stage, out, stop_at=None):
        torch.manual_seed(0)  # model initialisation
        if stage == "detector":
            train_detector(cfg, data, out, progress=False, stop_at=stop_at)
        else:
            train_tokenizer(cfg, data, out, "primary", detector_dir=tmp_path / "det_full", progress=False,
                            stop_at=stop_at)
        return [json.loads(line)["loss"] for line in (out / "metrics.jsonl").read_text().splitlines()] \
            if (out / "metrics.jsonl").exists() else None

    for stage in ("detector", "tokenizer"):
        full = run(stage, tmp_path / f"{stage[:3]}_full")
        run(stage, tmp_path / f"{stage[:3]}_resumed", stop_at=2)
        resumed = run(stage, tmp_path / f"{stage[:3]}_resumed")
        assert resumed == full and len(full) == 4, stage


def test_resuming_on_other_data_is_refused_naming_both_datasets(root, tmp_path, capsys):
    """A run records what its data is (the reader's fingerprint), not only the config: resuming Stage 0 on another
    world is one line naming both dataroots; the same world moved elsewhere resumes."""
    import shutil
    from pathlib import Path

    same, other = tmp_path / "same_world_moved", tmp_path / "other_world"
    shutil.copytree(root, same)
    shutil.copytree(root, other)
    poses = next(Path(other).glob("*/ego_pose.json"))
    records = json.loads(poses.read_text())
    for r in records:
        r["translation"][0] += 1.0  # the ego 1 m off everywhere: another world with the same token names
    poses.write_text(json.dumps(records))
    s0 = tmp_path / "s0"
    common = [*TINY, *STEPS, "--out", str(s0)]
    assert main(["train", "detector", "--dataroot", root, *common]) == 0
    capsys.readouterr()
    before = (s0 / "detector" / "model.safetensors").read_bytes()
    assert main(["train", "detector", "--dataroot", str(other), *common]) == 2
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]  # (above it: the BEV frames' progress bar)
    assert "Traceback" not in err and "trained with other data" in line and "dataset.sha256" in line
    assert str(Path(root).resolve()) in line and str(other.resolve()) in line
    assert (s0 / "detector" / "model.safetensors").read_bytes() == before  # nothing trained on the other world
    assert main(["train", "detector", "--dataroot", str(same), *common]) == 0  # the same data, moved: accepted
    assert (s0 / "detector" / "model.safetensors").read_bytes() == before


@pytest.mark.parametrize("damaged", ["detector/model.safetensors", "detector/config.json",
                                     "checkpoint-last/trainer_state.json", "checkpoint-last/model.safetensors"])
def test_a_truncated_file_of_a_run_is_one_line_naming_it(root, tmp_path, capsys, damaged):
    """A consumer of a damaged export (train tokenizer --detector) and a resume from a damaged checkpoint exit 2 with
    one line naming the file, no traceback."""
    s0 = tmp_path / "s0"
    common = ["--dataroot", root, *TINY, *STEPS]
    assert main(["train", "detector", "--out", str(s0), *common, "--set", "stage0.save_every=1"]) == 0
    path = s0 / damaged
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    capsys.readouterr()
    if damaged.startswith("detector/"):
        argv = ["train", "tokenizer", "--phase", "primary", "--detector", str(s0), "--out", str(tmp_path / "s1"), *common]
    else:
        argv = ["train", "detector", "--out", str(s0), *common]
    assert main(argv) == 2
    err = capsys.readouterr().err
    line = err.strip().splitlines()[-1]
    assert "Traceback" not in err and line.startswith("tpsdrive: error: ") and str(path) in line


def test_ctrl_c_exits_130_with_one_line(monkeypatch, capsys):
    import tpsdrive.cli as cli

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_cmd_train", interrupted)  # the handler `train ...` dispatches to (parser built in main)
    assert main(["train", "detector", "--out", "x"]) == 130
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "interrupted" in err and "Traceback" not in err


def test_an_export_is_complete_or_absent_and_a_lost_one_is_rewritten(frames, tmp_path, capsys, root):
    """A stopped run (stop_at: what a kill leaves) has a checkpoint but no detector/ export; its consumer says the run
    is unfinished in one line; finishing writes it; a finished run called again rewrites a lost export."""
    import shutil

    from tpsdrive.training.stage0_detector import train_detector

    cfg, data = frames
    cfg = load_config(None, [s for s in TINY + STEPS if s != "--set"] + ["stage0.save_every=1"])
    s0 = tmp_path / "s0"
    train_detector(cfg, data, s0, progress=False, stop_at=1)
    assert (s0 / "checkpoint-last").is_dir() and not (s0 / "detector").exists()
    argv = ["train", "tokenizer", "--phase", "primary", "--detector", str(s0), "--out", str(tmp_path / "s1"),
            "--dataroot", root, *TINY, *STEPS]
    assert main(argv) == 2
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert "unfinished" in line and "step 1" in line
    train_detector(cfg, data, s0, progress=False)  # resumed to the end: the export now exists
    exported = (s0 / "detector" / "model.safetensors").read_bytes()
    shutil.rmtree(s0 / "detector")
    train_detector(cfg, data, s0, progress=False)  # finished already: only the export is written again
    assert (s0 / "detector" / "model.safetensors").read_bytes() == exported
