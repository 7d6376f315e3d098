"""The CLI, run in-process: generate, viz sample, and its one-line errors."""

import json
import os

import pytest
from PIL import Image
from tiny_tpsdrive import TINY_WORLD, sets

from tpsdrive.cli import main

TINY = sets(TINY_WORLD)  # configs/tiny.yaml's world: 5 s scenes, 64 x 36 cameras


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("tiny"))
    assert main(["generate", "--out", root, "--scenes", "2", "--seed", "3", "--workers", "1", *TINY]) == 0
    return root


def test_generate_writes_a_loadable_dataset(tiny_root):
    from nuscenes.nuscenes import NuScenes

    nusc = NuScenes(version="v1.0-synthetic", dataroot=tiny_root, verbose=False)
    assert len(nusc.scene) == 2 and len(nusc.sample) == 20  # 5 s at 2 Hz per scene
    splits = json.load(open(os.path.join(tiny_root, "v1.0-synthetic", "splits.json")))
    assert set(splits) == {"synthetic_train", "synthetic_val", "synthetic_all"}
    sd = nusc.get("sample_data", nusc.sample[0]["data"]["CAM_FRONT"])
    assert Image.open(os.path.join(tiny_root, sd["filename"])).size == (64, 36)


def test_viz_sample_writes_a_png(tiny_root, tmp_path):
    out = tmp_path / "s.png"
    assert main(["viz", "sample", "--dataroot", tiny_root, "--index", "3", "--out", str(out)]) == 0
    img = Image.open(out)
    assert img.size[0] > 800 and img.size[1] > 300


