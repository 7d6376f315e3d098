"""Candidate plans at several residual scales, checked against the BEV at t (planner/bev_check.py), scored on val.

    .venv/bin/python scripts/check_plans.py RUN DATA OUT_DIR '{"refit": {"prior": "condition"}, "planner": {...},
        "scales": [0, 0.25, 0.5, 0.75, 1]}'

RUN is a Stage-2 variant directory (runs/learn/stage2), DATA its dataroot. "refit" (optional): a variant of
scripts/refit_planner.py to fit first (else the run's own planner); "planner": PlannerConfig fields set after it
(e.g. "policy_heading"). Each scale s gives every val keyframe one candidate (the prior + s x the denoised
residual, with the policy's smoothing and headings); the check marks each candidate off road / colliding on
the keyframe's BEV. Printed, one JSON line per scale (ST-P3 L2 / CR, EPDMS and its sub-scores, as refit_planner's
Scorer, and the fractions the check marks); the pick among them and their perturbations is scored by
scripts/check_perturbed.py on the saved candidates. OUT_DIR/candidates.npz keeps tokens (N,), scales (S,),
plans (S, N, 8, 3), off_road and collides (S, N).
"""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refit_planner import Scorer, planner_plans, record_conditions, refit, training_samples  # noqa: E402

from tpsdrive.planner.bev_check import plan_violations  # noqa: E402
from tpsdrive.vlm.inference import TPSDrive, reader_of_run, run_config_of  # noqa: E402


def main() -> None:
    run, dataroot, out = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    spec = json.loads(sys.argv[4])
    scales = [float(s) for s in spec.get("scales", [0.0, 0.25, 0.5, 0.75, 1.0])]
    out.mkdir(parents=True, exist_ok=True)
    tp = TPSDrive.from_pretrained(run / "model")
    model = tp.model
    rc = run_config_of(str(run / "model"))
    val = reader_of_run(rc, dataroot, "synthetic_val")
    calls, tokens = record_conditions(tp, val)
    if spec.get("refit") is not None:
        refit(model, run, training_samples(model, run), spec["refit"])
    fitted = dataclasses.replace(model.planner.config, **spec.get("planner", {}))
    order = [t for toks in tokens for t in toks]
    plans = []
    for s in scales:
        model.planner.config = dataclasses.replace(fitted, residual_scale=s)
        by_token = planner_plans(model.planner, calls, tokens)
        plans.append(np.stack([by_token[t] for t in order]))
    plans = np.stack(plans)  # (S, N, 8, 3)
    index = {t: i for i, t in enumerate(order)}
    off_road = np.zeros(plans.shape[:2], dtype=bool)
    collides = np.zeros(plans.shape[:2], dtype=bool)
    grid = val.bev_source.grid
    for k in range(len(val)):
        sample, _ = val[k]
        n = index[sample.token]
        off_road[:, n], collides[:, n] = plan_violations(plans[:, n], sample.bev, grid)
    np.savez(out / "candidates.npz", tokens=np.array(order), scales=np.array(scales), plans=plans,
             off_road=off_road, collides=collides)
    score = Scorer(val)
    for i, s in enumerate(scales):
        print(json.dumps({"row": "scale", "scale": s, "off_road": float(off_road[i].mean()),
                          "collides": float(collides[i].mean()), **score(dict(zip(order, plans[i])))}), flush=True)


if __name__ == "__main__":
    main()
