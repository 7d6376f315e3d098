"""Decoded-BEV error of a tokenizer ablation's tokenizers by level count, and of the continuous encoder output.

    .venv/bin/python scripts/residual_decode_error.py runs/tokabl_raster_s0 runs/demo/data [configs/demo.yaml [KEY=VALUE ...]]

For (b) task_guided and (c) task_guided_residual of a `tpsdrive experiment tokenizer-ablation` output: the mean
squared error of D(sum_{l <= k} q^(l)) against the val BEV for k = 1..L, of D(e) (e the encoder's output, no
quantization), and the relative latent error ||sum q - e||^2 / ||e||^2 per k. A decoder that decodes e worse than
its codes cannot gain from residual levels that bring the latent closer to e (README, the tokenizer ablation).
"""
import sys

import torch

from tpsdrive.config import load_config
from tpsdrive.data.datasets import BEVFrames, make_reader
from tpsdrive.experiments.tokenizer_ablation import stack_bev
from tpsdrive.tokenizer.model import AgentCentricTokenizer
from tpsdrive.training.head_finetune import decode_all


def batched(fn, x: torch.Tensor, size: int = 16) -> torch.Tensor:
    return torch.cat([fn(x[i:i + size]) for i in range(0, len(x), size)])


def main() -> None:
    run, dataroot = sys.argv[1], sys.argv[2]
    cfg = load_config(sys.argv[3] if len(sys.argv) > 3 else "configs/demo.yaml", [f"data.dataroot={dataroot}", *sys.argv[4:]])
    bev = stack_bev(BEVFrames(make_reader(cfg, dataroot, cfg.data.val_split), progress=False))  # (M, C, H, W)
    for name in ("task_guided", "task_guided_residual"):
        tok = AgentCentricTokenizer.from_pretrained(f"{run}/{name}/tokenizer").eval()
        with torch.no_grad():
            e = batched(tok.embed, bev)  # (M, D', H', W')
            codes = batched(tok.encode, bev)  # (M, L, H', W')
            levels = range(1, codes.shape[1] + 1)
            err = {f"{k} level(s)": float((decode_all(tok, bev, k) - bev).square().mean()) for k in levels}
            err["D(e)"] = float((batched(tok.decoder, e) - bev).square().mean())
            latent = {k: float((tok.quantized_from_codes(codes, k) - e).square().sum(1).mean() / e.square().sum(1).mean())
                      for k in levels}
        print(name, "decoded-BEV MSE", {k: round(v, 4) for k, v in err.items()},
              "relative latent error", {k: round(v, 3) for k, v in latent.items()})


if __name__ == "__main__":
    main()
