"""Refit only the diffusion planner of a Stage-2 run under other planner settings, and score each on val.

    .venv/bin/python scripts/refit_planner.py runs/demo/stage2_ego runs/demo/data \
        '[{"prior": "ego_mlp", "steps": 300}, {"prior": "cv_yaw_rate", "steps": 300, "warm": false}]'

The VLM is untouched: the val keyframes are planned once with the run's model (`TPSDrive.plan`),
the condition every planner call received (f_t, ego, command, segments) is recorded, and each
variant's planner is sampled on those same conditions. A variant is a JSON object:
- PlannerConfig fields (e.g. "prior", "world_pool") replace the run's planner config;
- PlannerFitConfig fields (e.g. "steps", "batch_size", "seed", "max_conditions") set the fit; the
  defaults are the run's own `stage2.planner_fit` (run_config.json), so a variant that names only
  a planner field is fitted as the run was (same conditions, steps and seed). (Before this default,
  a variant that did not name "max_conditions" got PlannerFitConfig's 0: every training keyframe,
  decoded again, where the learn preset fits on 512);
- "warm": true (default) starts from the run's SFT-phase planner weights (those that match),
  false from the fresh initialisation;
- "scales": residual scales s (PlannerConfig.residual_scale) whose plans are also scored, from the same fit
  (one row "scaled" each; the denoiser learns the full residual, s only shrinks it at sampling);
- "cache_dir": a directory that keeps the variant's decoded conditions (read from there when it
  holds them, else from the run's cache; e.g. all training keyframes with "max_conditions": 0).
The planner's normaliser and prior are fitted on the run's training samples (`sft_cache`) and the
fit trains on the run's cached decoded conditions (`planner_fit/conditions.safetensors`), as
`tpsdrive train sft` does. Printed per row (and per baseline): ST-P3 L2 / CR averages and EPDMS
with its sub-scores, for the plans as made ("raw") and with each pose's heading recomputed from
the waypoints ("wp_heading", how the baselines get theirs). One JSON line per variant.
"""
import dataclasses
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

from tpsdrive.constants import KEYFRAME_DT_S
from tpsdrive.data.sft_dataset import SFTDataset, SFTSamples
from tpsdrive.eval.baseline_tables import baseline_agents
from tpsdrive.eval.pdm.evaluate import PDMEvalConfig, references, score_scenes
from tpsdrive.eval.pdm.export import export_scenes
from tpsdrive.eval.planning import build_planning_npz
from tpsdrive.eval.planning import score as planning_score
from tpsdrive.eval.score import gt_reader
from tpsdrive.planner import DiffusionPlanner
from tpsdrive.planner.smoothing import SMOOTHING_DEGREES, polynomial_projection
from tpsdrive.training.configuration import PlannerFitConfig
from tpsdrive.training.planner_fit import fit_planner
from tpsdrive.vlm.inference import TPSDrive, policy_headings, reader_of_run, run_config_of
from tpsdrive.vlm.motion_inputs import with_motion_source



def record_conditions(tp: TPSDrive, reader, batch: int = 16) -> tuple[list, list]:
    """Plan every val keyframe once; -> ([(cond, mask, kwargs) per planner call], [tokens per call])."""
    calls, tokens = [], []
    original = tp.model.planner.sample_scales  # what TPSDrive.plan calls

    def capture(scales, cond, mask, **kw):
        calls.append((cond.clone(), mask.clone(), {k: v.clone() if torch.is_tensor(v) else v for k, v in kw.items()}))
        return original(scales, cond, mask, **kw)

    tp.model.planner.sample_scales = capture
    try:
        for b in range(0, len(reader), batch):
            items = [reader[i] for i in range(b, min(len(reader), b + batch))]
            tp.plan([s for s, _ in items], future_poses=[t.future_ego_pose for _, t in items])
            tokens.append([s.token for s, _ in items])
    finally:
        del tp.model.planner.sample_scales
    if len(calls) != len(tokens):
        raise SystemExit(f"recorded {len(calls)} planner calls for {len(tokens)} batches: TPSDrive.plan no longer "
                         "plans through planner.sample_scales")
    return calls, tokens


