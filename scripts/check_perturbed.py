"""Score the BEV plan check with perturbed candidates on the plans scripts/check_plans.py saved (no model run).

    .venv/bin/python scripts/check_perturbed.py CAND_DIR RUN DATA '[{"preferred": 0, "scales": [0, 0.25],
        "yaw_rates": [-0.1, 0.1], "paces": [0.75]}, ...]'

Per keyframe the candidates are the saved plans at the spec's residual scales and, for each, its perturbations
(planner/bev_check.py `perturbed`); the pick is the candidate of least check cost and, among those, the least mean
displacement from the plan at the preferred scale (`choose`; "waypoint_headings": true gives the perturbed plans
headings from their waypoints, as policy_heading "waypoints" does). One JSON line per spec (refit_planner's Scorer,
"raw"). "baseline": "cv" checks constant velocity's plan instead (the same check, perturbations and pick: how much
of a gain is the check's).
"""
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refit_planner import Scorer  # noqa: E402

from tpsdrive.eval.baselines import ConstantVelocityAgent  # noqa: E402
from tpsdrive.eval.planning import heading_from_waypoints  # noqa: E402
from tpsdrive.eval.score import gt_reader  # noqa: E402
from tpsdrive.planner.bev_check import choose  # noqa: E402
from tpsdrive.vlm.inference import reader_of_run, run_config_of  # noqa: E402


def main() -> None:
    cand, run, dataroot, specs = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], json.loads(sys.argv[4])
    z = np.load(cand / "candidates.npz")
    scales = [float(s) for s in z["scales"]]
    tokens = list(z["tokens"])
    val = reader_of_run(run_config_of(str(run / "model")), dataroot, "synthetic_val")
    bevs = {}
    for k in range(len(val)):
        sample, _ = val[k]
        bevs[sample.token] = sample.bev[:22].astype(np.float16)  # the current frame's raster channels (CHANNELS)
    score = Scorer(val)
    grid = val.bev_source.grid
    gt_val = gt_reader(val)
    cv = {o.token: o.trajectory for o in ConstantVelocityAgent().plan([gt_val[i][0] for i in range(len(gt_val))])}
    for spec in specs:
        pref = scales.index(float(spec["preferred"]))
        use = [scales.index(float(s)) for s in spec.get("scales", [spec["preferred"]])]
        headings = heading_from_waypoints if spec.get("waypoint_headings") else None
        chosen, moved = {}, 0
        for n, tok in enumerate(tokens):
            order = [pref] + [i for i in use if i != pref]  # the preferred plan first
            base = cv[tok][None] if spec.get("baseline") == "cv" else z["plans"][order, n]
            plan, was_moved = choose(base, bevs[tok], grid, tuple(spec.get("yaw_rates", ())),
                                     tuple(spec.get("paces", ())), headings,
                                     collision_horizon_s=spec.get("collision_horizon_s"))
            chosen[tok], moved = plan, moved + was_moved
        print(json.dumps({"row": "perturbed", **spec, "moved": moved / len(tokens), **score(chosen)}), flush=True)


if __name__ == "__main__":
    main()
