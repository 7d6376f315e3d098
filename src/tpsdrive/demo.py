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
import dataclasses
import json
import time
from pathlib import Path
from types import SimpleNamespace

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
CAMERA_BEV_NOTE = ("The BEV is learned from the six cameras (bev.source: camera, data/bev_camera.py: lift-splat with "
                   "temporal fusion, trained on the clean raster's map and occupancy layers of the training split); the "
                   "data summary and pictures below show the raster.")
PRECOMPUTED_BEV_NOTE = "The BEV is read from precomputed maps (bev.source: precomputed, bev.features_dir)."


def run_demo(cfg: TPSDriveConfig, out: Path) -> Path:
    from .data.bev import occupancy_fraction
    from .data.datasets import make_reader
    from .viz.sample import draw_sample

    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(to_dict(cfg), indent=1))
    dataroot = Path(cfg.data.dataroot) if cfg.data.dataroot else out / "data"
    gen_s = ensure_world(cfg, dataroot)

    print("[demo] reading it back through the nuScenes reader, with the raster BEV")
    raster = dataclasses.replace(cfg.bev, source="raster")  # the data summary and pictures show the raster
    reader = make_reader(SimpleNamespace(data=cfg.data, bev=raster), dataroot, "synthetic_all")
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
        f"> {PRIVILEGED_BEV_NOTE if cfg.bev.source == 'raster' else CAMERA_BEV_NOTE if cfg.bev.source == 'camera' else PRECOMPUTED_BEV_NOTE}", "",
        "| command (keyframes with a full 3 s future) | count |", "|---|---|",
        *[f"| {c} | {commands[c]} |" for c in COMMANDS], "",
        "| class | GT boxes |", "|---|---|", *[f"| {c} | {classes[c]} |" for c in DETECTION_CLASSES], "",
        "| lighting, weather | keyframes |", "|---|---|", *[f"| {a}, {b} | {n} |" for (a, b), n in sorted(conditions.items())], "",
        f"BEV cells holding map layers: {np.mean(map_frac):.1%}; holding agents: {np.mean(occ_frac):.1%} "
        "(static background dominates, as in real BEV features).", "",
        "Pictures: " + ", ".join(p.name for p in pictures), "",
    ]
    lines += _train_and_evaluate(cfg, dataroot, out, on_report=lambda more: report.write_text("\n".join(lines + more)))
    report.write_text("\n".join(lines))
    print(f"[demo] wrote {report} and {len(pictures)} pictures")
    return report


class _Stage1Report:
    """The Stage 0 / 1 part of the report: the frozen head on raw and on tokenized val BEV, then the fine-tuned head."""

    def __init__(self, cfg: TPSDriveConfig, dataroot: Path, out: Path) -> None:
        from nuscenes.nuscenes import NuScenes

        from .data.datasets import BEVFrames, make_reader
        from .training.head_finetune import stack_bev

        self.cfg, self.out = cfg, out
        self.val_frames = BEVFrames(make_reader(cfg, dataroot, cfg.data.val_split), progress=True)
        self.nusc = NuScenes(version=cfg.data.version, dataroot=str(dataroot), verbose=False)
        self.val_bev = stack_bev(self.val_frames)
        self.rows: list[tuple[str, dict]] = []

    def tokenizer_rows(self, head, tokenizer) -> None:
        """After Stage 1: the frozen head on raw BEV and on the tokenizer's decode with 1 and L levels."""
        from .experiments.tokenizer_ablation import score_head
        from .training.head_finetune import decode_all

        cfg, split = self.cfg, self.cfg.data.val_split
        self.rows.append(("raw BEV", score_head(self.nusc, split, head, self.val_frames, self.val_bev,
                                                self.out / "eval" / "raw_bev")))
        for levels in (1, cfg.tokenizer.num_levels):
            self.decoded = decode_all(tokenizer, self.val_bev, levels)
            self.rows.append((f"tokenized, {levels} level(s)", score_head(
                self.nusc, split, head, self.val_frames, self.decoded, self.out / "eval" / f"tokenized_L{levels}")))

    def lines(self, tuned, tokenizer) -> list[str]:
        """After the head fine-tune: its row, the code statistics; the report's lines."""
        from .experiments.tokenizer_ablation import code_statistics, score_head

        cfg, levels = self.cfg, self.cfg.tokenizer.num_levels
        self.rows.append((f"tokenized, {levels} level(s), head fine-tuned on decoded features", score_head(
            self.nusc, cfg.data.val_split, tuned, self.val_frames, self.decoded,
            self.out / "eval" / f"tokenized_L{levels}_finetuned")))
        codes = tokenizer.encode(self.val_bev, levels=1)[:, 0]
        usage, perplexity = code_statistics(codes, cfg.tokenizer.codebook_size)
        return ["## Stage 0 and Stage 1", "",
                f"Stage-0 head on {cfg.data.val_split} ({len(self.val_frames)} keyframes), devkit DetectionEval (frozen "
                "unless the row says otherwise):", "",
                "| input | NDS | mAP |", "|---|---|---|",
                *[f"| {n} | {r['nds']:.4f} | {r['map']:.4f} |" for n, r in self.rows], "",
                f"Primary codebook on val: {usage:.1%} of {cfg.tokenizer.codebook_size} codes used, perplexity "
                f"{perplexity:.1f}. Tokens per frame: {codes.shape[1]} x {codes.shape[2]}.", ""]


