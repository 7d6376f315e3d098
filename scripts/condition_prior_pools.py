"""Score the "condition" planner prior alone (no denoiser) under each `prior_pool`, on a Stage-2 run's val split.

    .venv/bin/python scripts/condition_prior_pools.py runs/canbus_s0/stage2 runs/learn_s0/data runs/pools_s0

The val keyframes are planned once with the run's model and the condition of every planner call is kept
(`OUT/val_calls.pt`, reused when present; refit_planner.py's `record_conditions`); the ridge prior is fitted in
closed form on the run's cached training conditions (`planner_fit/conditions.safetensors`, as `train sft` fits it)
reading the mean of the scene / action states, the mean of the world states, or both, and its plans are scored as
made and projected onto the cubic (the preset's `policy_smoothing`). Prints one line per row: ST-P3 L2 / CR Avg,
EPDMS (and with waypoint headings) and EPDMS's sub-scores. The world mean alone is a diagnostic row, not a
`prior_pool` value.
"""
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from refit_planner import Scorer, record_conditions  # noqa: E402

from tpsdrive.constants import KEYFRAME_DT_S  # noqa: E402
from tpsdrive.data.sft_dataset import SFTSamples  # noqa: E402
from tpsdrive.keys import COND, COND_CACHE_MASK  # noqa: E402
from tpsdrive.planner.diffusion import SEGMENT_WORLD  # noqa: E402
from tpsdrive.planner.prior import ConditionPrior, pool_condition  # noqa: E402
from tpsdrive.planner.smoothing import polynomial_projection  # noqa: E402
from tpsdrive.training.planner_fit import condition_subset  # noqa: E402
from tpsdrive.vlm.inference import TPSDrive, reader_of_run, run_config_of  # noqa: E402

POOLS = {"scene_action": ("sa",), "world mean (diagnostic)": ("world",), "scene_action_world": ("sa", "world")}


def pools(cond: torch.Tensor, mask: torch.Tensor, segments: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, S, D), (B, S), (B, S) -> {"sa": (B, D) mean scene / action state, "world": (B, D) mean world state}."""
    world = segments == SEGMENT_WORLD
    return {"sa": pool_condition(cond, mask.bool() & ~world), "world": pool_condition(cond, mask.bool() & world)}


def main() -> None:
    run, dataroot, out = Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3])
    out.mkdir(parents=True, exist_ok=True)
    tp = TPSDrive.from_pretrained(run / "model")
    rc = run_config_of(str(run / "model"))
    val_reader = reader_of_run(rc, dataroot, "synthetic_val")
    if (out / "val_calls.pt").is_file():
        calls, tokens = torch.load(out / "val_calls.pt")
    else:
        calls, tokens = record_conditions(tp, val_reader)
        torch.save((calls, tokens), out / "val_calls.pt")
    score = Scorer(val_reader)
    cache = load_file(str(run / "planner_fit/conditions.safetensors"))
    mask = cache[COND_CACHE_MASK].bool()
    samples = SFTSamples.load(next((run / "sft_cache").glob("*.safetensors")))
    samples = samples.subset(condition_subset(len(samples), int(rc["planner_fit"]["max_conditions"])))
    train = pools(cache[COND], mask, tp.model.condition_segments(mask))
    val = [(pools(c, m, kw["segments"]), kw.get("command"), toks) for (c, m, kw), toks in zip(calls, tokens)]
    command = torch.from_numpy(samples.command).long()
    for name, feats in POOLS.items():
        x = torch.cat([train[k] for k in feats], -1)
        prior = ConditionPrior(x.shape[1], tp.model.planner.config.num_commands, tp.model.planner.config.horizon)
        record = prior.fit(x, command, torch.from_numpy(samples.trajectory).float(),
                           torch.from_numpy(samples.trajectory_valid))
        plans = {t: p.numpy() for p_val, c, toks in val
                 for t, p in zip(toks, prior(torch.cat([p_val[k] for k in feats], -1), c))}
        keys = sorted(plans)
        cubic = polynomial_projection(torch.from_numpy(np.stack([plans[k] for k in keys])), KEYFRAME_DT_S, 3)
        for label, p in ((name, plans), (f"{name} + cubic", dict(zip(keys, cubic.numpy())))):
            r = score(p)
            print(f"{label:34s} lambda {record['lambda']:<6} L2 {r['raw']['L2']:.3f} CR {r['raw']['CR']:.3f} "
                  f"EPDMS {r['raw']['epdms']:.4f} (waypoint headings {r['wp_heading']['epdms']:.4f}) "
                  + " ".join(f"{k}={v}" for k, v in r["raw"]["sub"].items()), flush=True)


if __name__ == "__main__":
    main()