def planner_plans(planner, calls: list, tokens: list) -> dict:
    """{token: (8, 3)}: the plans TPSDrive.plan would return with `planner` on the recorded calls (its
    policy_smoothing and policy_heading applied)."""
    smoothing = planner.config.policy_smoothing
    out = {}
    for (cond, mask, kw), toks in zip(calls, tokens):
        traj = planner.sample(cond, mask, **kw)
        if smoothing != "none":
            traj = polynomial_projection(traj, KEYFRAME_DT_S, SMOOTHING_DEGREES[smoothing])
        traj = policy_headings(traj, planner.config.policy_heading)
        out.update({t: p.numpy() for t, p in zip(toks, traj)})
    return out


class Scorer:
    """ST-P3 L2 / CR and NAVSIM v2 EPDMS of plans {sample token: (8, 3) poses} on one val split."""

    def __init__(self, reader) -> None:
        gt = gt_reader(reader)
        self.scenes = list(export_scenes(reader.dataroot, reader.split, version=reader.version, reader=gt))
        self.refs = references(self.scenes, PDMEvalConfig(), 1)
        self.inputs = build_planning_npz(gt, None)
        self.order = list(gt.sample_tokens)

    def one(self, plans: dict) -> dict:
        r = score_scenes(self.scenes, plans, "v2", refs=self.refs)
        pred = np.stack([plans[t][:6, :2] for t in self.order])
        s = planning_score(dataclasses.replace(self.inputs, pred=pred), "stp3")
        return {"L2": round(float(s["L2"]["avg"]), 4), "CR": round(float(s["CR"]["avg"]), 4),
                "epdms": round(r["epdms"], 4), "sub": {k: round(v, 3) for k, v in r["subscores"].items()}}

    def __call__(self, plans: dict) -> dict:
        wp = {k: policy_headings(torch.from_numpy(v)[None], "waypoints")[0].numpy() for k, v in plans.items()}
        return {"raw": self.one(plans), "wp_heading": self.one(wp)}


def refit(model, run: Path, samples: SFTSamples, variant: dict) -> dict:
    """Replace `model.planner` by a planner with `variant`'s PlannerConfig fields, fitted as the run's
    `stage2.planner_fit` with `variant`'s PlannerFitConfig fields (module docstring); -> the variant's
    remaining keys ("scales")."""
    run_fit = run_config_of(str(run / "model"))["planner_fit"]
    sft = load_file(str(run / "checkpoint-last/model.safetensors"))
    sft_planner = {k[len("planner."):]: v for k, v in sft.items() if k.startswith("planner.")}
    base = model.planner.config
    fit_kw = dict(variant)
    planner_kw = {k: fit_kw.pop(k) for k in list(fit_kw) if k in base.__dataclass_fields__}
    warm = fit_kw.pop("warm", True)
    cache_dir = fit_kw.pop("cache_dir", None)  # a directory that keeps this variant's conditions for reuse
    rest = {"scales": fit_kw.pop("scales", [])}
    torch.manual_seed(0)
    model.planner = DiffusionPlanner(dataclasses.replace(base, **planner_kw))
    if warm:  # the weights whose shapes still match (a new prior's have none in the SFT checkpoint)
        own = model.planner.state_dict()
        model.planner.load_state_dict({k: v for k, v in sft_planner.items()
                                       if k in own and own[k].shape == v.shape}, strict=False)
    model.fit_planner_normalizer(torch.from_numpy(samples.trajectory), torch.from_numpy(samples.kinematics),
                                 torch.from_numpy(samples.command), torch.from_numpy(samples.trajectory_valid))
    cfg = PlannerFitConfig(**{**run_fit, "log_every": 1000, **fit_kw})
    with tempfile.TemporaryDirectory() as tmp:
        for name in ("conditions.safetensors", "conditions.json"):
            src = Path(cache_dir) / name if cache_dir and (Path(cache_dir) / name).is_file() else run / "planner_fit" / name
            shutil.copy(src, Path(tmp) / name)
        fit_planner(model, SFTDataset(samples, model.builder, None), cfg, tmp, progress=False, resume=False)
        if cache_dir:
            Path(cache_dir).mkdir(parents=True, exist_ok=True)
            for name in ("conditions.safetensors", "conditions.json"):
                shutil.copy(Path(tmp) / name, Path(cache_dir) / name)
    model.planner.eval().requires_grad_(False)
    return rest


