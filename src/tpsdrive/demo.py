"""`make demo`: the method on the built-in synthetic world, end to end, on a CPU.

Steps: generate the world (nuScenes format), read it back through the one reader with the
privileged raster BEV, draw pictures; Stage 0 (the CenterPoint head on the BEV, then frozen);
Stage 1 (the task-guided primary codebook, then the residual codebooks); score the frozen head
on raw and on tokenized val BEV with the devkit, and fine-tune a copy of it on decoded
training features (the head the forecast is scored with, as in the paper); Stage 2 (SFT of
the VLM world model and the diffusion planner) twice, TPS-Drive and the ego-status variant
TPS-Drive*; then every evaluation on the val split -- each variant's row (L2 / CR under
ST-P3 and UniAD, future-frame NDS / mAP, PDMS, EPDMS), the forecasting persistence baseline
and the planning baselines -- into ``report.md`` and ``metrics.json``. Each training step
resumes from its checkpoint, so a second run reuses what the first one trained. Stage 3
(refinement) appends its steps here when it lands.
"""

from __future__ import annotations

import collections
import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .config import TPSDriveConfig, to_dict
from .data.world.ensure import ensure_world
from .constants import COMMANDS, DETECTION_CLASSES

# `tpsdrive demo --quick`: the whole pipeline with 5 scenes and a few steps per stage (tests, smoke runs);
# the numbers mean nothing.
QUICK_OVERRIDES = ("data.n_scenes=5", "stage0.steps=3", "stage1_primary.steps=3", "stage1_residual.steps=3",
                   "head_finetune.steps=3", "stage2.steps=2", "stage2.save_every=2", "stage2.warmup_steps=0",
                   "stage3.steps=2", "stage3.save_every=2", "stage2.planner_fit.steps=2",
                   "stage2.planner_fit.warmup_steps=0")

PRIVILEGED_BEV_NOTE = ("The BEV is a privileged, simulated perception output (ground-truth map and agents of the "
                       "present frame plus a perception-noise model), standing in for BEVFormer features.")