def _num(value, fmt: str = "{:.4f}") -> str:
    """A report cell: the number, or '—' for a metric the run could not give (None)."""
    return "—" if value is None else fmt.format(value)


# a variant's metrics.json row: eval/score.py's ROW_KEYS (what `tpsdrive eval model` writes) and these
ROW_EXTRA_KEYS = ("nds_frozen_head", "map_frozen_head", "reward_mean")

BASELINE_KEYS = {"Constant velocity": "constant_velocity", "Constant velocity + yaw rate": "constant_velocity_yaw_rate",
                 "Ego status MLP": "ego_status_mlp", "Human (expert)": "expert"}


def _train_and_evaluate(cfg: TPSDriveConfig, dataroot: Path, out: Path, on_report) -> list[str]:
    """The stages in the pipeline's order (training/pipeline.py), each scored where the report wants it: the
    Stage 0 / 1 rows after Stage 1 and the head fine-tune, each Stage-2 / 3 variant after it trains; then
    persistence, the oracle and the baselines on val. `on_report(lines)` writes the report so far (Stage 0 / 1
    results are kept even if a later stage fails). Returns the report's lines."""
    from .data.datasets import make_reader
    from .eval.baseline_tables import run_baselines
    from .eval.forecasting import OracleAgent, PersistenceAgent
    from .eval.report import pdm_table, planning_table
    from .eval.score import ROW_KEYS, Scorer
    from .rl.scene_rewards import reward_metric
    from .training.pipeline import Pipeline
    from .vlm.inference import TPSDrive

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

    pipe = Pipeline(cfg, dataroot, out)
    cfg = pipe.cfg  # with bev.source: camera, it names the encoder the pipeline trains first
    stage1 = None
    stage1_lines: list[str] = []
    for step in pipe.steps():
        print(f"[demo] {step.title}")
        t0 = time.perf_counter()
        step.run()
        runtime[step.key] = time.perf_counter() - t0
        if step.key == "stage1_residual":
            stage1 = _Stage1Report(cfg, dataroot, out)  # val BEV frames (after a camera encoder exists)
            stage1.tokenizer_rows(pipe.head, pipe.tokenizer)
        elif step.key == "head_finetune":
            stage1_lines = stage1.lines(pipe.tuned_head, pipe.tokenizer)
            on_report(stage1_lines)
        elif step.variant is not None:  # a Stage-2 / 3 model: score it now (a stopped run keeps what it scored)
            stage3 = step.key.startswith("stage3")
            key = f"{step.variant}_stage3" if stage3 else step.variant
            what = f"Stage {3 if stage3 else 2} {'GRPO' if stage3 else 'SFT'} of {step.name.split(' + ')[0]}"
            trained.append((key, what, step.steps, step.key))
            evaluate(key, step.name, step.out)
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
    first_variant = next(step.variant for step in pipe.steps() if step.variant is not None)
    first = results[first_variant]
    k2, k3 = first_variant, f"{first_variant}_stage3"
    compare = [("mean reward (val, deterministic policy)", "reward_mean", "{:.3f}"),
               ("L2 ST-P3 Avg (m)", ("stp3", "L2"), "{:.2f}"), ("CR ST-P3 Avg (%)", ("stp3", "CR"), "{:.2f}"),
               ("EPDMS", "epdms", "{:.3f}"), ("future NDS", "nds", "{:.4f}")]

    def value(r: dict, key) -> float:
        return r[key[0]][key[1]]["avg"] if isinstance(key, tuple) else r.get(key)

    stage3_lines = [f"Stage 2 vs Stage 3 ({names[k2]}):", "",
                    "| metric | Stage 2 | Stage 3 |", "|---|---|---|",
                    *[f"| {label} | {_num(value(results[k2], key), fmt)} | {_num(value(results[k3], key), fmt)} |"
                      for label, key, fmt in compare], ""] if k3 in results else []

    return [*stage1_lines, "## Stage 2, Stage 3 and the evaluation", "",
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
