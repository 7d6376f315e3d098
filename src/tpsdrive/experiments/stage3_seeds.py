"""Stage 3 against the Stage-2 checkpoint it starts from, over several Stage-3 seeds (issue 6).

    tpsdrive experiment stage3 --config configs/learn.yaml --sft runs/learn2/stage2_ego --out DIR [--seeds 0 1 2]

The Stage-2 model is scored once (the deterministic policy: greedy world tokens, DDIM with
fixed per-sample noise, so a second scoring gives the same numbers); every seed then runs
`train_grpo` from that checkpoint with `stage3.seed = seed` (its rollouts, data order and
per-step randomness) and is scored the same way. The question is the issue's: does Stage 3
raise the mean reward, lower L2 and CR (ST-P3 Avg) and keep EPDMS, on the mean over the seeds?
What varies here is Stage 3 alone; `tpsdrive experiment ablation` also re-seeds everything
upstream (Stage 0, 1 and 2), a costlier question.

`DIR/results.json`:

    {"stage2": {metric: value}, "stage3": {metric: {"mean", "std", "per_seed"}}, "seeds",
     "better": {metric: bool}, "n_val_keyframes", "cr_step_percent", "runtime_s", "config"}

metrics: nds, l2, cr, epdms, reward. "better" compares the Stage-3 mean with Stage 2 in the
direction each metric improves (reward / NDS / EPDMS up, L2 / CR down; EPDMS counts as kept
when equal). `DIR/table.md` is the markdown table with every seed. Resumable: a seed's
training resumes from `DIR/seed<k>/checkpoint-last`, and a scored model keeps its
`score.json` (delete it to re-score).
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

from ..config import ConfigError, TPSDriveConfig, to_dict
from ..training.stage2_sft import MODEL_DIR
from .method_ablation import METRICS, _score, cached_score, summarise

HIGHER_IS_BETTER = {"nds": True, "l2": False, "cr": False, "epdms": True, "reward": True}

__all__ = ["HIGHER_IS_BETTER", "markdown_table", "run_stage3_seeds"]


def _better(metric: str, new: float, old: float) -> bool:
    if metric == "epdms":
        return new >= old
    return new > old if HIGHER_IS_BETTER[metric] else new < old


def markdown_table(result: dict) -> str:
    head = "| Model | seeds | future NDS | L2 ST-P3 Avg (m) | CR ST-P3 Avg (%) | EPDMS | mean reward |"
    lines = [head, "|:---|---:|---:|---:|---:|---:|---:|"]
    s2, s3 = result["stage2"], result["stage3"]
    lines.append("| Stage 2 (SFT) | - | " + " | ".join(f"{s2[m]:.3f}" for m in METRICS) + " |")
    lines.append(f"| + Stage 3 (GRPO) | {len(result['seeds'])} | "
                 + " | ".join(f"{s3[m]['mean']:.3f} ± {s3[m]['std']:.3f}" for m in METRICS) + " |")
    lines.append("")
    for k, seed in enumerate(result["seeds"]):
        lines.append(f"- seed {seed}: " + ", ".join(f"{m} {s3[m]['per_seed'][k]:.3f}" for m in METRICS))
    lines.append("- Stage 3 better than Stage 2 on the mean: "
                 + ", ".join(f"{m} {'yes' if v else 'no'}" for m, v in result["better"].items()))
    return "\n".join(lines) + "\n"


def run_stage3_seeds(cfg: TPSDriveConfig, sft_dir: str | Path, out: str | Path, seeds: tuple[int, ...] = (0, 1, 2),
                     dataroot: str | Path | None = None, progress: bool = True) -> dict:
    """Score the Stage-2 checkpoint, train + score Stage 3 per seed; writes results.json and table.md."""
    from ..data.datasets import make_reader
    from ..training.stage2_sft import DATAROOT_READ, RUN_CONFIG
    from ..training.stage3_grpo import train_grpo
    from ..vlm.inference import TPSDrive

    t0 = time.perf_counter()
    sft_dir, out = Path(sft_dir), Path(out)
    if not seeds:
        raise ValueError("run_stage3_seeds: no seeds")
    if not (sft_dir / RUN_CONFIG).is_file():
        raise FileNotFoundError(f"{sft_dir}: no Stage-2 run ({sft_dir / RUN_CONFIG} is missing)")
    rc2 = json.loads((sft_dir / RUN_CONFIG).read_text())
    root = dataroot or cfg.data.dataroot or rc2.get(DATAROOT_READ) or rc2["data"]["dataroot"]
    if not root:
        raise ConfigError(f"{sft_dir}: its run names no dataroot; pass --dataroot (or set data.dataroot)")
    train_reader = make_reader(cfg, root, cfg.data.train_split)
    first = TPSDrive.from_pretrained(sft_dir)
    val = first.make_reader(root, cfg.data.val_split)
    reward_cfg = cfg.stage3.reward
    stage2 = cached_score(out / "stage2_eval", lambda: _score(first, val, out / "stage2_eval", reward_cfg),
                          source=Path(sft_dir) / MODEL_DIR)
    per_seed = []
    for seed in seeds:
        print(f"[stage3] seed {seed}")
        scfg = dataclasses.replace(cfg, stage3=dataclasses.replace(cfg.stage3, seed=seed))
        run = out / f"seed{seed}"
        train_grpo(scfg, train_reader, sft_dir, run, progress=progress)
        per_seed.append(cached_score(run / "eval", lambda: _score(TPSDrive.from_pretrained(run), val, run / "eval",
                                                                   reward_cfg), source=run / MODEL_DIR))
    stage3 = {m: summarise([s[m] for s in per_seed]) for m in METRICS}
    n = stage2["n_keyframes"]
    result = {"stage2": {m: stage2[m] for m in METRICS}, "stage3": stage3, "seeds": list(seeds),
              "better": {m: _better(m, stage3[m]["mean"], stage2[m]) for m in METRICS},
              "n_val_keyframes": n, "cr_step_percent": 100.0 / n, "runtime_s": time.perf_counter() - t0,
              "sft_dir": str(sft_dir.resolve()), "config": to_dict(cfg)}
    out.mkdir(parents=True, exist_ok=True)
    (out / "results.json").write_text(json.dumps(result, indent=1, default=float))
    (out / "table.md").write_text(markdown_table(result) + f"\nval: {n} keyframes; runtime {result['runtime_s']:.0f} s\n")
    return result