def test_errors_are_one_line(tiny_root, tmp_path, capsys):
    assert main(["viz", "sample", "--dataroot", tiny_root, "--index", "999", "--out", str(tmp_path / "x.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "--index 999 out of range" in err and "\n" not in err
    assert main(["generate", "--out", str(tmp_path / "g"), "--set", "world.scenario.duration=5"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown config key world.scenario.duration" in err and "\n" not in err
    assert main(["viz", "sample", "--dataroot", str(tmp_path / "missing"), "--out", str(tmp_path / "y.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert str(tmp_path / "missing") in err and "\n" not in err


@pytest.mark.parametrize("argv, fragment", [
    (["generate", "--out", "G", "--scenes", "0"], "--scenes: 0 must be >= 1"),
    (["generate", "--out", "G", "--workers", "0"], "--workers: 0 must be >= 1"),
    (["generate", "--out", "G", "--workers", "two"], "--workers: 'two' is not an integer"),
    (["eval", "pdm", "--scenes", "S", "--trajectories", "T", "--out", "O", "--workers", "-1"], "-1 must be >= 1"),
    (["train", "detector", "--out", "O", "--set", "stage0.log_every=0"], "log_every=0 must be >= 1"),
    (["train", "detector", "--out", "O", "--set", "stage0.save_every=-1"], "save_every=-1 must be >= 0"),
    (["train", "detector", "--out", "O", "--set", "stage0.lr=nan"], "stage0.lr: expected a finite number"),
    (["train", "detector", "--out", "O", "--set", "stage0.weight_decay=-1"], "weight_decay=-1"),
])
def test_bad_arguments_and_numbers_are_one_line_before_any_work(tmp_path, capsys, monkeypatch, argv, fragment):
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own usage errors exit
        code = e.code
    assert code == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "\n" not in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())  # nothing written (no world generated, no run directory made)


def test_a_bad_out_is_one_line_before_the_data_is_read(tmp_path, capsys):
    (tmp_path / "file").write_text("x")
    for out, fragment in ((tmp_path / "file", "exists and is not a directory"),
                          (tmp_path / "file" / "sub", "cannot create it")):
        # the dataroot does not exist either: the --out check comes first
        assert main(["train", "detector", "--dataroot", str(tmp_path / "no_data"), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert fragment in err and str(out) in err and "\n" not in err


def test_generate_refuses_to_overwrite_and_overwrite_replaces(tiny_root, tmp_path, capsys):
    assert main(["generate", "--out", tiny_root, "--scenes", "1", *TINY]) == 2
    err = capsys.readouterr().err.strip()
    assert "already exists; pass --overwrite" in err and "\n" not in err
    # real CAN data in the target is never overwritten
    real = tmp_path / "real"
    (real / "can_bus").mkdir(parents=True)
    (real / "can_bus" / "scene-0001_pose.json").write_text("[]")
    assert main(["generate", "--out", str(real), "--scenes", "1", "--overwrite", *TINY]) == 2
    assert "is not from a synthetic dataset" in capsys.readouterr().err
    assert (real / "can_bus" / "scene-0001_pose.json").read_text() == "[]"


def test_overwrite_removes_the_old_dataset_files(tmp_path):
    root = str(tmp_path / "w")
    assert main(["generate", "--out", root, "--scenes", "2", "--workers", "1", *TINY]) == 0
    assert main(["generate", "--out", root, "--scenes", "1", "--workers", "1", "--overwrite", *TINY]) == 0
    assert not any("scene-0002" in f for f in os.listdir(os.path.join(root, "samples", "CAM_FRONT")))
    assert not os.path.exists(os.path.join(root, "can_bus", "scene-0002_pose.json"))
    assert len(json.load(open(os.path.join(root, "v1.0-synthetic", "scene.json")))) == 1


def test_generate_takes_scene_count_and_seed_from_the_config(tmp_path):
    root = str(tmp_path / "c")
    assert main(["generate", "--out", root, "--workers", "1", "--set", "data.n_scenes=1", "--set", "data.seed=5", *TINY]) == 0
    assert len(json.load(open(os.path.join(root, "v1.0-synthetic", "scene.json")))) == 1


def _children(pid: int) -> list[int]:
    out = []
    for stat in os.listdir("/proc"):
        if stat.isdigit():
            try:
                fields = open(f"/proc/{stat}/stat").read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(stat))
    return out


def _alive(pid: int) -> bool:
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not os.path.isdir("/proc"), reason="reads /proc")
def test_sigkill_of_generate_leaves_no_worker_and_a_rerun_completes(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "world"
    argv = ["generate", "--out", str(out), "--scenes", "3", "--seed", "5", "--workers", "2", *TINY]
    proc = subprocess.Popen([sys.executable, "-m", "tpsdrive.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not list(out.glob("samples/*/*")) and time.time() < deadline:  # the workers are writing
        time.sleep(0.05)
    workers = _children(proc.pid)
    assert workers and (out / "GENERATING.json").is_file()
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    deadline = time.time() + 20
    while any(_alive(w) for w in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), "pool workers outlived the killed generate"
    assert main(argv) == 0  # the interrupted run's files are removed, the world generated again
    assert not (out / "GENERATING.json").exists()
    fresh = tmp_path / "fresh"
    assert main([*argv[:2], str(fresh), *argv[3:]]) == 0
    files = lambda root: sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())  # noqa: E731
    assert files(out) == files(fresh)
    for table in ("scene", "sample_data", "ego_pose", "sample_annotation"):
        assert (out / "v1.0-synthetic" / f"{table}.json").read_bytes() == \
            (fresh / "v1.0-synthetic" / f"{table}.json").read_bytes()


def test_help_does_not_import_the_models():
    """`tpsdrive --help` / `generate --help` stay fast: the CLI module imports no torch, no model, no config."""
    import subprocess
    import sys

    code = ("import sys, tpsdrive.cli; heavy = [m for m in ('torch', 'transformers', 'diffusers', 'tpsdrive.config') "
            "if m in sys.modules]; print(heavy)")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip() == "[]"
    for argv in (["--help"], ["generate", "--help"], ["train", "sft", "--help"]):
        done = subprocess.run([sys.executable, "-m", "tpsdrive.cli", *argv], capture_output=True, text=True)
        assert done.returncode == 0 and "usage: tpsdrive" in done.stdout


def test_train_sft_variant_applies_the_variants_ego_status_and_overrides(tiny_root, tmp_path, monkeypatch):
    """`train sft --variant K` trains what `demo` trains for K: its ego status and its stage2.variant_model keys."""
    import tpsdrive.training.stage2_sft as sft

    seen = {}
    monkeypatch.setattr(sft, "train_sft", lambda cfg, *a, **k: seen.setdefault("model", cfg.stage2.model))
    override = "stage2.variant_model={tps_drive: {motion_inputs: true, motion_source: can_bus}}"
    base = ["train", "sft", "--config", "configs/tiny.yaml", "--tokenizer", str(tmp_path), "--dataroot", tiny_root,
            "--out", str(tmp_path / "s2"), *TINY, "--set", override]
    assert main([*base, "--variant", "tps_drive"]) == 0
    assert (seen["model"].motion_source, seen["model"].num_motion, seen["model"].prompt.ego_status) == ("can_bus", 5, False)
    seen.clear()
    assert main([*base, "--variant", "tps_drive_ego"]) == 0
    assert (seen["model"].motion_inputs, seen["model"].prompt.ego_status) == (False, True)
