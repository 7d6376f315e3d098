"""`tpsdrive` command line: generate | viz sample | bev export | train | experiment | eval planning|pdm|pdm-export|baselines|model | plan | demo.

Every command fails on bad input with one line naming the bad value (exit code 2).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from .errors import ConfigError


def load_config(path, overrides):
    """`tpsdrive.config.load_config`, imported when a command runs: the config's dataclasses import the model
    modules (~5 s), which `tpsdrive --help` should not pay."""
    from .config import load_config as load

    return load(path, overrides)


def _cmd_generate(args) -> int:
    from .data.world.generate import generate

    cfg = load_config(args.config, args.set)
    scenes = cfg.data.n_scenes if args.scenes is None else args.scenes
    seed = cfg.data.seed if args.seed is None else args.seed
    print(f"generating {scenes} scenes (seed {seed}) into {args.out}")
    results = generate(args.out, scenes, seed=seed, cfg=cfg.world, workers=args.workers or cfg.data.workers,
                       progress=True, overwrite=args.overwrite)
    n_kf = sum(len(r.captures) for r in results)
    print(f"wrote {len(results)} scenes, {n_kf} keyframes: {args.out}/v1.0-synthetic")
    return 0


def _cmd_viz_sample(args) -> int:
    from .data.datasets import make_reader
    from .viz.sample import draw_sample

    cfg = load_config(args.config, args.set + [f"data.version={args.version}"])
    reader = make_reader(cfg, args.dataroot, args.split)
    if not -len(reader) <= args.index < len(reader):
        raise ConfigError(f"--index {args.index} out of range: the split has {len(reader)} keyframes")
    sample, targets = reader[args.index]
    out = draw_sample(sample, targets, args.out, bev_channel_names=reader.bev_source.channel_names,
                      grid=cfg.bev.grid)
    print(f"wrote {out}")
    return 0


def _cmd_bev_export(args) -> int:
    import dataclasses
    import json
    from types import SimpleNamespace

    from .configio import to_dict
    from .data.bev_precomputed import export_bev
    from .data.datasets import make_reader

    cfg = load_config(args.config, args.set + ([f"data.version={args.version}"] if args.version else []))
    dataroot = args.dataroot or cfg.data.dataroot
    if not dataroot:
        raise ConfigError("no dataset: pass --dataroot DIR or set data.dataroot in the config")
    bev = dataclasses.replace(cfg.bev, source=args.source, features_dir="")  # the maps are made, not read back
    if args.source == "camera" and not bev.camera_dir:
        raise ConfigError("bev export --source camera needs the encoder: --set bev.camera_dir=DIR (a `tpsdrive train "
                          "bev` output)")
    out = writable_dir(args.out)
    reader = make_reader(SimpleNamespace(data=cfg.data, bev=bev), dataroot, args.split)  # the stages' sizes are not read
    if args.source == "raster":
        what = (f"raster (privileged, simulated perception: GT map and boxes through the noise model), data.seed "
                f"{cfg.data.seed}")
    else:
        from .pretrained import state_sha256

        what = (f"camera (the learned encoder of {bev.camera_dir}, weights sha256 "
                f"{state_sha256(reader.bev_source.encoder.state_dict())[:16]})")
    what += f", bev {json.dumps(to_dict(bev), sort_keys=True)}"
    manifest = export_bev(reader, bev.grid, out, source=what, progress=True)
    c, h, w = manifest.shape
    print(f"wrote {len(reader)} maps ({c} x {h} x {w}) of split {args.split} into {out} (its manifest lists "
          f"{len(manifest.tokens)} keyframes); read them with --set bev.source=precomputed --set bev.features_dir={out.resolve()}")
    return 0


def _frames(cfg, dataroot: str, split: str):
    from .data.datasets import BEVFrames, make_reader

    if not dataroot:
        raise ConfigError("no dataset: pass --dataroot DIR or set data.dataroot in the config")
    return BEVFrames(make_reader(cfg, dataroot, split), progress=True)


def writable_dir(path: str | Path) -> Path:
    """Create ``path`` (and its parents) and check that files can be written in it, before any work: a bad ``--out``
    (a file, a read-only parent) is one line now, not after the BEV frames are built."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"--out {path}: exists and is not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"--out {path}: cannot create it ({e.strerror or e})") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise PermissionError(f"--out {path}: not writable")
    return path


