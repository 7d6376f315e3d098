"""`make demo`: the method on the built-in synthetic world, end to end, on a CPU.

Steps: generate the world (nuScenes format), read it back through the one reader with the
privileged raster BEV, draw pictures; Stage 0 (the CenterPoint head on the BEV, then frozen);
Stage 1 (the task-guided primary codebook, then the residual codebooks); score the frozen head
on raw and on tokenized val BEV with the devkit. Each training step resumes from its
checkpoint, so a second run reuses what the first one trained. Later stages (VLM, planner,
refinement, planning metrics) append their steps here.
"""

from __future__ import annotations

import collections
import json
from pathlib import Path

import numpy as np

from .config import TPSDriveConfig, to_dict
from .data.world.ensure import ensure_world
from .constants import COMMANDS, DETECTION_CLASSES

PRIVILEGED_BEV_NOTE = ("The BEV is a privileged, simulated perception output (ground-truth map and agents of the "
                       "present frame plus a perception-noise model), standing in for BEVFormer features.")


def run_demo(cfg: TPSDriveConfig, out: Path) -> Path:
    from .data.bev import CHANNELS, occupancy_fraction
    from .data.datasets import make_reader
    from .viz.sample import draw_sample

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    dataroot = Path(cfg.data.dataroot) if cfg.data.dataroot else out / "data"
    gen_s = ensure_world(cfg, dataroot)

    print("[demo] reading it back through the nuScenes reader, with the raster BEV")
    reader = make_reader(cfg, dataroot, "synthetic_all")
    commands = collections.Counter()
    classes = collections.Counter()
    conditions = collections.Counter()
    map_frac, occ_frac = [], []
    first_of_command: dict[int, int] = {}
    for i in range(len(reader)):
        sample, targets = reader[i]
        if targets.trajectory.valid[:6].all():
            commands[sample.command_name] += 1
            first_of_command.setdefault(sample.command, i)
        classes.update(targets.boxes.class_names)
        conditions[(targets.scene_labels.get("lighting"), targets.scene_labels.get("weather"))] += 1
        if i % 10 == 0:
            m, o = occupancy_fraction(sample.bev)
            map_frac.append(m)
            occ_frac.append(o)

    pictures = []
    for cmd, i in sorted(first_of_command.items()):
        sample, targets = reader[i]
        pictures.append(draw_sample(sample, targets, out / f"sample_{COMMANDS[cmd]}.png", bev_channel_names=CHANNELS,
                                    grid=cfg.bev.grid))
    report = out / "report.md"
    lines = [
        "# tpsdrive demo report", "",
        f"Synthetic world: {cfg.data.n_scenes} scenes (seed {cfg.data.seed}), {len(reader)} keyframes, "
        f"generated in {gen_s:.0f} s (0 = reused).", "",
        f"> {PRIVILEGED_BEV_NOTE}", "",
        "| command (keyframes with a full 3 s future) | count |", "|---|---|",
        *[f"| {c} | {commands[c]} |" for c in COMMANDS], "",
        "| class | GT boxes |", "|---|---|", *[f"| {c} | {classes[c]} |" for c in DETECTION_CLASSES], "",
        "| lighting, weather | keyframes |", "|---|---|", *[f"| {a}, {b} | {n} |" for (a, b), n in sorted(conditions.items())], "",
        f"BEV cells holding map layers: {np.mean(map_frac):.1%}; holding agents: {np.mean(occ_frac):.1%} "
        "(static background dominates, as in real BEV features).", "",
        "Pictures: " + ", ".join(p.name for p in pictures), "",
    ]
    lines += _stages(cfg, dataroot, out)
    report.write_text("\n".join(lines))
    print(f"[demo] wrote {report} and {len(pictures)} pictures")
    return report


def _stages(cfg: TPSDriveConfig, dataroot: Path, out: Path) -> list[str]:
    """Stage 0 and Stage 1 on the demo world; returns the report's lines."""
    from nuscenes.nuscenes import NuScenes

    from .data.datasets import BEVFrames, make_reader
    from .experiments.tokenizer_ablation import code_statistics, decode_all, score_head, stack_bev
    from .training.stage0_detector import train_detector
    from .training.stage1_tokenizer import train_tokenizer

    train_frames = BEVFrames(make_reader(cfg, dataroot, cfg.data.train_split), progress=True)
    val_frames = BEVFrames(make_reader(cfg, dataroot, cfg.data.val_split), progress=True)
    print("[demo] Stage 0: CenterPoint head on current-frame BEV")
    head = train_detector(cfg, train_frames, out / "stage0")
    head.freeze()
    print("[demo] Stage 1: task-guided primary codebook, then residual codebooks")
    train_tokenizer(cfg, train_frames, out / "stage1_primary", "primary", head=head)
    tokenizer = train_tokenizer(cfg, train_frames, out / "stage1_residual", "residual", primary_dir=out / "stage1_primary")
    nusc = NuScenes(version=cfg.data.version, dataroot=str(dataroot), verbose=False)
    val_bev = stack_bev(val_frames)
    raw = score_head(nusc, cfg.data.val_split, head, val_frames, val_bev, out / "eval" / "raw_bev")
    rows = [("raw BEV", raw)]
    for levels in (1, cfg.tokenizer.num_levels):
        dec = decode_all(tokenizer, val_bev, levels)
        rows.append((f"tokenized, {levels} level(s)", score_head(nusc, cfg.data.val_split, head, val_frames, dec,
                                                               out / "eval" / f"tokenized_L{levels}")))
    codes = tokenizer.encode(val_bev, levels=1)[:, 0]
    usage, perplexity = code_statistics(codes, cfg.tokenizer.codebook_size)
    lines = ["## Stage 0 and Stage 1", "",
             f"Frozen Stage-0 head on {cfg.data.val_split} ({len(val_frames)} keyframes), devkit DetectionEval:", "",
             "| input | NDS | mAP |", "|---|---|---|", *[f"| {n} | {r['nds']:.4f} | {r['map']:.4f} |" for n, r in rows], "",
             f"Primary codebook on val: {usage:.1%} of {cfg.tokenizer.codebook_size} codes used, perplexity {perplexity:.1f}. "
             f"Tokens per frame: {codes.shape[1]} x {codes.shape[2]}.", ""]
    return lines
