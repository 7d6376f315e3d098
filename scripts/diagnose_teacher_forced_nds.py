"""Future-frame NDS of the TEACHER-FORCED forecast: each cell's argmax given the TRUE previous cells.

    .venv/bin/python scripts/diagnose_teacher_forced_nds.py runs/learn/stage2_ego configs/learn.yaml /tmp/out

A diagnostic, not a forecast (it peeks at the future cells before n): it separates what the
world model learned one step ahead from the drift of its free-running decode. Run
scripts/diagnose_world_tokens.py first (it writes the val codes cache this script reads).
"""
import sys, glob, json, torch
torch.set_num_threads(1)
from pathlib import Path
from tpsdrive.config import load_config
from tpsdrive.vlm.motion_inputs import with_motion_source
from tpsdrive.data.sft_dataset import SFTSamples, SFTDataset
from tpsdrive.eval.agent import Agent, AgentOutput
from tpsdrive.eval.score import Scorer
from tpsdrive.vlm.inference import TPSDrive
run, cfgp, out = sys.argv[1], sys.argv[2], Path(sys.argv[3])
planner = TPSDrive.from_pretrained(run)
model = planner.model
samples = SFTSamples.load(glob.glob(f"{run}/sft_cache_val/*.safetensors")[0])
if model.config.motion_inputs:  # the model's motion values (the cache holds the planes)
    samples = with_motion_source(samples, model.config.motion_source)
val = planner.make_reader(json.load(open(f"{run}/run_config.json"))["data"]["dataroot"] or f"{run}/../data", load_config(cfgp).data.val_split)
ds = SFTDataset(samples, model.builder)
vocab = model.backbone.vocab
h_, w_ = planner.grid_shape
codes = {}  # sample token t -> teacher-forced codes of B_{t+dt}
for i in range(0, len(samples), 4):
    items = [ds[j] for j in range(i, min(i + 4, len(samples)))]
    batch = ds.collate(items)
    with torch.no_grad():
        hid = model.backbone(input_ids=batch["input_ids"], attention_mask=batch["attention_mask"], compute_logits=False).hidden_states
        w = batch["world_positions"]
        hp = hid.gather(1, (w - 1)[..., None].expand(-1, -1, hid.shape[-1]))
        prim = model.world_code_logits(hp, batch["input_ids"]).argmax(-1)  # (b, N)
        res = model.residual_logits(hid, w, batch.get("current_residual_codes")).argmax(-1)  # (b, N, L-1)
    world = torch.cat([prim[:, None], res.permute(0, 2, 1)], 1).reshape(len(items), -1, h_, w_)
    for k, j in enumerate(range(i, i + len(items))):
        codes[val.sample_tokens[int(samples.reader_index[j])]] = world[k].numpy()


class TeacherForced(Agent):
    """Replays the teacher-forced codes as a forecast, decoded and scored as TPS-Drive's is."""

    name, forecast_decoder = "teacher-forced forecast", planner

    def plan(self, samples, targets=None):
        return [AgentOutput(s.token, world_codes=codes.get(s.token)) for s in samples]


row = Scorer(val, batch_size=16).score(TeacherForced(), out)
print(json.dumps({k: row[k] for k in row if k.startswith(("nds", "map", "n_"))}, indent=1))
