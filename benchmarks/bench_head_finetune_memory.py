"""Peak memory of the head fine-tune's decode: `decode_all` on the frames' maps against the old
stack-then-concatenate, in the same run (each in a fresh process; peak RSS above the frames themselves).

    .venv/bin/python benchmarks/bench_head_finetune_memory.py            # 400 frames (~1 min on 2 cores)
    .venv/bin/python benchmarks/bench_head_finetune_memory.py --frames 1248   # the learn preset's train split

Frames are the learn preset's BEV (50 channels of 100 x 100, float32: 2 MB each) and its tokenizer
(configs/learn.yaml, random weights: memory does not depend on them). The old path stacked the frames
(one copy), decoded them chunk by chunk, and concatenated the chunks (two more); `decode_all` stacks one
batch at a time into one preallocated output. Target: the new peak is about one copy of the frames.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, resource, sys, torch
from tpsdrive.config import load_config
from tpsdrive.tokenizer.model import AgentCentricTokenizer
from tpsdrive.training.head_finetune import decode_all
n, mode = int(sys.argv[1]), sys.argv[2]
cfg = load_config("configs/learn.yaml")
tok = AgentCentricTokenizer(cfg.tokenizer).set_phase("residual").eval()
c, (h, w) = cfg.tokenizer.in_channels, cfg.bev.grid.shape
maps = [torch.rand(c, h, w) for _ in range(n)]
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
if mode == "old":
    with torch.no_grad():
        bev = torch.stack(maps)
        out = torch.cat([tok.decode(tok.encode(bev[i:i + 16], levels=4), levels=4) for i in range(0, n, 16)])
else:
    out = decode_all(tok, maps, 4)
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(json.dumps({"frames_mb": n * c * h * w * 4 / 2**20, "above_frames_mb": (peak - base) / 1024}))
"""


def measure(n: int, mode: str) -> dict:
    out = subprocess.run([sys.executable, "-c", CHILD, str(n), mode], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=400)
    n = ap.parse_args().frames
    old, new = measure(n, "old"), measure(n, "new")
    print(f"{n} frames ({old['frames_mb']:.0f} MB of BEV)")
    print(f"  stack + concatenate (old): {old['above_frames_mb']:8.0f} MB above the frames")
    print(f"  decode_all (new)         : {new['above_frames_mb']:8.0f} MB above the frames")
    print(f"  ratio new / old: {new['above_frames_mb'] / old['above_frames_mb']:.2f}")


if __name__ == "__main__":
    main()