def _cmd_train(args) -> int:
    cfg = load_config(args.config, args.set)
    dataroot = args.dataroot or cfg.data.dataroot
    out = writable_dir(args.out)
    if args.stage == "detector":
        from .training.stage0_detector import train_detector

        frames = _frames(cfg, dataroot, cfg.data.train_split)
        train_detector(cfg, frames, out, resume=not args.restart)
        print(f"wrote {out}/detector")
    elif args.stage == "bev":
        from .data.datasets import make_reader
        from .training.stage_bev import CAMERA_BEV_DIR, CameraFrames, train_camera_bev

        if not dataroot:
            raise ConfigError("no dataset: pass --dataroot DIR or set data.dataroot in the config")
        frames = CameraFrames(make_reader(cfg, dataroot, cfg.data.train_split, with_bev=False), cfg, progress=True)
        train_camera_bev(cfg, frames, out, resume=not args.restart)
        print(f"wrote {out}/{CAMERA_BEV_DIR}; read it with --set bev.source=camera --set bev.camera_dir={out.resolve()}")
    elif args.stage == "all":
        from .training.pipeline import Pipeline

        if not dataroot:
            raise ConfigError("no dataset: pass --dataroot DIR or set data.dataroot in the config")
        if args.restart:
            raise ConfigError("--restart: `train all` resumes every stage; remove a stage's directory to retrain it")
        for step in Pipeline(cfg, dataroot, out).steps():
            print(f"[train all] {step.title} -> {step.out}")
            step.run()
        print(f"wrote {out}")
    elif args.stage == "head":
        from .perception.centerpoint import CenterPointHead
        from .tokenizer.model import AgentCentricTokenizer
        from .training.head_finetune import finetune_head
        from .training.stage0_detector import DETECTOR_DIR
        from .training.stage1_tokenizer import TOKENIZER_DIR

        det, tok = Path(args.detector), Path(args.tokenizer)
        head = CenterPointHead.from_pretrained(det / DETECTOR_DIR if (det / DETECTOR_DIR).is_dir() else det)
        tokenizer = AgentCentricTokenizer.from_pretrained(str(tok / TOKENIZER_DIR if (tok / TOKENIZER_DIR).is_dir() else tok))
        frames = _frames(cfg, dataroot, cfg.data.train_split)
        finetune_head(cfg, head.freeze(), frames, out, tokenizer, resume=not args.restart)
        print(f"wrote {out}/{DETECTOR_DIR}")
    elif args.stage == "sft":
        from .data.datasets import make_reader
        from .training.stage2_sft import MODEL_DIR, train_sft

        if not dataroot:
            raise ConfigError("no dataset: pass --dataroot DIR or set data.dataroot in the config")
        if args.variant:  # the demo's variant: its ego status and its stage2.variant_model overrides
            from .training.pipeline import variant_config

            cfg = variant_config(cfg, args.variant)
        train_sft(cfg, make_reader(cfg, dataroot, cfg.data.train_split), args.tokenizer, out, resume=not args.restart,
                  detector_dir=args.detector, head_dir=args.head)
        print(f"wrote {out}/{MODEL_DIR}")
    elif args.stage == "grpo":
        from .data.datasets import make_reader
        from .training.stage2_sft import MODEL_DIR
        from .training.stage3_grpo import train_grpo

        if not dataroot:
            raise ConfigError("no dataset: pass --dataroot DIR or set data.dataroot in the config")
        train_grpo(cfg, make_reader(cfg, dataroot, cfg.data.train_split), args.sft, out, resume=not args.restart)
        print(f"wrote {out}/{MODEL_DIR}")
    else:
        from .training.stage0_detector import DETECTOR_DIR, load_detector
        from .training.stage1_tokenizer import TOKENIZER_DIR, train_tokenizer

        # the upstream part is read before the BEV frames are built, so a bad one is reported before that work
        head = primary = None
        if args.phase == "primary" and (cfg.stage1.heatmap_weight or cfg.stage1.box_weight):
            if args.detector is None:
                raise ConfigError("train tokenizer --phase primary with task guidance needs the Stage-0 run (--detector DIR)")
            head = load_detector(Path(args.detector) / DETECTOR_DIR)
        elif args.phase == "residual":
            if args.primary is None:
                raise ConfigError("train tokenizer --phase residual needs the phase-primary run (--primary DIR)")
            from .tokenizer.model import AgentCentricTokenizer

            primary = AgentCentricTokenizer.from_pretrained(str(Path(args.primary) / TOKENIZER_DIR))
        frames = _frames(cfg, dataroot, cfg.data.train_split)
        train_tokenizer(cfg, frames, out, phase=args.phase, detector_dir=args.detector, primary_dir=args.primary,
                        head=head, primary=primary, resume=not args.restart)
        print(f"wrote {out}/tokenizer")
    return 0


def _cmd_experiment(args) -> int:
    from .experiments.tokenizer_ablation import run_tokenizer_ablation

    cfg = load_config(args.config, args.set)
    run_tokenizer_ablation(cfg, Path(args.out))
    return 0


def _cmd_ablation(args) -> int:
    from .experiments.method_ablation import collect_ablation, parse_scene_terms, run_ablation

    cfg = load_config(args.config, args.set)
    scene_terms = parse_scene_terms(args.scene_terms) if args.scene_terms else None
    run = collect_ablation if args.collect else run_ablation
    res = run(cfg, Path(args.out), seeds=tuple(args.seeds), scene_terms=scene_terms)
    print(f"wrote {args.out}/results.json and table.md ({res['runtime_s']:.0f} s)")
    return 0


