"""Re-score a finished demo / learn run with today's scoring path and compare every number with its metrics.json.

    .venv/bin/python scripts/compare_scoring.py RUN_DIR CONFIG [SEED]
    e.g. scripts/compare_scoring.py runs/learn3_s0 configs/learn.yaml 0

Scores the baselines, the TPS-Drive* checkpoint (stage2_ego, with Stage 3's reward column), persistence
and the oracle on the run's val split, and prints per row how many numbers differ from the run's
metrics.json (and the first ten differences). A check that a refactor of the evaluation left its
numbers unchanged; writes RUN_DIR/compare_scoring.json.
"""
import json, sys, tempfile, time
from pathlib import Path
run = Path(sys.argv[1])
from tpsdrive.config import load_config
from tpsdrive.data.datasets import make_reader
from tpsdrive.eval.baseline_tables import run_baselines
from tpsdrive.eval.forecasting import OracleAgent, PersistenceAgent
from tpsdrive.eval.score import Scorer
from tpsdrive.rl.scene_rewards import reward_metric
from tpsdrive.vlm.inference import TPSDrive
old = json.load(open(run / "metrics.json"))["rows"]
cfg = load_config(sys.argv[2], [f"data.seed={sys.argv[3] if len(sys.argv) > 3 else 0}", f"data.dataroot={run / 'data'}"])
out = {}
def flat(d, p=""):
    if isinstance(d, dict):
        for k, v in d.items():
            yield from flat(v, f"{p}.{k}" if p else k)
    elif isinstance(d, (int, float)) and not isinstance(d, bool):
        yield p, float(d)
def compare(key, new):
    o = dict(flat(old[key])); n = dict(flat(new))
    common = sorted(set(o) & set(n))
    diffs = [(k, o[k], n[k]) for k in common if o[k] != n[k]]
    print(f"{key}: {len(common)} numbers compared, {len(diffs)} differ; missing in new: {sorted(set(o) - set(n))}", flush=True)
    for d in diffs[:10]:
        print("   ", d, flush=True)
    out[key] = {"compared": len(common), "differ": diffs}
t0 = time.time()
with tempfile.TemporaryDirectory() as tmp:
    base = run_baselines(lambda root, split: make_reader(cfg, root, split), str(run / "data"), Path(tmp) / "b",
                         cfg.data.train_split, cfg.data.val_split, workers=2)
    keys = {"Constant velocity": "constant_velocity", "Constant velocity + yaw rate": "constant_velocity_yaw_rate",
            "Ego status MLP": "ego_status_mlp", "Human (expert)": "expert"}
    for r in base["rows"]:
        compare(keys[r["name"]], {"stp3": r["stp3"], "uniad": r["uniad"], "pdms": r["v1"]["pdms"], "epdms": r["v2"]["epdms"]})
    print(f"baselines {time.time() - t0:.0f} s", flush=True)
    planner = TPSDrive.from_pretrained(run / "stage2_ego")
    val = planner.make_reader(run / "data", cfg.data.val_split)
    scorer = Scorer(val, batch_size=16, workers=2)
    compare("tps_drive_ego", scorer.score(planner, Path(tmp) / "t", extra=[reward_metric(cfg.stage3.reward)]))
    print(f"+ tps_drive_ego {time.time() - t0:.0f} s", flush=True)
    planner = TPSDrive.from_pretrained(run / "stage2")
    val = planner.make_reader(run / "data", cfg.data.val_split)
    scorer = Scorer(val, batch_size=16, workers=2)
    compare("persistence", scorer.score(PersistenceAgent(planner), Path(tmp) / "p"))
    compare("oracle_future_codes", scorer.score(OracleAgent(planner, val), Path(tmp) / "o"))
    print(f"+ forecasts {time.time() - t0:.0f} s", flush=True)
json.dump(out, open(run / "compare_scoring.json", "w"), indent=1)
