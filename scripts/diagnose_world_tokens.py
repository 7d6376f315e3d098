"""Teacher-forced token-level diagnostic of a Stage-2 world model on val: model argmax vs persistence.

    .venv/bin/python scripts/diagnose_world_tokens.py runs/learn/stage2_ego configs/learn.yaml 48

Encodes the val split with the run's tokenizer (cached under <run>/sft_cache_val), runs the
model teacher-forced on N evenly spaced val keyframes and prints: the argmax accuracy of the
future primary codes against copying the current code of the same cell (all cells, and cells
outside the 20 most frequent codes), the model's CE and the entropy of the code distribution.
The numbers in the README's "Does it learn?" come from this script.
"""
import sys, json, torch, numpy as np
torch.set_num_threads(1)
from tpsdrive.config import load_config
from tpsdrive.data.datasets import make_reader
from tpsdrive.training.stage2_sft import sft_samples
from tpsdrive.data.sft_dataset import SFTDataset
from tpsdrive.vlm.model import TPSDriveModel
run = sys.argv[1]; cfgp = sys.argv[2]; n = int(sys.argv[3])
cfg = load_config(cfgp)
rc = json.load(open(f"{run}/run_config.json"))
val = make_reader(cfg, rc["data"]["dataroot"] or f"{run}/../data", cfg.data.val_split)
samples, _ = sft_samples(cfg, val, rc["tokenizer_dir"], f"{run}/sft_cache_val", progress=False)
model = TPSDriveModel.from_pretrained(f"{run}/model")
ds = SFTDataset(samples, model.builder)
idx = np.linspace(0, len(samples) - 1, n).astype(int)
vocab = model.backbone.vocab
hits_m = hits_p = tot = 0; rare_m = rare_p = rare_tot = 0; ce = 0.0
fut_all = samples.future_codes[:, 0].reshape(len(samples), -1)
counts = np.bincount(fut_all.reshape(-1), minlength=model.config.num_codes)
frequent = set(np.argsort(-counts)[:20].tolist())
for i in range(0, n, 4):
    items = [ds[j] for j in idx[i:i + 4]]
    batch = ds.collate(items)
    with torch.no_grad():
        out = model.backbone(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"], compute_logits=False)
        h = out.hidden_states
        w = batch["world_positions"]
        hp = h.gather(1, (w - 1)[..., None].expand(-1, -1, h.shape[-1]))
        logits = model.world_code_logits(hp, batch["input_ids"])  # (b, N, K), the persistence prior included
        pred = logits.argmax(-1).numpy()
        tgt = np.stack([samples.future_codes[j, 0].reshape(-1) for j in idx[i:i + 4]])
        cur = np.stack([samples.current_codes[j].reshape(-1) for j in idx[i:i + 4]])
        ce += torch.nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), torch.from_numpy(tgt).reshape(-1), reduction="sum").item()
    rare = ~np.isin(tgt, list(frequent))
    hits_m += (pred == tgt).sum(); hits_p += (cur == tgt).sum(); tot += tgt.size
    rare_m += ((pred == tgt) & rare).sum(); rare_p += ((cur == tgt) & rare).sum(); rare_tot += rare.sum()
p = counts / counts.sum()
print(json.dumps({"n": int(n), "model_acc": hits_m / tot, "persistence_acc": hits_p / tot,
                  "rare_cells_frac": rare_tot / tot, "model_acc_rare": rare_m / max(rare_tot, 1),
                  "persistence_acc_rare": rare_p / max(rare_tot, 1), "model_ce": ce / tot,
                  "unigram_entropy": float(-(p[p > 0] * np.log(p[p > 0])).sum())}, default=float, indent=1))