def training_samples(model, run: Path) -> SFTSamples:
    """The run's cached training samples (`sft_cache`), with the model's motion values."""
    samples = SFTSamples.load(next((run / "sft_cache").glob("*.safetensors")))
    if model.config.motion_inputs:  # the model's motion values (the cache holds the planes)
        samples = with_motion_source(samples, model.config.motion_source)
    return samples


def main() -> None:
    run, dataroot, variants = Path(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
    tp = TPSDrive.from_pretrained(run / "model")
    model = tp.model
    rc = run_config_of(str(run / "model"))
    run_fit = rc.get("planner_fit")
    if not isinstance(run_fit, dict):
        raise SystemExit(f"{run}/run_config.json has no planner_fit: the run fitted no planner on cached conditions")
    val_reader = reader_of_run(rc, dataroot, "synthetic_val")
    calls, tokens = record_conditions(tp, val_reader)
    score = Scorer(val_reader)

    gt_val = gt_reader(val_reader)
    items = [gt_val[i] for i in range(len(gt_val))]
    samples_val, targets_val = [s for s, _ in items], [t for _, t in items]
    for agent in baseline_agents(reader_of_run(rc, dataroot, "synthetic_train")):
        outs = agent.plan(samples_val, targets_val) if agent.requires_targets else agent.plan(samples_val)
        print(json.dumps({"row": agent.name, **score({o.token: o.trajectory for o in outs})}), flush=True)
    print(json.dumps({"row": "as trained", **score(planner_plans(model.planner, calls, tokens))}), flush=True)
    samples = training_samples(model, run)
    for variant in variants:
        planner_kw = {k: v for k, v in variant.items() if k in model.planner.config.__dataclass_fields__}
        t0 = time.time()
        scales = refit(model, run, samples, variant)["scales"]
        plans = planner_plans(model.planner, calls, tokens)
        row = {"row": "refit", **variant, **score(plans), "fit_s": round(time.time() - t0)}
        if model.planner.config.policy_smoothing == "none":  # the same plans with the cubic projection
            tokens_all = sorted(plans)
            cubic = polynomial_projection(torch.from_numpy(np.stack([plans[t] for t in tokens_all])), KEYFRAME_DT_S, 3)
            row["cubic"] = score(dict(zip(tokens_all, cubic.numpy())))["raw"]
        if planner_kw.get("prior") in ("ego_mlp", "condition"):  # the learned prior's own plans
            prior = {t: p.numpy() for (cond, mask, kw), toks in zip(calls, tokens)
                     for t, p in zip(toks, model.planner.prior(kw.get("ego"), torch.device("cpu"), kw.get("command"),
                                                               cond, mask, kw.get("segments")))}
            row["prior_alone"] = score(prior)
        print(json.dumps(row), flush=True)
        fitted = model.planner.config
        for s in scales:  # the same fit, its residual shrunk at sampling
            model.planner.config = dataclasses.replace(fitted, residual_scale=float(s))
            print(json.dumps({"row": "scaled", **variant, "residual_scale": s, **score(planner_plans(model.planner, calls, tokens))}),
                  flush=True)
        model.planner.config = fitted


if __name__ == "__main__":
    main()
