"""Every file a CLI command reads, damaged: exit code 2 and one line naming the file, no traceback, no output.

The matrix: each loader's file (a run's weights / configs / run config, the Stage-0 head and the tokenizer a
command is pointed at, a planning .npz, PDM scene and trajectory files) x each damage (truncated, garbage,
empty, missing, a directory where the file should be), through `tpsdrive.cli.main` in-process, as a user
types it. The unit-level readers are tested in tests/test_fileio.py; this asserts the commands route every
one of them to the one-line error (a loader reached only through a command that wraps it differently --
`eval planning`'s own error path, `eval model` reading the run config before the weights -- would slip).
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from pdm_scenes import cruise, make_scene
from tiny_tpsdrive import TINY, build_tiny_run, sets
from tpsdrive.cli import main
from tpsdrive.config import load_config
from tpsdrive.eval.planning import PlanningInputs
from tpsdrive.eval.pdm.scene import save_scenes, save_trajectories

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # conftest.py: tiny models, one intra-op thread

DAMAGES = ("truncated", "garbage", "empty", "missing", "directory")


def damage(path: Path, how: str) -> None:
    """Damage one file in place."""
    data = path.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: max(1, len(data) // 2)])
    elif how == "garbage":
        path.write_bytes(b"\x00\xffnot this format\x01" * 8)
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "missing":
        path.unlink()
    elif how == "directory":
        path.unlink()
        path.mkdir()
    else:
        raise ValueError(how)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A tiny random run: stage0/detector, stage1/tokenizer, stage2/{model, run_config.json}."""
    return build_tiny_run(load_config(None, TINY), tmp_path_factory.mktemp("bad_files_run"))


@pytest.fixture(scope="module")
def eval_files(tmp_path_factory) -> Path:
    """A valid planning .npz and a valid PDM scene + trajectory file."""
    root = tmp_path_factory.mktemp("bad_files_eval")
    rng = np.random.default_rng(0)
    n, m = 3, 2
    gt = np.cumsum(np.full((n, 6, 2), [2.0, 0.0]), 1)
    boxes = np.concatenate([rng.normal(20.0, 3.0, (n, 6, m, 2)), np.full((n, 6, m, 2), [4.5, 1.9]),
                            np.zeros((n, 6, m, 1))], -1)
    PlanningInputs(gt + 0.5, gt, boxes, np.ones((n, 6, m), bool), np.zeros((n, m), np.int64),
                   np.ones((n, m), bool)).save(root / "plans.npz")
    save_scenes([make_scene()], str(root / "scenes.json"))
    save_trajectories({"s": cruise()}, str(root / "trajectories.json"))
    return root


def _run(argv: list[str], capsys) -> tuple[int, str]:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own usage errors
        code = e.code
    return code, capsys.readouterr().err.strip()


def _assert_one_line(code: int, err: str, named: Path) -> None:
    assert code == 2, err
    # stderr may hold progress bars of the work done before the error (tqdm's "n/N [" lines); nothing else
    lines = [ln for ln in err.replace("\r", "\n").split("\n") if ln.strip() and not re.search(r"\d+/\d+ \[", ln)]
    assert len(lines) == 1 and lines[0].startswith("tpsdrive: error: ") and "Traceback" not in err, err
    err = lines[0]
    # the file's name and where it lies (its path, or the directory it should be in: a missing file is named by
    # its directory and its name); several files share a name (config.json, model.safetensors)
    assert named.name in err and any(str(d) in err for d in list(named.parents)[:3]), f"the error does not name {named}: {err}"


# (file under the run directory, the command that reads it: {run} is the copy's path, {world} the session world)
RUN_FILES = {
    "world-model config": ("stage2/model/world_model.json", "eval-model"),
    "residual heads": ("stage2/model/residual_heads.safetensors", "eval-model"),
    "planner weights": ("stage2/model/planner/model.safetensors", "eval-model"),
    "planner config": ("stage2/model/planner/config.json", "eval-model"),
    "backbone meta": ("stage2/model/backbone/backbone.json", "eval-model"),
    "backbone weights": ("stage2/model/backbone/base/model.safetensors", "eval-model"),
    "backbone config": ("stage2/model/backbone/base/config.json", "eval-model"),
    "LoRA adapter weights": ("stage2/model/backbone/adapter/adapter_model.safetensors", "eval-model"),
    "LoRA adapter config": ("stage2/model/backbone/adapter/adapter_config.json", "eval-model"),
    "text tokenizer": ("stage2/model/backbone/processor/tokenizer.json", "eval-model"),
    "run config": ("stage2/run_config.json", "eval-model"),
    "tokenizer weights (eval model)": ("stage1/tokenizer/model.safetensors", "eval-model"),
    "tokenizer config (eval model)": ("stage1/tokenizer/config.json", "eval-model"),
    "head weights (train head)": ("stage0/detector/model.safetensors", "train-head"),
    "head config (train head)": ("stage0/detector/config.json", "train-head"),
    "tokenizer weights (train head)": ("stage1/tokenizer/model.safetensors", "train-head"),
    "head weights (train tokenizer)": ("stage0/detector/model.safetensors", "train-tokenizer"),
    "primary tokenizer (train tokenizer residual)": ("stage1/tokenizer/model.safetensors", "train-residual"),
}


