"""Score a trained run's plans with each `planner.policy_smoothing` on val: as sampled, cubic, quadratic.

    .venv/bin/python scripts/score_smoothing.py runs/demo/stage2_ego runs/demo/data [--cache plans.npz]

The run's VLM and planner are untouched: the val keyframes are planned once as sampled (the run's
policy with policy_smoothing "none"; cached in --cache when given), then each smoothing is the same
`polynomial_projection` TPSDrive.plan applies. Prints one JSON line per smoothing: ST-P3 L2 / CR
averages, EPDMS with its sub-scores (scripts/refit_planner.py's Scorer) and PDMS.
"""
import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from tpsdrive.constants import KEYFRAME_DT_S
from tpsdrive.eval.pdm.evaluate import score_scenes
from tpsdrive.planner.smoothing import POLICY_SMOOTHINGS, SMOOTHING_DEGREES, polynomial_projection
from tpsdrive.vlm.inference import TPSDrive, reader_of_run, run_config_of

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refit_planner import Scorer, record_conditions  # noqa: E402


def sampled_plans(run: str, reader) -> dict[str, np.ndarray]:
    """{token: (8, 3)} the run's plans on `reader` before any smoothing."""
    tp = TPSDrive.from_pretrained(f"{run}/model")
    calls, tokens = record_conditions(tp, reader)
    return {t: p.numpy() for (cond, mask, kw), toks in zip(calls, tokens)
            for t, p in zip(toks, tp.model.planner.sample(cond, mask, **kw))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("dataroot")
    ap.add_argument("--split", default="synthetic_val")
    ap.add_argument("--cache", default=None, help="an .npz of the sampled plans: read when it exists, else written")
    args = ap.parse_args()
    reader = reader_of_run(run_config_of(f"{args.run}/model", required=True), args.dataroot, args.split)
    cache = Path(args.cache) if args.cache else None
    if cache is not None and cache.is_file():
        with np.load(cache) as z:
            plans = {k: z[k] for k in z.files}
    else:
        plans = sampled_plans(args.run, reader)
        if cache is not None:
            np.savez(cache, **plans)
    score = Scorer(reader)
    tokens = sorted(plans)
    raw = torch.from_numpy(np.stack([plans[t] for t in tokens]))
    for smoothing in POLICY_SMOOTHINGS:
        out = raw if smoothing == "none" else polynomial_projection(raw, KEYFRAME_DT_S, SMOOTHING_DEGREES[smoothing])
        plans_s = dict(zip(tokens, out.numpy()))
        pdms = score_scenes(score.scenes, plans_s, "v1", refs=score.refs)["pdms"]
        print(json.dumps({"smoothing": smoothing, **score(plans_s)["raw"], "pdms": round(pdms, 4)}), flush=True)


if __name__ == "__main__":
    main()
