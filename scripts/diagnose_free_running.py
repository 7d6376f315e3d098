"""Why the free-running forecast loses to persistence: three checks on a Stage-2 run's val keyframes.

    .venv/bin/python scripts/diagnose_free_running.py runs/learn3/stage2_ego configs/learn.yaml [n]

1. consistency: greedy-decode n keyframes with `TPSDrive.plan`, rebuild each decoded sequence
   and run it teacher-forced; the argmax at every world position must equal the decoded code
   (a decoder / position / cache bug would break it).
2. free running: per decoded keyframe, exact-code accuracy against the true future codes,
   persistence's, the number of distinct codes decoded vs true, and the share of the most
   frequent training code.
3. what the forecast reads: teacher-forced argmax accuracy with the world INPUTS replaced by
   the truth, by the current codes (the persistence prefix) and by one constant code. A model
   that forecasts from the current map keeps its accuracy without the true prefix.

Run scripts/diagnose_world_tokens.py first: it writes the val codes cache (<run>/sft_cache_val).
The README's "Does it learn?" quotes this script's output.
"""
import glob
import json
import sys

import numpy as np
import torch

from tpsdrive.config import load_config
from tpsdrive.vlm.motion_inputs import with_motion_source
from tpsdrive.data.sft_dataset import SFTDataset, SFTSamples
from tpsdrive.vlm.inference import TPSDrive

torch.set_num_threads(1)
run, cfg_path = sys.argv[1], sys.argv[2]
n = int(sys.argv[3]) if len(sys.argv) > 3 else 8
planner = TPSDrive.from_pretrained(run)
model = planner.model
vocab = model.backbone.vocab
samples = SFTSamples.load(sorted(glob.glob(f"{run}/sft_cache_val/*.safetensors"))[0])
if model.config.motion_inputs:  # the model's motion values (the cache holds the planes)
    samples = with_motion_source(samples, model.config.motion_source)
rc = json.load(open(f"{run}/run_config.json"))
val = planner.make_reader(rc["data"]["dataroot"] or f"{run}/../data", load_config(cfg_path).data.val_split)
idx = np.linspace(0, len(samples) - 1, n).astype(int)
future = samples.future_codes[:, 0].reshape(len(samples), -1)  # (M, N) true future primary codes
current = samples.current_codes.reshape(len(samples), -1)  # (M, N)
frequent = int(np.bincount(future.reshape(-1)).argmax())


def world_argmax(ids: torch.Tensor, batch: dict) -> np.ndarray:
    """(B, T) input ids -> (B, N) teacher-forced argmax codes at the batch's world positions."""
    return model.world_argmax(batch, input_ids=ids).numpy()


# 1 + 2: greedy decode, consistency, free-running accuracy
sample_list = [val[int(samples.reader_index[j])][0] for j in idx]
outs = planner.plan(sample_list)
rows = []
for j, s, o in zip(idx, sample_list, outs):
    decoded = o.world_codes[0].reshape(-1)
    seq = model.builder.build(None, torch.as_tensor(o.current_codes[0]), s.command, s.kinematics, o.scene_text,
                              torch.as_tensor(decoded))
    batch = model.builder.collate([seq])
    consistent = float((world_argmax(batch["input_ids"], batch)[0] == decoded).mean())
    rows.append({"consistent": consistent, "acc": float((decoded == future[j]).mean()),
                 "persistence_acc": float((current[j] == future[j]).mean()),
                 "distinct_decoded": int(len(set(decoded.tolist()))), "distinct_true": int(len(set(future[j].tolist()))),
                 "frequent_share_decoded": float((decoded == frequent).mean()),
                 "frequent_share_true": float((future[j] == frequent).mean())})
free = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}

# 3: what the forecast reads
ds = SFTDataset(samples, model.builder)
hits = {"truth": 0, "current": 0, "constant": 0}
for i in range(0, n, 4):
    js = idx[i:i + 4]
    batch = ds.collate([ds[j] for j in js])
    w = batch["world_positions"]
    for mode in hits:
        ids = batch["input_ids"].clone()
        if mode == "current":
            ids.scatter_(1, w, torch.as_tensor(current[js]).long() + vocab.bev_start)
        elif mode == "constant":
            ids.scatter_(1, w, torch.full_like(w, frequent + vocab.bev_start))
        hits[mode] += int((world_argmax(ids, batch) == future[js]).sum())
reads = {f"tf_acc_inputs_{k}": v / (len(idx) * future.shape[1]) for k, v in hits.items()}
print(json.dumps({"n": n, "most_frequent_code": frequent, **free, **reads}, indent=1))