def _cmd_stage3_seeds(args) -> int:
    from .experiments.stage3_seeds import run_stage3_seeds

    cfg = load_config(args.config, args.set)
    res = run_stage3_seeds(cfg, args.sft, Path(args.out), seeds=tuple(args.seeds), dataroot=args.dataroot)
    better = ", ".join(f"{m} {'yes' if v else 'no'}" for m, v in res["better"].items())
    print(f"wrote {args.out}/results.json and table.md ({res['runtime_s']:.0f} s); Stage 3 better on the mean: {better}")
    return 0


def _cmd_eval_planning(args) -> int:
    from .eval.planning import run_eval_planning

    return run_eval_planning(args.file, args.protocol, args.out)


def _cmd_eval_pdm(args) -> int:
    from .eval.pdm.evaluate import SCORE_NAME
    from .eval.pdm.rules import check_rules_version
    from .eval.pdm.run import run_eval_pdm

    try:
        check_rules_version(args.rules, args.version)
    except ValueError as e:
        raise ConfigError(str(e)) from None
    res = run_eval_pdm(args.scenes, args.trajectories, args.version, args.out, workers=args.workers,
                       use_cache=not args.no_cache, rules=args.rules, cache_dir=args.cache_dir)
    name = SCORE_NAME[args.version]
    subs = " ".join(f"{k.upper()} {v:.3f}" for k, v in res["subscores"].items())
    print(f"{name.upper()} {res[name]:.4f} over {res['n_scenes']} scenes, {args.rules} rules ({subs}); "
          f"{res['runtime_s']:.1f} s")
    return 0


def _cmd_eval_pdm_cache(args) -> int:
    from .eval.pdm.run import run_pdm_cache

    report = run_pdm_cache(args.scenes, args.rules, args.cache_dir, args.workers, args.backend, args.ray_address)
    print(report.summary())
    for token, reason in list(report.failures.items())[:5]:
        print(f"  failed {token}: {reason}")
    return 0 if not report.failures else 1


def _cmd_eval_navsim_submission(args) -> int:
    from .eval.navsim_submission import SubmissionMeta, read_plans, write_submission

    meta = SubmissionMeta(args.team_name, args.authors, args.email, args.institution, args.country)
    plans = read_plans(args.plans)
    path = write_submission(plans, args.out, meta, args.navsim_version)
    print(f"wrote {path}: {len(plans)} plans, navsim {args.navsim_version} submission layout")
    return 0


def _cmd_eval_pdm_export(args) -> int:
    if args.navsim_root is not None:
        return _navsim_pdm_export(args)
    from .eval.pdm.export import export_scenes_file

    cfg = load_config(args.config, args.set)
    n = export_scenes_file(args.dataroot or cfg.data.dataroot, args.split, args.out)
    print(f"wrote {n} PDM scenes to {args.out}")
    return 0


def _navsim_pdm_export(args) -> int:
    from .data.navsim import NavsimReader
    from .data.navsim_logs import SceneFilter, load_scene_filter
    from .data.nuplan_map import NuPlanMaps
    from .eval.pdm.navsim_export import export_navsim_scenes
    from .eval.pdm.scene import save_scenes

    if args.maps_root is None:
        raise ConfigError("--navsim-root needs --maps-root (nuPlan's maps: <maps_root>/nuplan-maps-v1.0.json)")
    scene_filter = load_scene_filter(args.scene_filter) if args.scene_filter else SceneFilter()
    reader = NavsimReader(args.navsim_root, args.split, scene_filter, images=False)
    scenes = export_navsim_scenes(reader, NuPlanMaps(args.maps_root))
    save_scenes(scenes, args.out)
    print(f"wrote {len(scenes)} PDM scenes of NAVSIM split {args.split} to {args.out}")
    return 0


def _cmd_eval_baselines(args) -> int:
    from .data.datasets import make_reader
    from .eval.baseline_tables import run_baselines, tables

    cfg = load_config(args.config, args.set)
    res = run_baselines(lambda root, split: make_reader(cfg, root, split), args.dataroot or cfg.data.dataroot, args.out,
                        args.train_split or cfg.data.train_split, args.split or cfg.data.val_split, workers=args.workers)
    print(tables(res))
    print(f"wrote {args.out}/results.json, tables.md, tables.tex in {res['runtime_s']['total']:.0f} s")
    return 0


def _cmd_eval_closed_loop(args) -> int:
    from .closedloop.evaluate import evaluate_planner, scenario_set

    if args.checkpoint is not None and args.planner != "tps_drive":
        raise ConfigError(f"--checkpoint is for --planner tps_drive, not {args.planner!r}")
    doc = evaluate_planner(args.planner, scenario_set(args.scenarios, args.n_standard, args.duration), args.out, mode=args.mode,
                           workers=args.workers, dataroot=args.dataroot, pictures=not args.no_pictures, gifs=args.gif,
                           checkpoint=args.checkpoint, pdm=not args.no_pdm)
    a = doc["aggregate"]
    print(Path(args.out, "table.md").read_text())
    print(f"{doc['planner']} ({args.mode}): DS {a['driving_score']:.3f}, RC {a['route_completion']:.3f} over "
          f"{a['scenes']} scenes, {a['simulated_s']:.0f} simulated s in {doc['runtime_s']:.0f} s; wrote {args.out}/")
    return 0


