"""Code search of the tokenizer at the paper's size, against references, in the same run.

    .venv/bin/python benchmarks/bench_vq.py            # search timings (about a minute on 2 cores)
    .venv/bin/python benchmarks/bench_vq.py --updates  # ema vs grad on a small synthetic task

Sizes (paper Sec. 3.2 / implementation details): 200 x 200 BEV, 25 x 25 latent, D' = 256,
8,192 codes at every level, L = 4, batch 4 (N = 2,500 rows), fp32 (never bf16 on CPU),
torch's default thread count. Compared on the same encoder output:

  floor      the distance matmuls alone: L x (2500 x 256) @ (256 x 8192)
  ours       `ResidualQuantizer.encode` (fused addmm + argmin per level)
  cdist      plain `torch.cdist` + argmin per level (the obvious reference)
  vq-pytorch vector-quantize-pytorch's `ResidualVQ` forward, eval mode (optional)

Prints ms per batch (best of 9 interleaved rounds, and the median), each ratio to the floor, and the whole `encode` (encoder + search) in
maps/s. Target: ours within 1.3x of the floor.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from tpsdrive.keys import OUT_PERPLEXITY, OUT_USAGE
from tpsdrive.tokenizer import AgentCentricTokenizer, TokenizerConfig


def timed(fns: dict, repeats: int = 7, warmup: int = 1) -> dict[str, tuple[float, float]]:
    """(best, median) seconds per call of each fn. The fns run interleaved round by round and
    ratios use the best of `repeats` (interference from a shared machine only adds time)."""
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    t: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            t[name].append(time.perf_counter() - t0)
    return {name: (min(v), statistics.median(v)) for name, v in t.items()}


def cdist_reference(rows: torch.Tensor, codebooks: list[torch.Tensor]) -> torch.Tensor:
    """(N, L) codes by torch.cdist + argmin on the running residual."""
    r = rows.clone()
    codes = []
    for cb in codebooks:
        idx = torch.cdist(r, cb).argmin(1)
        r -= cb[idx]
        codes.append(idx)
    return torch.stack(codes, 1)


def bench_search() -> None:
    torch.manual_seed(0)
    cfg = TokenizerConfig()  # the paper's sizes
    model = AgentCentricTokenizer(cfg).eval()
    bev = torch.rand(4, cfg.in_channels, *cfg.input_size)  # (4, 22, 200, 200)
    with torch.no_grad():
        e = model.embed(bev)  # (4, 256, 25, 25)
    rows = e.permute(0, 2, 3, 1).reshape(-1, cfg.latent_dim).contiguous()  # (2500, 256)
    cbs = [c.detach() for c in model.codebooks]
    cbs_t = [c.t().contiguous() for c in cbs]
    print(f"threads={torch.get_num_threads()}  rows N={rows.shape[0]}  D'={cfg.latent_dim}  "
          f"K={cfg.codebook_sizes}  L={cfg.num_levels}  fp32")

    def floor():
        for ct in cbs_t:
            torch.mm(rows, ct)

    fns = {"floor": floor, "ours": lambda: model.quantizer.encode(rows),
           "cdist": lambda: cdist_reference(rows, cbs)}
    try:
        from vector_quantize_pytorch import ResidualVQ
    except ImportError:
        print("vq-pytorch: not installed (pip install vector-quantize-pytorch) - skipped")
    else:
        rvq = ResidualVQ(dim=cfg.latent_dim, num_quantizers=cfg.num_levels, codebook_size=cfg.codebook_size).eval()
        x = rows.reshape(4, -1, cfg.latent_dim)  # (B, N/B, D')
        fns["vq-pytorch"] = lambda: rvq(x)
    with torch.no_grad():
        t = timed(fns, repeats=9)
        ours, ref = model.quantizer.encode(rows), cdist_reference(rows, cbs)
        te = timed({"encode": lambda: model.encode(bev), "embed": lambda: model.embed(bev)}, repeats=3)
    t_enc, t_embed = te["encode"][0], te["embed"][0]
    agree = (ours == ref).float().mean(0).tolist()
    labels = {"floor": "floor  (matmuls only)       ", "ours": "ours   (addmm + min, chunked)",
              "cdist": "cdist  (torch.cdist+argmin) ", "vq-pytorch": "vq-pytorch ResidualVQ (eval)"}
    print("                              best of 9   (median)   best / floor")
    for name, (best, med) in t.items():
        extra = f"   codes equal to ours per level: {', '.join(f'{a:.4f}' for a in agree)}" if name == "cdist" else ""
        print(f"{labels[name]} {best * 1e3:8.1f} ms ({med * 1e3:7.1f})   {best / t['floor'][0]:5.2f}x{extra}")
    print(f"encode (encoder + search)    {t_enc * 1e3:8.1f} ms   {4 / t_enc:6.2f} maps/s   "
          f"(encoder alone {t_embed * 1e3:.1f} ms)")


# --- ema vs grad on a small synthetic task -------------------------------------------------------
def blob_maps(n: int, generator: torch.Generator, channels: int = 8, size: int = 32) -> torch.Tensor:
    """(n, C, S, S) structured maps: a static 'road' band + a few Gaussian blobs on random channels."""
    yy, xx = torch.meshgrid(torch.arange(size).float(), torch.arange(size).float(), indexing="ij")
    out = torch.zeros(n, channels, size, size)
    for i in range(n):
        centre = torch.randint(8, size - 8, (1,), generator=generator).item()
        width = torch.randint(3, 7, (1,), generator=generator).item()
        out[i, 0] = ((yy - centre).abs() < width).float()
        for _ in range(int(torch.randint(1, 5, (1,), generator=generator))):
            c = int(torch.randint(1, channels, (1,), generator=generator))
            cy, cx = (torch.rand(2, generator=generator) * size).tolist()
            s = 1.0 + 2.0 * torch.rand((), generator=generator).item()
            out[i, c] += torch.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * s * s))
    return out


def train_compare(update: str, primary_steps: int = 300, residual_steps: int = 150, batch: int = 16) -> dict:
    cfg = TokenizerConfig(in_channels=8, input_size=(32, 32), downsample=4, hidden_channels=32, latent_dim=16,
                          num_levels=3, codebook_size=64, residual_codebook_size=64, codebook_update=update)
    torch.manual_seed(0)
    model = AgentCentricTokenizer(cfg)
    data_gen = torch.Generator().manual_seed(1)
    train = blob_maps(2048, data_gen)
    test = blob_maps(256, torch.Generator().manual_seed(2))
    gen = torch.Generator().manual_seed(3)
    order = torch.Generator().manual_seed(4)
    result = {}

    def run(steps: int) -> None:
        params = [p for p in model.parameters() if p.requires_grad]  # none: "ema" residual phase
        opt = torch.optim.Adam(params, lr=2e-3) if params else None
        model.train()
        for _ in range(steps):
            idx = torch.randint(0, train.shape[0], (batch,), generator=order)
            out = model(train[idx], generator=gen)
            if opt is not None:
                opt.zero_grad()
                out["loss"].backward()
                opt.step()

    def evaluate(levels: int) -> tuple[float, float, float]:
        model.eval()
        with torch.no_grad():
            out = model(test, levels=levels)
        return float(out["rec_loss"]), float(out[OUT_USAGE][0]) * cfg.codebook_size, float(out[OUT_PERPLEXITY][0])

    run(primary_steps)
    result["primary"] = evaluate(1)
    model.set_phase("residual")
    run(residual_steps)
    result["residual_l1"] = evaluate(1)
    result["residual_lL"] = evaluate(cfg.num_levels)
    with torch.no_grad():
        out = model.eval()(test, levels=cfg.num_levels)
    result["usage_all"] = [round(float(u) * cfg.codebook_size) for u in out[OUT_USAGE]]
    result["perplexity_all"] = [round(float(p), 1) for p in out[OUT_PERPLEXITY]]
    return result


def bench_updates() -> None:
    print("update  usage(V1)  ppl(V1)  rec MSE primary (levels=1)  after residual: levels=1  levels=3  "
          "usage per level  ppl per level")
    for update in ("ema", "grad"):
        t0 = time.perf_counter()
        r = train_compare(update)
        rec1, use1, ppl1 = r["primary"]
        print(f"{update:6s}  {use1:5.0f}/64  {ppl1:7.1f}  {rec1:26.5f}  {r['residual_l1'][0]:24.5f}  "
              f"{r['residual_lL'][0]:8.5f}  {r['usage_all']}  {r['perplexity_all']}  ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--updates", action="store_true", help="compare codebook_update ema vs grad instead")
    args = parser.parse_args()
    bench_updates() if args.updates else bench_search()