def _command(kind: str, run: Path, world, out: Path) -> list[str]:
    if kind == "eval-model":
        # (--tokenizer: the run config records the original run's absolute path, which exists)
        return ["eval", "model", "--checkpoint", str(run / "stage2"), "--tokenizer", str(run / "stage1"),
                "--dataroot", world.dataroot,
                "--split", "synthetic_val", "--max-samples", "2", "--out", str(out / "row.json")]
    if kind == "train-head":
        return ["train", "head", "--detector", str(run / "stage0"), "--tokenizer", str(run / "stage1"),
                "--dataroot", world.dataroot, "--out", str(out / "head"), *sets(TINY + ["head_finetune.steps=1"])]
    if kind == "train-tokenizer":
        return ["train", "tokenizer", "--phase", "primary", "--detector", str(run / "stage0"),
                "--dataroot", world.dataroot, "--out", str(out / "tok"), *sets(TINY + ["stage1_primary.steps=1"])]
    if kind == "train-residual":
        return ["train", "tokenizer", "--phase", "residual", "--primary", str(run / "stage1"),
                "--dataroot", world.dataroot, "--out", str(out / "tok"), *sets(TINY + ["stage1_residual.steps=1"])]
    raise ValueError(kind)


@pytest.mark.parametrize("how", DAMAGES)
@pytest.mark.parametrize("what", sorted(RUN_FILES))
def test_a_damaged_run_file_is_one_line_naming_it(what, how, run_dir, world, tmp_path, capsys):
    rel, kind = RUN_FILES[what]
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    damage(run / rel, how)
    out = tmp_path / "out"
    out.mkdir()
    code, err = _run(_command(kind, run, world, out), capsys)
    _assert_one_line(code, err, run / rel)
    if kind.startswith("train"):  # the upstream part is read before the BEV frames are built (no work before it)
        assert "BEV frames" not in err, err
    left = [p for p in out.rglob("*") if p.is_file()]
    assert not left, f"output written beside the error: {left}"


@pytest.mark.parametrize("how", DAMAGES)
@pytest.mark.parametrize("what", ["npz", "scenes", "trajectories"])
def test_a_damaged_eval_input_is_one_line_naming_it(what, how, eval_files, tmp_path, capsys):
    files = tmp_path / "in"
    shutil.copytree(eval_files, files)
    out = tmp_path / "result.json"
    target = {"npz": files / "plans.npz", "scenes": files / "scenes.json", "trajectories": files / "trajectories.json"}[what]
    damage(target, how)
    if what == "npz":
        argv = ["eval", "planning", str(target), "--out", str(out)]
    else:
        argv = ["eval", "pdm", "--scenes", str(files / "scenes.json"), "--trajectories", str(files / "trajectories.json"),
                "--out", str(out), "--no-cache"]
    code, err = _run(argv, capsys)
    _assert_one_line(code, err, target)
    assert not out.exists()


def test_the_undamaged_files_pass(eval_files, tmp_path, capsys):
    """The matrix's baseline: the same commands on the intact files succeed (else every case above is vacuous)."""
    assert main(["eval", "planning", str(eval_files / "plans.npz"), "--out", str(tmp_path / "p.json")]) == 0
    assert main(["eval", "pdm", "--scenes", str(eval_files / "scenes.json"), "--trajectories",
                 str(eval_files / "trajectories.json"), "--out", str(tmp_path / "d.json"), "--no-cache"]) == 0
    assert (tmp_path / "p.json").is_file() and (tmp_path / "d.json").is_file()


def test_the_undamaged_run_passes_eval_model(run_dir, world, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    assert main(_command("eval-model", run_dir, world, out)) == 0, capsys.readouterr().err
    assert (out / "row.json").is_file()


@pytest.mark.parametrize("kind", ["train-head", "train-tokenizer", "train-residual"])
def test_the_undamaged_run_passes_the_train_commands(kind, run_dir, world, tmp_path, capsys):
    """The train commands of the matrix run on the intact files (one step each), so their cases are not vacuous."""
    out = tmp_path / "out"
    out.mkdir()
    assert main(_command(kind, run_dir, world, out)) == 0, capsys.readouterr().err