def _write_json_atomic(path: Path, doc: dict) -> None:
    """Write `doc` as JSON to `path` through a temporary file and a rename (no partial file on failure);
    non-finite floats become null (strict JSON)."""
    import json
    import math

    def strict(v):
        if isinstance(v, dict):
            return {k: strict(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [strict(x) for x in v]
        if isinstance(v, float) and not math.isfinite(v):
            return None
        return v

    from .fileio import atomic_text

    atomic_text(path, json.dumps(strict(doc), indent=1, default=float, allow_nan=False) + "\n")


def _write_plans(path: Path, plans: dict) -> None:
    """The model's plans per sample token: the project's trajectory JSON (`eval pdm --trajectories`), or a pickle of
    token -> (8, 3) float32 (x, y, heading at 0.5 .. 4 s, ego frame at t): the per-token poses navsim's Trajectory
    holds, for scoring with navsim's own evaluator."""
    import pickle

    import numpy as np

    from .eval.pdm.scene import save_trajectories
    from .fileio import atomic_bytes

    if path.suffix == ".json":
        save_trajectories(plans, str(path))
    else:
        atomic_bytes(path, pickle.dumps({t: np.asarray(p, dtype=np.float32) for t, p in plans.items()}))
    print(f"wrote {len(plans)} plans to {path}")


def _key_values(items: list[str], flag: str) -> dict:
    """["KEY=VALUE", ...] -> {KEY: the YAML value}."""
    import yaml

    out = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"{flag} {item!r}: expected KEY=VALUE")
        out[key] = yaml.safe_load(raw)
    return out


def _cmd_eval_model(args) -> int:
    import tempfile

    from .eval.score import score
    from .vlm.inference import TPSDrive, reader_of_run, run_config_of

    if args.max_samples is not None and args.max_samples < 1:
        raise ConfigError(f"--max-samples {args.max_samples}: expected a keyframe count >= 1")
    if args.plans_out is not None and Path(args.plans_out).suffix not in (".json", ".pkl"):
        raise ConfigError(f"--plans-out {args.plans_out}: expected a .json (tpsdrive.pdm_trajectories/1) or .pkl "
                          "(token -> (8, 3) float32 array) path")
    # the dataroot / split are checked before the weights load
    run_config = run_config_of(args.checkpoint, required=True)
    if args.navsim_root is not None:
        from .data.navsim_logs import SceneFilter, load_scene_filter
        from .vlm.inference import navsim_reader_of_run

        scene_filter = load_scene_filter(args.scene_filter) if args.scene_filter else SceneFilter()
        reader = navsim_reader_of_run(run_config, args.navsim_root, args.split, scene_filter, args.maps_root)
    elif args.dataroot is None:
        raise ConfigError("eval model needs --dataroot (a nuScenes-format dataset) or --navsim-root (NAVSIM logs)")
    else:
        reader = reader_of_run(run_config, args.dataroot, args.split, version=args.version)
    planner = TPSDrive.from_pretrained(args.checkpoint, tokenizer_dir=args.tokenizer, detector_dir=args.detector,
                                       head_dir=args.head)
    if args.planner:
        planner.set_planner_policy(_key_values(args.planner, "--planner"))
    with tempfile.TemporaryDirectory(prefix="tpsdrive_eval_") as work:  # the devkit's files; OUT.json is the result
        plans: dict = {}
        row = score(planner, reader, work, max_samples=args.max_samples, workers=args.workers, plans=plans,
                    rules=args.rules, pdm_cache=args.pdm_cache)
    doc = {"checkpoint": str(Path(args.checkpoint).resolve()), "dataroot": str(Path(reader.dataroot).resolve()),
           "version": reader.version, "split": args.split, **row}
    _write_json_atomic(Path(args.out), doc)
    if args.plans_out is not None:
        _write_plans(Path(args.plans_out), plans)

    def fmt(v, spec=".4f"):
        return "skipped" if v is None else format(v, spec)

    l2 = row["stp3"]["L2"]["avg"] if row["stp3"] is not None else None
    cr = row["stp3"]["CR"]["avg"] if row["stp3"] is not None else None
    print(f"{args.split}: {row['n_keyframes']} keyframes; ST-P3 L2 Avg {fmt(l2, '.3f')} m, CR Avg {fmt(cr, '.3f')} %, "
          f"NDS {fmt(row['nds'])}, mAP {fmt(row['map'])}, PDMS {fmt(row['pdms'])}, EPDMS {fmt(row['epdms'])}")
    for metric, reason in row["skipped"].items():
        print(f"  skipped {metric}: {reason}")
    print(f"wrote {args.out}")
    return 0


def _cmd_plan(args) -> int:
    import torch

    from .viz.plan import draw_plan
    from .vlm.inference import TPSDrive

    planner = TPSDrive.from_pretrained(args.checkpoint, tokenizer_dir=args.tokenizer, detector_dir=args.detector,
                                       head_dir=args.head)
    reader = planner.make_reader(args.dataroot, args.split)
    if not -len(reader) <= args.index < len(reader):
        raise ConfigError(f"--index {args.index} out of range: the split has {len(reader)} keyframes")
    sample, targets = reader[args.index]
    plan = planner.plan([sample], future_poses=[targets.future_ego_pose])[0]
    decoded = planner.decode(torch.from_numpy(plan.world_codes)[None])[0].numpy()
    out = draw_plan(sample, targets, plan, args.out, decoded_future=decoded, grid=reader.bev_source.grid,
                    bev_channel_names=reader.bev_source.channel_names)
    print(f"scene: {plan.scene_text}")
    print(f"wrote {out} ({plan.timings['total']:.2f} s plan, detection head: {plan.head})")
    return 0


def _cmd_demo(args) -> int:
    from .demo import run_demo

    from .demo import QUICK_OVERRIDES

    cfg = load_config(args.config, [*(QUICK_OVERRIDES if args.quick else []), *args.set])
    run_demo(cfg, Path(args.out))
    return 0


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (``tpsdrive train: error: ...``), exit code 2 as argparse's."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


def _positive_int(text: str) -> int:
    """argparse type: an int >= 1 (--workers, --scenes, --max-samples)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} must be >= 1")
    return value


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="tpsdrive", description="TPS-Drive: Think in Purified Space")
    sub = p.add_subparsers(dest="command", required=True)

    def common(q):
        q.add_argument("--config", default=None, help="YAML preset (see configs/)")
        q.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")

    g = sub.add_parser("generate", help="write the synthetic world as a nuScenes-format dataroot")
    g.add_argument("--out", required=True)
    g.add_argument("--scenes", type=_positive_int, default=None, help="default: data.n_scenes of the config (10)")
    g.add_argument("--seed", type=int, default=None, help="default: data.seed of the config (0)")
    g.add_argument("--workers", type=_positive_int, default=None, help="default: data.workers of the config (2)")
    g.add_argument("--overwrite", action="store_true", help="replace a synthetic dataset already in --out")
    common(g)
    g.set_defaults(func=_cmd_generate)

    v = sub.add_parser("viz", help="pictures of the data")
    vsub = v.add_subparsers(dest="what", required=True)
    vs = vsub.add_parser("sample", help="six cameras, the BEV raster, GT boxes and the future trajectory")
    vs.add_argument("--dataroot", required=True)
    vs.add_argument("--version", default="v1.0-synthetic")
    vs.add_argument("--split", default=None, help="split name (default: all keyframes)")
    vs.add_argument("--index", type=int, default=0)
    vs.add_argument("--out", required=True)
    common(vs)
    vs.set_defaults(func=_cmd_viz_sample)

    b = sub.add_parser("bev", help="BEV maps: export them for the precomputed source")
    bsub = b.add_subparsers(dest="what", required=True)
    bx = bsub.add_parser("export", help="write every keyframe's B_t of a split as <out>/<token>.safetensors + "
                                        "manifest.json (read back with bev.source=precomputed)")
    bx.add_argument("--source", choices=("raster", "camera"), default="raster",
                    help="the source that makes the maps (camera: the encoder of bev.camera_dir)")
    bx.add_argument("--dataroot", default=None, help="default: data.dataroot of the config")
    bx.add_argument("--version", default=None, help="dataset version folder (default: data.version of the config)")
    bx.add_argument("--split", required=True, help="split name (devkit split, or one of the dataroot's splits.json)")
    bx.add_argument("--out", required=True, help="the features directory (another split may be exported into it)")
    common(bx)
    bx.set_defaults(func=_cmd_bev_export)

    t = sub.add_parser("train", help="train one stage (resumes from <out>/checkpoint-last)")
    tsub = t.add_subparsers(dest="stage", required=True)
    tb = tsub.add_parser("bev", help="the camera BEV encoder (six cameras -> BEV features; bev.source: camera)")
    td = tsub.add_parser("detector", help="Stage 0: the CenterPoint head on current-frame BEV")
    tt = tsub.add_parser("tokenizer", help="Stage 1: the agent-centric tokenizer")
    tt.add_argument("--phase", choices=("primary", "residual"), required=True)
    tt.add_argument("--detector", default=None, help="Stage-0 detector dir (phase primary with task guidance)")
    tt.add_argument("--primary", default=None, help="phase-primary output dir (phase residual)")
    tall = tsub.add_parser("all", help="every stage in order (training/pipeline.py), into the demo's run-directory "
                                       "layout; no evaluation")
    th = tsub.add_parser("head", help="a copy of the Stage-0 head fine-tuned on the tokenizer's decoded BEV (it scores "
                                      "the forecasts)")
    th.add_argument("--detector", required=True, help="Stage-0 output dir (or its detector/ dir)")
    th.add_argument("--tokenizer", required=True, help="Stage-1 output dir (or its tokenizer/ dir)")
    ts = tsub.add_parser("sft", help="Stage 2: SFT of the VLM world model and diffusion planner")
    ts.add_argument("--tokenizer", required=True, help="Stage-1 output dir (phase residual), or its tokenizer/ dir")
    ts.add_argument("--detector", default=None, help="Stage-0 detector dir that inference reads (run_config.json)")
    ts.add_argument("--head", default=None, help="head fine-tuned on decoded features, for the forecast boxes")
    from .constants import STAGE2_VARIANTS

    ts.add_argument("--variant", choices=STAGE2_VARIANTS, default=None,
                    help="train this variant of the demo (tps_drive: no ego status; tps_drive_ego: TPS-Drive*), with "
                         "its stage2.variant_model overrides; default: stage2.model as configured")
    tg = tsub.add_parser("grpo", help="Stage 3: reward-driven refinement (GRPO) of a Stage-2 model")
    tg.add_argument("--sft", required=True, help="the `train sft` output dir to refine (its model and run_config)")
    for q in (tall, tb, td, tt, th, ts, tg):
        q.add_argument("--out", required=True)
        q.add_argument("--dataroot", default=None, help="default: data.dataroot of the config")
        q.add_argument("--restart", action="store_true", help="ignore an existing checkpoint in --out")
        common(q)
        q.set_defaults(func=_cmd_train)

    e = sub.add_parser("experiment", help="experiments of the paper")
    esub = e.add_subparsers(dest="experiment", required=True)
    ta = esub.add_parser("tokenizer-ablation", help="recon-only vs task-guided vs + residual codebooks")
    ta.add_argument("--out", required=True)
    common(ta)
    ta.set_defaults(func=_cmd_experiment)
    ab = esub.add_parser("ablation", help="the paper's Table 4: recon-only / task-guided / + residual / + Stage 3")
    ab.add_argument("--out", required=True)
    ab.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ab.add_argument("--collect", action="store_true",
                    help="only write results.json / table.md from the seeds' scored rows (seeds run as separate calls)")
    ab.add_argument("--scene-terms", nargs="+", default=None, metavar="TERM=WEIGHT",
                    help="add the row reward_refined_scene_terms: Stage 3 with these reward weights on "
                         "(collision, drivable, pdm), e.g. --scene-terms collision=5 drivable=5")
    common(ab)
    ab.set_defaults(func=_cmd_ablation)
    s3 = esub.add_parser("stage3", help="Stage 3 vs the Stage-2 checkpoint it starts from, over Stage-3 seeds")
    s3.add_argument("--sft", required=True, help="the Stage-2 output dir (tpsdrive train sft --out)")
    s3.add_argument("--out", required=True)
    s3.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    s3.add_argument("--dataroot", default=None, help="default: data.dataroot, else the one the SFT run read")
    common(s3)
    s3.set_defaults(func=_cmd_stage3_seeds)

    from .eval.planning import PROTOCOLS as PLANNING_PROTOCOLS
    from .eval.pdm.rules import RULE_PROFILES

    ev = sub.add_parser("eval", help="evaluation metrics")
    evsub = ev.add_subparsers(dest="metric", required=True)
    ep = evsub.add_parser("planning", help="nuScenes L2 / collision rate of a planning .npz (docs metrics.md §1)")
    ep.add_argument("file", help=".npz with pred, gt, boxes, box_valid, box_class, box_visible[, valid]")
    ep.add_argument("--protocol", choices=PLANNING_PROTOCOLS, default="stp3")
    ep.add_argument("--out", default=None, help="result JSON path")
    ep.set_defaults(func=_cmd_eval_planning)

    pd = evsub.add_parser("pdm", help="NAVSIM-style PDMS (v1) / EPDMS (v2) of a trajectory file (docs metrics.md §3)")
    pd.add_argument("--scenes", required=True, help="tpsdrive.pdm_scenes/1 JSON (see `tpsdrive eval pdm-export`)")
    pd.add_argument("--trajectories", required=True, help="tpsdrive.pdm_trajectories/1 JSON: token -> 8 x [x, y, heading]")
    pd.add_argument("--version", choices=("v1", "v2"), default="v2")
    pd.add_argument("--out", default=None, help="result JSON path")
    pd.add_argument("--workers", type=_positive_int, default=1, help="processes scoring scenes in parallel")
    pd.add_argument("--no-cache", action="store_true", help="recompute the PDM-Closed reference (else the metric cache)")
    pd.add_argument("--rules", choices=RULE_PROFILES, default="project",
                    help="project (docs/metrics.md) | navsim-v1 (navsim v1.1, PDMS) | navsim-v2 (navsim v2.2, EPDMS)")
    pd.add_argument("--cache-dir", default=None, help="the metric cache (default <scenes>.pdm_cache; see eval pdm-cache)")
    pd.set_defaults(func=_cmd_eval_pdm)

    pc = evsub.add_parser("pdm-cache", help="the metric cache of a scene file: PDM-Closed's progress and the human's "
                                           "sub-scores per scene, in parallel, resumable (eval/pdm/metric_cache.py)")
    pc.add_argument("--scenes", required=True, help="tpsdrive.pdm_scenes/1 JSON")
    pc.add_argument("--rules", choices=RULE_PROFILES, default="project", help="the rule profile the entries are for")
    pc.add_argument("--cache-dir", default=None, help="default: <scenes>.pdm_cache")
    pc.add_argument("--workers", type=_positive_int, default=1, help="processes (or Ray CPUs for a local cluster)")
    pc.add_argument("--backend", choices=("processes", "ray"), default="processes")
    pc.add_argument("--ray-address", default=None, help="a running Ray cluster (with --backend ray; default: start one here)")
    pc.set_defaults(func=_cmd_eval_pdm_cache)

    ns = evsub.add_parser("navsim-submission", help="navsim's submission pickle (team metadata and per-token "
                                                    "Trajectory) of eval model's --plans-out")
    ns.add_argument("--plans", required=True, help="eval model --plans-out file (.pkl or .json)")
    ns.add_argument("--out", required=True, help="submission .pkl (written atomically)")
    for flag in ("--team-name", "--authors", "--email", "--institution", "--country"):
        ns.add_argument(flag, required=True)
    ns.add_argument("--navsim-version", choices=("v1", "v2"), default="v2",
                    help="v2: first / second stage predictions (navsim >= 2.0); v1: predictions")
    ns.set_defaults(func=_cmd_eval_navsim_submission)

    px = evsub.add_parser("pdm-export", help="export keyframes as PDM scenes: a nuScenes-format dataroot (the "
                          "synthetic world, real nuScenes) or NAVSIM logs (--navsim-root)")
    px.add_argument("--dataroot", default=None, help="default: data.dataroot of the config")
    px.add_argument("--navsim-root", default=None, help="OpenScene data root (navsim_logs/<split>/, sensor_blobs/)")
    px.add_argument("--maps-root", default=None, help="nuPlan's maps (with --navsim-root)")
    px.add_argument("--scene-filter", default=None,
                    help="navsim scene-filter yaml, e.g. navtest.yaml (with --navsim-root; default: all_scenes)")
    px.add_argument("--split", required=True)
    px.add_argument("--out", required=True)
    common(px)
    px.set_defaults(func=_cmd_eval_pdm_export)

    bl = evsub.add_parser("baselines", help="baselines' L2 / CR / PDMS / EPDMS tables on a split (default: val)")
    bl.add_argument("--dataroot", default=None, help="default: data.dataroot of the config")
    bl.add_argument("--split", default=None, help="scored split (default: data.val_split)")
    bl.add_argument("--train-split", default=None, help="the MLP's training split (default: data.train_split)")
    bl.add_argument("--out", required=True)
    bl.add_argument("--workers", type=_positive_int, default=1)
    common(bl)
    bl.set_defaults(func=_cmd_eval_baselines)

    mo = evsub.add_parser("model", help="a trained TPS-Drive model's metrics row on any dataroot and split "
                                        "(L2 / CR, future NDS / mAP, PDMS / EPDMS; what the data lacks is skipped)")
    mo.add_argument("--checkpoint", required=True, help="a Stage-2/3 run dir (model/ + run_config.json) or its model/ dir")
    mo.add_argument("--dataroot", default=None, help="a nuScenes-format dataset (or --navsim-root)")
    mo.add_argument("--navsim-root", default=None, help="OpenScene data root: score on NAVSIM logs (no detection)")
    mo.add_argument("--maps-root", default=None, help="nuPlan's maps (with --navsim-root: the BEV map and PDM scenes)")
    mo.add_argument("--scene-filter", default=None, help="navsim scene-filter yaml (with --navsim-root)")
    mo.add_argument("--plans-out", default=None,
                    help="also write the plans: .json (tpsdrive.pdm_trajectories/1) or .pkl (token -> 8 x 3 float32)")
    mo.add_argument("--version", default=None,
                    help="dataset version folder (default: the checkpoint's run_config data.version, else v1.0-synthetic)")
    mo.add_argument("--split", required=True, help="split name (devkit split, or one of the dataroot's splits.json)")
    mo.add_argument("--out", required=True, help="result JSON path (written atomically)")
    mo.add_argument("--max-samples", type=_positive_int, default=None, help="score only the first N keyframes (quick runs)")
    mo.add_argument("--workers", type=_positive_int, default=1, help="processes scoring PDM scenes in parallel")
    mo.add_argument("--rules", choices=RULE_PROFILES, default="project",
                    help="PDM rules: project (PDMS and EPDMS) | navsim-v1 (PDMS) | navsim-v2 (EPDMS)")
    mo.add_argument("--pdm-cache", default=None, help="a metric-cache directory for the PDM references (reused by "
                                                      "later runs on the same scenes and rules; eval pdm-cache)")
    mo.add_argument("--tokenizer", default=None, help="default: the tokenizer the checkpoint's run_config names")
    mo.add_argument("--detector", default=None, help="Stage-0 detector dir (default: run_config, else ../stage0)")
    mo.add_argument("--head", default=None, help="head fine-tuned on decoded features (default: run_config's head_dir)")
    mo.add_argument("--planner", action="append", default=[], metavar="KEY=VALUE",
                    help="an inference-time planner setting for this evaluation (e.g. plan_check=bev, residual_scale=0, "
                         "'check_yaw_rates=[-0.1,0.1]'; TPSDrive.set_planner_policy)")
    mo.set_defaults(func=_cmd_eval_model)

    cl = evsub.add_parser("closed-loop", help="drive the built-in world's scenes with a planner (reactive traffic "
                                              "or log replay): driving score, route completion, infractions")
    cl.add_argument("--planner", required=True,
                    help="expert | stop | route | cv | cv_yaw | ego_mlp | pdm_closed | tps_drive (closedloop/evaluate.py)")
    cl.add_argument("--scenarios", default="standard",
                    help="standard | named | all | CASE[,CASE...] (named cases: red_light, yellow_light, "
                         "stopped_vehicle, jaywalker, unprotected_left, cut_in)")
    cl.add_argument("--n-standard", type=_positive_int, default=12, help="scenes in the standard set")
    cl.add_argument("--duration", type=float, default=None, help="seconds of each standard scene (5-60; default 20)")
    cl.add_argument("--mode", default="reactive", help="reactive | log_replay")
    cl.add_argument("--out", required=True)
    cl.add_argument("--workers", type=_positive_int, default=1, help="processes, one scene each")
    cl.add_argument("--dataroot", default=None, help="ego_mlp: the dataset whose training split it is fitted on")
    cl.add_argument("--checkpoint", default=None, help="tps_drive: the Stage-2/3 run dir")
    cl.add_argument("--no-pictures", action="store_true")
    cl.add_argument("--gif", action="store_true", help="also an animated GIF per scene (a frame every 0.5 s)")
    cl.add_argument("--no-pdm", action="store_true", help="skip the PDMS / EPDMS of every plan along the rollout")
    cl.set_defaults(func=_cmd_eval_closed_loop)

    pl = sub.add_parser("plan", help="plan one keyframe with a Stage-2 checkpoint; draw Observation / Thinking / Planning")
    pl.add_argument("--checkpoint", required=True, help="Stage-2 output dir (or its model/ dir)")
    pl.add_argument("--dataroot", required=True)
    pl.add_argument("--split", default=None, help="split name (default: all keyframes)")
    pl.add_argument("--index", type=int, default=0)
    pl.add_argument("--out", required=True, help="PNG path")
    pl.add_argument("--tokenizer", default=None, help="default: the tokenizer the checkpoint's run_config names")
    pl.add_argument("--detector", default=None, help="Stage-0 detector dir (default: run_config, else ../stage0)")
    pl.add_argument("--head", default=None, help="a detection head fine-tuned on decoded features (default: frozen)")
    pl.set_defaults(func=_cmd_plan)

    d = sub.add_parser("demo", help="the full method on the synthetic world (CPU, minutes)")
    d.add_argument("--out", default="runs/demo")
    d.add_argument("--quick", action="store_true",
                   help="a smoke run: 5 scenes and a few steps per stage (demo.QUICK_OVERRIDES; --set wins)")
    common(d)
    d.set_defaults(func=_cmd_demo)
    return p


DEBUG_ENV = "TPSDRIVE_DEBUG"  # set to 1: errors keep their traceback (for bug reports)


def main(argv: list[str] | None = None) -> int:
    """The command line. Exit codes: 0 done, 2 bad input (one line on stderr: the file, key or value and what was
    expected), 130 interrupted (Ctrl-C; a training run resumes from its last checkpoint)."""
    import zipfile

    args = build_parser().parse_args(argv)
    # Bad input surfaces as these types (the project's own errors subclass ValueError / OSError); each message
    # names the file or key. ValueError also covers a bug's error: TPSDRIVE_DEBUG=1 shows its traceback.
    bad_input = (ValueError, OSError, KeyError, zipfile.BadZipFile, EOFError)
    try:
        return args.func(args)
    except KeyboardInterrupt:
        if os.environ.get(DEBUG_ENV):
            raise
        print("tpsdrive: interrupted (a training run resumes from its last checkpoint when run again)",
              file=sys.stderr)
        return 130
    except bad_input as e:
        if os.environ.get(DEBUG_ENV):
            raise
        text = " ".join(str(e).split()) or type(e).__name__
        if isinstance(e, KeyError):
            text = f"missing key {text}"
        print(f"tpsdrive: error: {text}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