def run_demo(cfg: TPSDriveConfig, out: Path) -> Path:
    from .data.bev import occupancy_fraction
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
        pictures.append(draw_sample(sample, targets, out / f"sample_{COMMANDS[cmd]}.png", bev_channel_names=reader.bev_source.channel_names,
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
    report.write_text("\n".join(lines))  # Stage 0 / 1 results are kept even if a later stage fails
    lines += _stage2(cfg, dataroot, out, out / HEAD_DIR)
    report.write_text("\n".join(lines))
    print(f"[demo] wrote {report} and {len(pictures)} pictures")
    return report


def _stages(cfg: TPSDriveConfig, dataroot: Path, out: Path) -> list[str]:
    """Stage 0 and Stage 1 on the demo world; returns the report's lines."""
    from nuscenes.nuscenes import NuScenes

    from .data.datasets import BEVFrames, make_reader
    from .experiments.tokenizer_ablation import DecodedFrames, code_statistics, decode_all, score_head, stack_bev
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
    # the head that scores forecasts: a copy of the frozen one, fine-tuned on decoded (all-level) training maps
    print("[demo] fine-tuning a copy of the head on decoded training features (it scores the forecasts)")
    levels = cfg.tokenizer.num_levels
    tuned = copy.deepcopy(head).unfreeze()
    train_detector(cfg, DecodedFrames(train_frames, decode_all(tokenizer, stack_bev(train_frames), levels)),
                   out / HEAD_DIR, head=tuned, train_cfg=cfg.head_finetune)
    rows.append((f"tokenized, {levels} level(s), head fine-tuned on decoded features",
                 score_head(nusc, cfg.data.val_split, tuned, val_frames, dec, out / "eval" / f"tokenized_L{levels}_finetuned")))
    codes = tokenizer.encode(val_bev, levels=1)[:, 0]
    usage, perplexity = code_statistics(codes, cfg.tokenizer.codebook_size)
    lines = ["## Stage 0 and Stage 1", "",
             f"Stage-0 head on {cfg.data.val_split} ({len(val_frames)} keyframes), devkit DetectionEval (frozen unless "
             "the row says otherwise):", "",
             "| input | NDS | mAP |", "|---|---|---|", *[f"| {n} | {r['nds']:.4f} | {r['map']:.4f} |" for n, r in rows], "",
             f"Primary codebook on val: {usage:.1%} of {cfg.tokenizer.codebook_size} codes used, perplexity {perplexity:.1f}. "
             f"Tokens per frame: {codes.shape[1]} x {codes.shape[2]}.", ""]
    return lines


def _num(value, fmt: str = "{:.4f}") -> str:
    """A report cell: the number, or '—' for a metric the run could not give (None)."""
    return "—" if value is None else fmt.format(value)


HEAD_DIR = "stage1_head"  # the head fine-tuned on decoded features
STAGE2_DIRS = {"tps_drive": "stage2", "tps_drive_ego": "stage2_ego"}
STAGE3_DIRS = {"tps_drive": "stage3", "tps_drive_ego": "stage3_ego"}
# a variant's metrics.json row: eval/score.py's ROW_KEYS (what `tpsdrive eval model` writes) and these
ROW_EXTRA_KEYS = ("nds_frozen_head", "map_frozen_head", "reward_mean")

BASELINE_KEYS = {"Constant velocity": "constant_velocity", "Constant velocity + yaw rate": "constant_velocity_yaw_rate",
                 "Ego status MLP": "ego_status_mlp", "Human (expert)": "expert"}


VARIANTS = (("tps_drive", "TPS-Drive", False), ("tps_drive_ego", "TPS-Drive*", True))  # key, name, ego status


def _stage2(cfg: TPSDriveConfig, dataroot: Path, out: Path, head_dir: Path) -> list[str]:
    """Stage 2 SFT of the variants, Stage 3 of the first; all of them, persistence and the baselines on val."""
    from .data.datasets import make_reader
    from .eval.baseline_tables import run_baselines
    from .eval.report import pdm_table, planning_table
    from .eval.forecasting import OracleAgent, PersistenceAgent
    from .eval.score import ROW_KEYS, Scorer
    from .rl.scene_rewards import reward_metric
    from .training.stage2_sft import train_sft
    from .training.stage3_grpo import train_grpo
    from .vlm.inference import TPSDrive

    train = make_reader(cfg, dataroot, cfg.data.train_split)
    rows, names, results, runtime, trained = {}, {}, {}, {}, []
    planner = val = None

    def evaluate(key: str, name: str, directory: Path) -> None:
        nonlocal planner, val
        t0 = time.perf_counter()
        print(f"[demo] evaluating {name} on {cfg.data.val_split}")
        planner = TPSDrive.from_pretrained(directory)
        val = planner.make_reader(dataroot, cfg.data.val_split)
        results[key] = Scorer(val, batch_size=16, workers=2).score(planner, out / "eval" / key, name=name,
                                                                  extra=[reward_metric(cfg.stage3.reward)])
        rows[key] = {k: results[key][k] for k in (*ROW_KEYS, *ROW_EXTRA_KEYS) if k in results[key]}
        names[key] = name
        runtime[f"evaluation_{key}"] = time.perf_counter() - t0
        write_metrics(complete=False)  # each row as soon as it exists: a stopped run keeps what it scored

    def write_metrics(complete: bool) -> None:
        (out / "metrics.json").write_text(json.dumps({"rows": rows, "runtime_s": runtime, "complete": complete},
                                                     indent=1, default=float))

    variants = [v for v in VARIANTS if v[0] in cfg.stage2.variants]
    for i, (key, name, ego) in enumerate(variants):
        vcfg = dataclasses.replace(cfg, stage2=dataclasses.replace(cfg.stage2, model=dataclasses.replace(
            cfg.stage2.model, prompt=dataclasses.replace(cfg.stage2.model.prompt, ego_status=ego))))
        t0 = time.perf_counter()
        print(f"[demo] Stage 2: SFT of {name} (the VLM world model and the diffusion planner)")
        train_sft(vcfg, train, out / "stage1_residual", out / STAGE2_DIRS[key], detector_dir=out / "stage0",
                  head_dir=head_dir)
        runtime[f"stage2_sft_{key}"] = time.perf_counter() - t0
        trained.append((key, f"Stage 2 SFT of {name}", cfg.stage2.steps, f"stage2_sft_{key}"))
        evaluate(key, name, out / STAGE2_DIRS[key])
        if i == 0 and cfg.stage3.in_demo:  # Stage 3 refines the first variant
            t0 = time.perf_counter()
            print(f"[demo] Stage 3: reward-driven refinement of {name}")
            train_grpo(vcfg, train, out / STAGE2_DIRS[key], out / STAGE3_DIRS[key])
            runtime[f"stage3_grpo_{key}"] = time.perf_counter() - t0
            trained.append((f"{key}_stage3", f"Stage 3 GRPO of {name}", cfg.stage3.steps, f"stage3_grpo_{key}"))
            evaluate(f"{key}_stage3", f"{name} + Stage 3", out / STAGE3_DIRS[key])
    t0 = time.perf_counter()
    forecast_scorer = Scorer(val, batch_size=16, workers=2)
    persistence = forecast_scorer.score(PersistenceAgent(planner), out / "eval" / "persistence")
    oracle = forecast_scorer.score(OracleAgent(planner, val), out / "eval" / "oracle")
    for key, r in (("persistence", persistence), ("oracle_future_codes", oracle)):
        rows[key] = {k: r[k] for k in ("nds", "map", "nds_frozen_head", "map_frozen_head") if k in r}
    base = run_baselines(lambda root, split: make_reader(cfg, root, split), str(dataroot), out / "eval" / "baselines",
                         cfg.data.train_split, cfg.data.val_split, workers=2)
    for r in base["rows"]:
        rows[BASELINE_KEYS[r["name"]]] = {"stp3": r["stp3"], "uniad": r["uniad"], "pdms": r["v1"]["pdms"],
                                          "epdms": r["v2"]["epdms"]}
    runtime["baselines"] = time.perf_counter() - t0
    write_metrics(complete=True)
    tps = [(names[k], results[k]) for k in results]
    plan_rows = [{"name": n, "stp3": r["stp3"], "uniad": r["uniad"]} for n, r in tps]
    plan_rows += [{"name": r["name"], "stp3": r["stp3"], "uniad": r["uniad"]} for r in base["rows"]]
    pdm_rows = [(n, r["pdm_v1"], r["pdm_v2"]) for n, r in tps] + [(r["name"], r["v1"], r["v2"]) for r in base["rows"]]
    forecasts = [*tps, ("Persistence (current codes)", persistence),
                 ("Oracle (tokenizer codes of the true B_t+Δt: the ceiling)", oracle)]
    first = results[variants[0][0]]
    k2, k3 = variants[0][0], f"{variants[0][0]}_stage3"
    compare = [("mean reward (val, deterministic policy)", "reward_mean", "{:.3f}"),
               ("L2 ST-P3 Avg (m)", ("stp3", "L2"), "{:.2f}"), ("CR ST-P3 Avg (%)", ("stp3", "CR"), "{:.2f}"),
               ("EPDMS", "epdms", "{:.3f}"), ("future NDS", "nds", "{:.4f}")]

    def value(r: dict, key) -> float:
        return r[key[0]][key[1]]["avg"] if isinstance(key, tuple) else r.get(key)

    stage3_lines = [f"Stage 2 vs Stage 3 ({names[k2]}):", "",
                    "| metric | Stage 2 | Stage 3 |", "|---|---|---|",
                    *[f"| {label} | {_num(value(results[k2], key), fmt)} | {_num(value(results[k3], key), fmt)} |"
                      for label, key, fmt in compare], ""] if k3 in results else []

    return ["## Stage 2, Stage 3 and the evaluation", "",
            *[f"{what}: {steps} steps in {runtime[rt]:.0f} s (0 = reused); evaluation {runtime[f'evaluation_{k}']:.0f} s, "
              f"planning latency {results[k]['latency_s_per_sample']:.2f} s per sample." for k, what, steps, rt in trained],
            "",
            f"Evaluation on {cfg.data.val_split}: {first['n_keyframes']} keyframes, {first['n_forecast']} with a "
            f"forecast. TPS-Drive* reads the ego status (prompt and planner); TPS-Drive does not. Deterministic "
            "policy: greedy world tokens, DDIM with fixed noise.", "",
            *stage3_lines,
            "Open-loop planning (L2 m, CR %):", "", planning_table(plan_rows),
            "Future-frame detection (t+Δt, devkit; head fine-tuned on decoded features, the frozen Stage-0 head "
            "beside it):", "",
            "| forecast | NDS | mAP | NDS (frozen head) | mAP (frozen head) |", "|---|---|---|---|---|",
            *[f"| {n} | {_num(r.get('nds'))} | {_num(r.get('map'))} | {_num(r.get('nds_frozen_head', r.get('nds')))} | "
              f"{_num(r.get('map_frozen_head', r.get('map')))} |" for n, r in forecasts],
            "",
            "NAVSIM v1:", "", pdm_table([{"name": n, "result": v1} for n, v1, _ in pdm_rows], "v1"),
            "NAVSIM v2:", "", pdm_table([{"name": n, "result": v2} for n, _, v2 in pdm_rows], "v2"),
            "All numbers are in metrics.json.", ""]
