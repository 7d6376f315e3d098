"""`make demo`: the method on the built-in synthetic world, end to end, on a CPU.

Today it covers the data foundation: generate the world (nuScenes format), read it back
through the one reader, render the privileged raster BEV, write pictures and a report.
Later stages (tokenizer, VLM, planner, evaluation) append their steps here.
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
    from .data.bev import CHANNELS, RasterBEVSource, occupancy_fraction
    from .data.nuscenes import NuScenesReader
    from .viz.sample import draw_sample

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    dataroot = Path(cfg.data.dataroot) if cfg.data.dataroot else out / "data"
    gen_s = ensure_world(cfg, dataroot)

    print("[demo] reading it back through the nuScenes reader, with the raster BEV")
    bev = RasterBEVSource(grid=cfg.bev.grid, noise=cfg.bev.noise)
    reader = NuScenesReader(str(dataroot), cfg.data.version, split="synthetic_all", bev_source=bev,
                            delta_keyframes=cfg.data.delta_keyframes, map_radius_m=cfg.data.map_radius_m,
                            seed=cfg.data.seed)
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
    report.write_text("\n".join(lines))
    print(f"[demo] wrote {report} and {len(pictures)} pictures")
    return report
