"""Does Stage 3 improve the policy on the prompts it trains on? (a `stage3.max_prompts` run)

    .venv/bin/python scripts/stage3_on_prompts.py STAGE2_RUN STAGE3_RUN [dataroot]

A Stage-3 run with stage3.max_prompts = batch_size sees the same prompts every round. This
prints (1) the rollouts' mean reward per round from the run's scalars.jsonl, and (2) the
deterministic policy (greedy world tokens, DDIM with fixed noise: the evaluation's policy) of
the Stage-2 model and of the refined model on those prompts, reward terms per prompt. If the
objective works, the refined model scores higher on its own training prompts; whether that
carries to synthetic_val is `experiment stage3`'s question.
"""
import glob
import json
import sys
from pathlib import Path

import numpy as np
import torch

from tpsdrive.config import Stage3Config, build
from tpsdrive.data.sft_dataset import SFTSamples
from tpsdrive.rl.rewards import reward
from tpsdrive.training.stage2_sft import DATAROOT_READ
from tpsdrive.training.stage3_grpo import prompt_subset
from tpsdrive.vlm.inference import TPSDrive

torch.set_num_threads(1)
stage2, stage3 = Path(sys.argv[1]), Path(sys.argv[2])
rc3 = json.loads((stage3 / "run_config.json").read_text())
s3 = build(Stage3Config, rc3["stage3"], "stage3")
if not s3.max_prompts:
    sys.exit(f"{stage3}: stage3.max_prompts is 0 (every prompt): nothing fixed to compare on")
samples = SFTSamples.load(sorted(glob.glob(str(stage2 / "sft_cache" / "*.safetensors")))[0])
idx = prompt_subset(len(samples), s3)
print(f"prompts {idx.tolist()} ({', '.join(samples.tokens[i] for i in idx)})")

print("round  rollouts' mean reward  r_l2   KL     clip")
for line in (stage3 / "scalars.jsonl").read_text().splitlines():
    d = json.loads(line)
    if (d["step"] - 1) % s3.inner_epochs == 0:  # a round's first step: its rollouts' statistics
        print(f"{(d['step'] - 1) // s3.inner_epochs:5d}  {d['reward_mean']:21.3f}  {d['r_l2']:5.3f}  "
              f"{d['kl']:.4f} {d['clip_fraction']:.3f}")

rc2 = json.loads((stage2 / "run_config.json").read_text())
dataroot = sys.argv[3] if len(sys.argv) > 3 else rc2.get(DATAROOT_READ) or rc3["data"]["dataroot"]
if not dataroot:
    sys.exit(f"{stage2}: its run names no dataroot; pass it as the third argument")
gt = torch.from_numpy(samples.trajectory[idx]).float()
valid = torch.from_numpy(samples.trajectory_valid[idx])
for name, run in (("Stage 2", stage2), ("Stage 3", stage3)):
    planner = TPSDrive.from_pretrained(run)
    reader = planner.make_reader(dataroot, rc3["data"]["train_split"])
    outs = planner.plan([reader[int(samples.reader_index[i])][0] for i in idx])
    plans = torch.from_numpy(np.stack([o.trajectory for o in outs])).float()
    total, terms = reward(plans, gt, valid, s3.reward)
    print(f"{name}: deterministic reward per prompt {[round(float(x), 3) for x in total]}, mean {float(total.mean()):.3f}; "
          f"L2 {[round(float(x), 3) for x in terms['l2']]}")
